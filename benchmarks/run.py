"""Warm solve times of every problem of both tasks (medians over repeats), printed as a table.

Each task is planned once (which compiles every problem structure); then each problem is solved
again `--repeats` times the way the planner solves it (`strategies.solve`: the P#a IK start,
the P#b known-optimum check and least-distance steps, IPOPT), and the median wall time (JAX
compile excluded) is reported beside the paper's CPU column. "start": how the solve began (ik = IK
from the previous posture, ik×8 = multi-start IK; +kkt / +hand_program: the primal–dual start of
the hand rows' KKT point, by Newton or by the solver; known = θ_b = θ_0 feasible, so IPOPT was not run,
ldp×k = IPOPT from k least-distance QP steps, previous = IPOPT from x0).
`--solver ipopt ipm` plans and times with each solver in turn in one run (IPOPT, the default, or
the pure-JAX IPM behind the same strategies); for the IPM "eval ms" is its whole solve.
Usage: python benchmarks/run.py [--repeats 5] [--preset default|hump] [--tasks task1 task2]
       [--start ik|previous] [--no-known-optimum] [--no-least-distance] [--collision box|inscribed|enclosing]
       [--solver ipopt ipm]
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan import ipopt  # noqa: E402
from jaxplan.cli import screen_arg  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.strategies import solve  # noqa: E402
from jaxplan.paper import PAPER  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402


def _start(info) -> str:
    m = info.get("method")
    if m == "ik":
        hand = (info.get("hand_start") or {}).get("method")
        return (("ik" if info["starts"] == 1 else f"ik×{info['starts']}") + ("" if info["converged"] else " (no)")
                + (f"+{hand}" if hand else ""))
    if m == "least_distance":
        return f"ldp×{info['steps']}"
    return {"known_optimum": "known"}.get(m, m)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--preset", default="default", choices=sorted(ipopt.PRESETS))
    ap.add_argument("--screen", type=screen_arg, default=10.0, help="a threshold, 0 (none) or auto")
    ap.add_argument("--tasks", nargs="+", default=["task1", "task2"])
    ap.add_argument("--start", default="ik", help="P#a initial guess: ik or previous")
    ap.add_argument("--no-known-optimum", action="store_true",
                    help="solve every P#b with IPOPT, even when θ_b = θ_0 is feasible")
    ap.add_argument("--no-least-distance", action="store_true",
                    help="start P#b's IPOPT from θ_0, not from least-distance QP steps")
    ap.add_argument("--collision", default="box", choices=["box", "inscribed", "enclosing"])
    ap.add_argument("--solver", nargs="+", default=["ipopt"], choices=["ipopt", "ipm"])
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    print(f"IPOPT preset {args.preset!r}: {ipopt.PRESETS[args.preset]}; P#b row screening {args.screen}; "
          f"collision {args.collision!r}")
    print(f"{'solver':<6} {'task':<6} {'problem':<7} {'N':>3} {'M':>5} {'rows':>5} {'status':>6} {'iter':>5} "
          f"{'median ms':>10} {'min ms':>8} {'eval ms':>8} {'compile s':>9} {'paper s':>8} {'objective':>10}  start")
    for solver, task in ((s, t) for s in args.solver for t in args.tasks):
        t0 = time.perf_counter()
        pl = TaskPlanner(task, preset=args.preset, collision=args.collision, screen=args.screen,
                         start=args.start, solver=solver,
                         known_optimum=not args.no_known_optimum, least_distance=not args.no_least_distance)
        plan = pl.plan()
        wall = time.perf_counter() - t0
        last = {b.name: b for b in pl.posed}
        for r in plan.problems:
            b = last[r.name]
            times, evals = [], []
            for _ in range(args.repeats):
                s = solve(pl.policy, pl.solver, b)
                times.append(s.stats.solve_time * 1e3)
                evals.append(s.stats.eval_time * 1e3)
            print(f"{solver:<6} {task:<6} {r.name:<7} {r.N:>3} {r.M:>5} {s.stats.rows_passed:>5} "
                  f"{s.solution.status:>6} {s.solution.iterations:>5} {statistics.median(times):>10.1f} "
                  f"{min(times):>8.1f} "
                  f"{statistics.median(evals):>8.1f} {r.compile_time:>9.2f} {PAPER[task][r.name][4]:>8.2f} "
                  f"{s.solution.f:>10.4g}  "
                  f"{_start(s.start)}")
        print(f"{solver} {task}: whole plan (compiles, solves, refinement; no verification) {wall:.1f} s")


if __name__ == "__main__":
    main()
