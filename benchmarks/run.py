"""Warm IPOPT solve times of every problem of both tasks (medians over repeats), printed as a table.

Each task is planned once (which compiles every problem structure); then each problem is solved
again `--repeats` times from the same initial guess with the same options, and the median wall
time of the IPOPT solve (JAX compile excluded) is reported beside the paper's CPU column.
Usage: python benchmarks/run.py [--repeats 5] [--preset default|hump] [--tasks task1 task2]
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan import ipopt  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.tasks import PAPER, TaskPlanner  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--preset", default="default", choices=sorted(ipopt.PRESETS))
    ap.add_argument("--screen", type=float, default=10.0)
    ap.add_argument("--tasks", nargs="+", default=["task1", "task2"])
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    print(f"IPOPT preset {args.preset!r}: {ipopt.PRESETS[args.preset]}; P#b row screening {args.screen}")
    print(f"{'task':<6} {'problem':<7} {'N':>3} {'M':>5} {'rows':>5} {'status':>6} {'iter':>5} "
          f"{'median ms':>10} {'min ms':>8} {'eval ms':>8} {'compile s':>9} {'paper s':>8}")
    for task in args.tasks:
        t0 = time.perf_counter()
        pl = TaskPlanner(task, preset=args.preset, screen=args.screen)
        plan = pl.plan()
        wall = time.perf_counter() - t0
        last = {}
        for b in pl.built:
            last[b[0]] = b
        for r in plan.problems:
            name, nlp, d, x0, lo, hi, mask, scaling = last[r.name]
            times, evals = [], []
            for _ in range(args.repeats):
                res = ipopt.solve(nlp, d, x0, lo, hi, args.preset, None, scaling, row_mask=mask,
                                  screen=args.screen if r.kind == "P#b" else None)
                times.append(res.solve_time * 1e3)
                evals.append(res.eval_time * 1e3)
            print(f"{task:<6} {r.name:<7} {r.N:>3} {r.M:>5} {res.rows_passed:>5} {res.status:>6} "
                  f"{res.iterations:>5} {statistics.median(times):>10.1f} {min(times):>8.1f} "
                  f"{statistics.median(evals):>8.1f} {r.compile_time:>9.2f} {PAPER[task][r.name][4]:>8.2f}")
        print(f"{task}: whole plan (compiles, solves, refinement, verification) {wall:.1f} s")


if __name__ == "__main__":
    main()
