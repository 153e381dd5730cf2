"""Cases per second of a sweep on a Dask LocalCluster with 1 and 2 workers beside the serial sweep.

The same cases (Task 1's first movement, T varied) are first swept once serially, untimed, so that
every program they need is in the persistent compilation cache; then they are swept three ways into
fresh directories: serially in this process (its programs already compiled), and with
`cluster="local:1"` and `"local:2"` (single-threaded worker processes). Each way first plans one
warm-up case (on every worker: `Client.run`), then the timed cases; the rate is timed cases / wall
time of that sweep. Medians over `--repeats`.

    python benchmarks/cluster.py [--cases 8] [--repeats 1]
"""

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan.report import machine  # noqa: E402
from jaxplan.cluster import run_unit  # noqa: E402
from jaxplan.sweeps import IpoptBackend, parse_target, sweep  # noqa: E402


def timed(cases, cluster, root):
    """Seconds of a sweep of `cases` after a warm-up case, on the same cluster (or serially)."""
    from distributed import Client, LocalCluster

    client = local = None
    if cluster is not None:
        local = LocalCluster(n_workers=cluster, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(local)
    try:
        warm = [(0, {"T": 1.1})]
        if client is None:
            sweep("task1:m1", cases=[warm[0][1]], out=root / "warm", progress=False)
        else:  # every worker plans the warm-up case with the sweep's backend (kept on the worker)
            client.run(run_unit, (IpoptBackend, IpoptBackend().options()), parse_target("task1:m1"), warm, "plan")
        t0 = time.perf_counter()
        res = sweep("task1:m1", cases=cases, out=root / "timed", progress=False, cluster=client)
        t = time.perf_counter() - t0
        assert res.ran == len(cases)
        return t, int((res.frame.status == "solved").sum())
    finally:
        if client is not None:
            client.close()
            local.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    cases = [{"T": round(1.2 + 0.05 * k, 3)} for k in range(args.cases)]
    print(f"machine: {machine()}")
    print(f"{args.cases} cases of task1:m1 (T varied), IPOPT backend, after one warm-up case per worker "
          "(every program in the persistent cache)")
    print(f"{'run':>10} {'wall s':>8} {'cases/s':>8} {'× serial':>9} {'solved':>7}")
    with tempfile.TemporaryDirectory() as d:  # every layout of these cases compiled into the persistent cache
        sweep("task1:m1", cases=cases, out=Path(d) / "prime", progress=False)
    base = None
    for name, cluster in (("serial", None), ("1 worker", 1), ("2 workers", 2)):
        runs = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as d:
                runs.append(timed(cases, cluster, Path(d)))
        t = statistics.median(r[0] for r in runs)
        rate = args.cases / t
        base = base or rate
        print(f"{name:>10} {t:>8.1f} {rate:>8.3f} {rate / base:>9.2f} {runs[-1][1]:>7}", flush=True)


if __name__ == "__main__":
    main()
