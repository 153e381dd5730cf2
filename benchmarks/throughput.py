"""Throughput of the batched JAX backend against the IPOPT backend: Task 2's movement 1 per case.

A case is Task 2's first movement (P1a1 → P1a2 → P1b, refinement and verification included) with
each hand's column and its grasp target moved together by a translation uniform in ±30 mm per world
axis (the sweep's `offset.NAME.x|y|z`, seeded by the case index: the same cases every run). For each
batch size B the JAX backend (`sweeps.JaxBackend`, chunk = B, verification in JAX) runs cases
0..B−1 once; cases/s excludes the compile seconds of that run (JAX's own events: tracing,
lowering, compilation or a load from the persistent cache). The IPOPT backend
(`sweeps.IpoptBackend`, trimesh verification) runs the first `--ipopt-cases` of them after one
case that compiles, one after another (its rate does not depend on B; compile seconds excluded too). Then per case: the
same P1b optimum (≤ 1e-6 relative), another minimum, or one backend failing. Prints the machine,
a table, and the agreement counts.

    python benchmarks/throughput.py [--batches 1 16 64] [--ipopt-cases 8] [--rows FILE]
    python benchmarks/throughput.py --compare GPU.json CPU.json
"""

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as onp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan._config import compile_seconds  # noqa: E402
from jaxplan.cli import screen_arg  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import load_scene  # noqa: E402
from jaxplan.sweeps import IpoptBackend, JaxBackend, Target  # noqa: E402

SHIFT_MM = 30.0


def perturbed_cases(scene, count: int) -> list:
    """Cases moving each hand's column and grasp target by one random translation (±SHIFT_MM)."""
    cases = []
    for k in range(count):
        rng = onp.random.default_rng([2, k])
        case = {}
        for h in scene.hands:
            d = rng.uniform(-SHIFT_MM, SHIFT_MM, 3)
            for name in (h.object, h.grasp_target):
                case.update({f"offset.{name}.{a}": round(float(v), 3) for a, v in zip("xyz", d)})
        cases.append(case)
    return cases


def run(backend, target, cases):
    t0, c0 = time.perf_counter(), compile_seconds()
    rows = dict(backend.run(target, list(enumerate(cases))))
    return rows, time.perf_counter() - t0, compile_seconds() - c0


def agreement(a: dict, b: dict) -> collections.Counter:
    out = collections.Counter()
    for i, ra in a.items():
        rb = b.get(i)
        if rb is None:
            continue
        ok_a, ok_b = ra["status"] == "solved", rb["status"] == "solved"
        if ok_a and ok_b:
            fa, fb = ra["P1b.objective"], rb["P1b.objective"]
            out["same optimum" if abs(fa - fb) <= 1e-6 * max(abs(fb), 1e-12) else "other minimum"] += 1
        else:
            out[{(False, True): "JAX fails", (True, False): "IPOPT fails"}.get((ok_a, ok_b), "both fail")] += 1
    return out


def _plain(rows: dict) -> dict:
    return {str(i): {k: (v if isinstance(v, (str, int, float)) or v is None else float(v)) for k, v in r.items()}
            for i, r in rows.items()}


def compare(a_path, b_path):
    """The agreement of two saved row sets (e.g. GPU and CPU runs of the same cases)."""
    a, b = (json.loads(Path(p).read_text()) for p in (a_path, b_path))
    a = {int(k): v for k, v in a.items()}
    b = {int(k): v for k, v in b.items()}
    common = sorted(set(a) & set(b))
    worst = max((abs(a[i]["P1b.objective"] - b[i]["P1b.objective"]) / max(abs(b[i]["P1b.objective"]), 1e-12)
                 for i in common if a[i]["status"] == b[i]["status"] == "solved"), default=float("nan"))
    counts = agreement({i: a[i] for i in common}, b)
    print(f"{len(common)} cases in both: " + "; ".join(f"{k} {v}" for k, v in sorted(counts.items()))
          + f"; largest relative P1b objective difference {worst:.2e}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    ap.add_argument("--ipopt-cases", type=int, default=8, help="cases the IPOPT backend runs (0: none)")
    ap.add_argument("--screen", type=screen_arg, default="auto",
                    help="row screening of both backends: auto (each solver's own), a threshold, 0 (none)")
    ap.add_argument("--rows", help="write the largest batch's rows here (JSON), for --compare")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="agreement of two --rows files, and exit")
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    import jax

    scene = load_scene("task2")
    target = Target(scene, movements=1)
    cases = perturbed_cases(scene, max(args.batches))
    print(f"machine: {machine()}; JAX device: {jax.devices()[0].device_kind}")
    print("case: Task 2 movement 1 (P1a1, P1a2, P1b, refinement, verification); columns and targets ±30 mm; "
          f"screen {args.screen}")
    ip_rows, ip_rate = {}, float("nan")
    k = min(args.ipopt_cases, len(cases))
    try:
        import cyipopt  # noqa: F401
    except ImportError:
        if k:
            print("IPOPT backend: cyipopt does not import here; no baseline in this run")
        k = 0
    if k:
        ipopt = IpoptBackend(screen=args.screen)
        run(ipopt, target, cases[:1])  # compile IPOPT's evaluators
        ip_rows, ip_t, ip_c = run(ipopt, target, cases[:k])
        ip_rate = k / (ip_t - ip_c)
        solved = sum(r["status"] == "solved" for r in ip_rows.values())
        print(f"IPOPT backend: {k} cases one after another: {ip_t:.1f} s, of which compile {ip_c:.1f} s (layouts "
              f"the first case did not meet); {ip_rate:.3f} cases/s without it; {solved} solved and verified")
    print("JAX backend, one run per batch (batches in this order share the compiled small-lane buckets):")
    print(f"{'batch':>6} {'wall s':>8} {'compile s':>9} {'rest s':>8} {'cases/s':>8} {'× IPOPT':>8} "
          f"{'solved':>7} {'verified':>8}")
    rows = {}
    for B in args.batches:
        rows, wall, compiled = run(JaxBackend(chunk=B, screen=args.screen), target, cases[:B])
        solved = sum(r["status"] in ("solved", "verification-failed") for r in rows.values())
        verified = sum(r["status"] == "solved" for r in rows.values())
        rate = B / (wall - compiled)
        print(f"{B:>6} {wall:>8.1f} {compiled:>9.1f} {wall - compiled:>8.1f} {rate:>8.3f} {rate / ip_rate:>8.2f} "
              f"{solved:>7} {verified:>8}", flush=True)
    if ip_rows:
        agree = agreement(rows, ip_rows)
        print(f"agreement with IPOPT on the {k} cases both ran (P1b objective): "
              + "; ".join(f"{key} {v}" for key, v in sorted(agree.items())))
    if args.rows:
        Path(args.rows).write_text(json.dumps(_plain(rows)))


if __name__ == "__main__":
    main()
