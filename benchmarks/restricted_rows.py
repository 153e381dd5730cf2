"""Programs restricted to some rows (`nlp.restrict`) against the same rows on the full program's mask.
Task 2 planned once; then (1) the evaluators of its P1b and P3b (last sample sets) at x0 on random
subsets of their masked rows of several sizes, every size restricted (RESTRICT_FRACTION lifted), the
crossover that sets `nlp.RESTRICT_FRACTION`; (2) each P#b solved again the way the planner does
(`strategies.solve`: known optimum, screening, least-distance start), with the planner's own policy
and with the screen unscaled (`screen_scaling` ()), `restrict_rows` off and on alternated, medians of
`--repeats` (IK and least-distance steps included, compilation excluded).
Usage: python benchmarks/restricted_rows.py [--repeats 5] [--solver ipm ipopt] [--sizes 128 512 2048 4096]
"""

import argparse
import dataclasses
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


def evaluators(last, sizes, repeats):
    print("evaluators at x0 on R random masked rows, ms (all rows masked / restricted to R):")
    print(f"{'problem':<8} {'m':>5} {'R':>5} {'R/m':>5} {'(f, g)':>15} {'(f, ∇f, g, J)':>15} {'∇²L':>15}")
    rng = onp.random.default_rng(0)
    for name in ("P1b", "P3b"):
        p, x = last[name].program, jnp.asarray(last[name].x0)
        on = onp.nonzero(onp.asarray(p.row_mask))[0]
        for R in (r for r in sizes if r <= len(on)):
            keep = onp.zeros(p.m, bool)
            keep[rng.choice(on, R, replace=False)] = True
            progs = (strategies.with_mask(p, keep), nlp.restrict(p, keep, fraction=1.0)[0])
            t = [[_median_ms(lambda q=q: ev(q), repeats) for q in progs]
                 for ev in (lambda q: nlp.values(q, x), lambda q: nlp.first(q, x),
                            lambda q: nlp.hessian(q, x, jnp.zeros(q.m)))]
            print(f"{name:<8} {p.m:>5} {progs[1].m:>5} {progs[1].m / p.m:>5.2f} "
                  + " ".join(f"{a:>6.2f} / {c:<6.2f}" for a, c in t), flush=True)


def solves(pl, last, solver_names, repeats):
    print(f"planner solves, median ms (restrict_rows off / on), alternated; RESTRICT_FRACTION {nlp.RESTRICT_FRACTION}:")
    print(f"{'solver':<6} {'screen':<9} {'problem':<8} {'passed':>6} {'m on':>5} {'off ms':>8} {'on ms':>8} "
          f"{'speed-up':>8} {'it':>5} {'max |dx|':>9}")
    solvers = {"ipm": ipm.IpmSolver(), "ipopt": ipopt.IpoptSolver()}
    screens = {"planner": pl.policy, "unscaled": dataclasses.replace(pl.policy, screen_scaling=())}
    for sname in solver_names:
        for screen, policy in screens.items():
            policies = {r: dataclasses.replace(policy, restrict_rows=r) for r in (False, True)}
            for name, b in last.items():
                for r in (False, True):
                    strategies.solve(policies[r], solvers[sname], b)
                ts, out = {False: [], True: []}, {}
                for _ in range(repeats):
                    for r in (False, True):
                        out[r] = strategies.solve(policies[r], solvers[sname], b)
                        ts[r].append(1e3 * out[r].stats.solve_time)
                a, c = out[False], out[True]
                passed = c.stats.rows_passed
                x0 = onp.clip(b.x0, onp.asarray(b.program.lower), onp.asarray(b.program.upper))
                keep = strategies.screened_rows(b.program, x0, policy.screen,
                                                strategies._screen_vector(policy, b.program))
                m_on = nlp.restrict(b.program, keep)[0].m
                ma, mc = statistics.median(ts[False]), statistics.median(ts[True])
                print(f"{sname:<6} {screen:<9} {name:<8} {passed:>6} {m_on:>5} {ma:>8.1f} {mc:>8.1f} {ma / mc:>8.2f} "
                      f"{a.solution.iterations:>2}/{c.solution.iterations:<2} "
                      f"{onp.abs(a.solution.x - c.solution.x).max():>9.1e}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--solver", nargs="+", default=["ipm", "ipopt"], choices=["ipm", "ipopt"])
    ap.add_argument("--sizes", nargs="+", type=int, default=[128, 512, 2048, 4096])
    args = ap.parse_args(argv)
    print(f"machine: {machine()}")
    pl = TaskPlanner("task2", solver="ipm")
    pl.plan()
    last = {b.name: b for b in pl.posed if b.kind == "P#b"}
    evaluators(last, args.sizes, 3 * args.repeats)
    solves(pl, last, args.solver, args.repeats)


if __name__ == "__main__":
    main()
