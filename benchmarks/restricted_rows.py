"""The P#b solves on programs restricted to their screened rows (`nlp.restrict`) against the same
solves on every row with the others off the mask: Task 2 planned once, then each P#b (its last sample
set) solved again the way the planner does (`strategies.solve`: known optimum, screening,
least-distance start), the two policies alternated, medians of `--repeats` (IK and least-distance
steps included, compilation excluded), both solvers, with the evaluators' times of both programs.
Usage: python benchmarks/restricted_rows.py [--repeats 7] [--solver ipm ipopt]
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as onp  # noqa: E402

from jaxplan import ipm, ipopt, nlp, strategies  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402


def _median_ms(fn, repeats):
    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--solver", nargs="+", default=["ipm", "ipopt"], choices=["ipm", "ipopt"])
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    pl = TaskPlanner("task2", solver="ipm")
    pl.plan()
    last = {b.name: b for b in pl.posed if b.kind == "P#b"}
    policies = {False: strategies.SolvePolicy(restrict_rows=False), True: strategies.SolvePolicy()}
    print("evaluators at x0 on the screened rows, ms (all rows masked / restricted):")
    print(f"{'problem':<8} {'rows':>5} {'restricted m':>12} {'(f, g)':>14} {'(f, ∇f, g, J)':>14} {'∇²L':>14}")
    for name, b in last.items():
        p = b.program
        _, g0 = nlp.values(p, b.x0)
        keep = onp.asarray(p.row_mask) & (onp.asarray(g0) * strategies._screen_vector(policies[True], p) < 10.0)
        x = jnp.asarray(b.x0)
        progs = (strategies.with_mask(p, keep), nlp.restrict(p, keep)[0])
        t = [[_median_ms(lambda q=q: ev(q), 3 * args.repeats) for q in progs]
             for ev in (lambda q: nlp.values(q, x), lambda q: nlp.first(q, x),
                        lambda q: nlp.hessian(q, x, jnp.zeros(q.m)))]
        print(f"{name:<8} {int(keep.sum()):>5} {progs[1].m:>12} " + " ".join(f"{a:>6.2f} / {c:<5.2f}" for a, c in t))
    print("planner solves, median ms (all rows masked / restricted), alternated:")
    print(f"{'solver':<6} {'problem':<8} {'all rows ms':>11} {'restricted ms':>13} {'speed-up':>8} {'it':>5} "
          f"{'max |dx|':>9} {'rel. df':>9}")
    solvers = {"ipm": ipm.IpmSolver(), "ipopt": ipopt.IpoptSolver()}
    for sname in args.solver:
        solver = solvers[sname]
        for name, b in last.items():
            for r in (False, True):
                strategies.solve(policies[r], solver, b)
            ts, out = {False: [], True: []}, {}
            for _ in range(args.repeats):
                for r in (False, True):
                    out[r] = strategies.solve(policies[r], solver, b)
                    ts[r].append(1e3 * out[r].stats.solve_time)
            a, c = out[False].solution, out[True].solution
            ma, mc = statistics.median(ts[False]), statistics.median(ts[True])
            print(f"{sname:<6} {name:<8} {ma:>11.1f} {mc:>13.1f} {ma / mc:>8.2f} {a.iterations:>2}/{c.iterations:<2} "
                  f"{onp.abs(a.x - c.x).max():>9.1e} {abs(a.f - c.f) / max(abs(a.f), 1e-300):>9.1e}")


if __name__ == "__main__":
    main()
