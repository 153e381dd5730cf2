"""Start-up time: `jaxplan plan TASK --out DIR` as whole commands in fresh processes, with an empty
and with a filled persistent compilation cache (and with the cache off, the baseline), medians over
repeats; likewise a first sweep case (`jaxplan sweep FILE --out DIR --max-cases 1` of Task 2's
movement 1 at t_b 0.5, the IPOPT backend, or with `--sweep-solver ipm` the batched JAX backend).
Prints a table with the machine and each plan's own time breakdown line.

    python benchmarks/startup.py [--tasks task2 task1 sweep] [--repeats 1] [--sweep-solver ipopt]
"""

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan.report import machine  # noqa: E402

JAXPLAN = str(Path(sys.executable).with_name("jaxplan"))


SWEEP = """target = "task2:m1"
[grid]
t_b = [0.5, 0.6]
[options]
"""


def run(task, env, out, sweep_solver="ipopt"):
    t0 = time.perf_counter()
    if task == "sweep":
        spec = Path(out) / "first_case.toml"
        spec.write_text(SWEEP + ('solver = "ipm"\n' if sweep_solver == "ipm" else ""))
        cmd = [JAXPLAN, "sweep", str(spec), "--out", str(Path(out) / "sweep"), "--max-cases", "1", "--no-progress",
               "--restart"]
    else:
        cmd = [JAXPLAN, "plan", task, "--out", out]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    line = next((s for s in p.stdout.splitlines() if s.startswith("time [s]")), "")
    return wall, p.returncode, line


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=["task2"])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--sweep-solver", choices=("ipopt", "ipm"), default="ipopt")
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    print(f"{'task':<6} {'cache':<8} {'median s':>9} {'runs':>5}  exit  breakdown of the last run")
    for task in args.tasks:
        rows = {}
        for mode in ("off", "empty", "filled"):
            walls = []
            for _ in range(args.repeats):
                cache = tempfile.mkdtemp(prefix="jaxplan-startup-")
                env = dict(os.environ, JAXPLAN_CACHE="off" if mode == "off" else cache)
                env.pop("JAX_COMPILATION_CACHE_DIR", None)
                with tempfile.TemporaryDirectory() as out:
                    if mode == "filled":
                        run(task, env, out, args.sweep_solver)  # fill it
                    wall, rc, line = run(task, env, out, args.sweep_solver)
                walls.append(wall)
                shutil.rmtree(cache, ignore_errors=True)
            rows[mode] = (statistics.median(walls), len(walls), rc, line)
            print(f"{task:<6} {mode:<8} {rows[mode][0]:>9.1f} {len(walls):>5}  {rc:>4}  {line}", flush=True)


if __name__ == "__main__":
    main()
