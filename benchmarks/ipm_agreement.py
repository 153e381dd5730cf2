"""The pure-JAX IPM against IPOPT on every problem of both tasks, from the same start.

Each task is planned once with IPOPT (the planner's posed problems and starts); then the last posed
version of each problem is solved by IPOPT (warm-start options) and by `ipm.solve` (μ_0 1e-3, bound
push 1e-6) from the same point (P#a: the hand-pose IK start; P#b: the planner's x0 of its last sample
set), with every row carried; a P#b posed more than once (refinement) also at its first sample set
from the planner's x0 ("first set": Task 2's P2b there starts with the arms overlapping, where the
IPM needs its restoration phase). Prints a markdown table: statuses, iterations (restoration's in
brackets), objectives, their relative difference, the largest |Δx|, the IPM's warm time (median of
3) and compile time, IPOPT's time.

    python benchmarks/ipm_agreement.py [--tasks task2 task1] [--hessian-rows K]
"""

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import first_and_warm  # noqa: E402

from jaxplan import ipm, strategies  # noqa: E402
from jaxplan.ipopt import WARM_START, IpoptSolver  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["task2", "task1"])
    ap.add_argument("--hessian-rows", type=int, help="the IPM's IpmConfig.hessian_rows (default: the exact Hessian)")
    args = ap.parse_args()
    cfg = ipm.IpmConfig(mu_init=1e-3, bound_push=1e-6, bound_frac=1e-6, hessian_rows=args.hessian_rows)
    print(f"machine: {machine()}; IPM hessian_rows {args.hessian_rows}")
    print("| task | problem | rows | IPOPT status / it | IPOPT f | IPM status / it | IPM f | rel. diff f | max abs dx "
          "| IPM warm ms | IPM compile s | IPOPT ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for task in args.tasks:
        pl = TaskPlanner(task)
        pl.plan()
        last = {b.name: b for b in pl.posed}
        first = {}
        for b in pl.posed:
            first.setdefault(b.name, b)
        jobs = []
        for name, b in last.items():
            jobs.append((name, b))
            if b.kind == "P#b" and first[name] is not b:
                jobs.append((f"{name} (first set)", first[name]))
        run = jax.jit(lambda p, x: ipm.solve_state(p, ipm.make_start(p, x, cfg), cfg))
        for name, b in jobs:
            p = b.program
            x = b.x0
            if b.kind == "P#a":
                x = strategies.ik_start(p, b.x0)[0]  # the planner's first point (strategies.first_start)
            ip, stats = IpoptSolver(options=WARM_START).solve(p, x)
            state, first_s, warm = first_and_warm(lambda: jax.block_until_ready(run(p, jnp.asarray(x))), 3)
            sol = ipm.solution(p, state)
            resto = f" ({int(state.resto_iter)})" if int(state.resto_iter) else ""
            rel = abs(float(sol.f) - ip.f) / max(abs(ip.f), 1e-300)
            dx = float(jnp.max(jnp.abs(sol.x - ip.x)))
            rows = int(p.row_mask.sum())
            print(f"| {task} | {name} | {rows} | {ip.status} / {ip.iterations} | {ip.f:.10g} | {int(sol.status)} / "
                  f"{int(sol.iterations)}{resto} | {float(sol.f):.10g} | {rel:.1e} | {dx:.1e} | {1e3 * warm:.0f} | "
                  f"{first_s - warm:.1f} | {1e3 * stats.solve_time:.0f} |", flush=True)


if __name__ == "__main__":
    main()
