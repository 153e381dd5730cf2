"""The JAX IPM on a batch of perturbed Task 2 P1a1 problems, one vmapped call, against IPOPT per lane.

Lane k is the perturbation benchmark's case k (benchmarks/perturb.py: both columns and their grasp
targets moved ±30 mm, turned ±10°); its P1a1 is posed by a dry plan and started from its hand-pose
IK solution (the planner's start) with every row carried. All lanes share one layout, are stacked
(`nlp.stack`) and solved by one `jax.vmap(ipm.solve)` call; IPOPT (warm-start options) solves each
lane from the same start. Prints per lane the statuses, iterations and objectives, then the counts:
same optimum (< 1e-6 relative), another minimum, one or both failing; the batch's compile and warm
times.

    python benchmarks/ipm_batch.py [--lanes 16]
"""

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as onp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from perturb import case_scene  # noqa: E402

from jaxplan import ipm, nlp, strategies  # noqa: E402
from jaxplan.ipopt import WARM_START, IpoptSolver  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import load_scene  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=16)
    args = ap.parse_args()
    base = load_scene("task2")
    programs, starts = [], []
    for case in range(args.lanes):
        scene, _ = case_scene(base, 1, case)
        pl = TaskPlanner(scene, dry=True, movements=1)
        pl.plan()
        posed = pl.posed[0]
        x, info = strategies.ik_start(posed.program, posed.x0)
        programs.append(posed.program)
        starts.append(x if info["converged"] else posed.x0)
    cfg = ipm.IpmConfig(mu_init=1e-3, bound_push=1e-6, bound_frac=1e-6)
    solve = jax.jit(jax.vmap(lambda p, x: ipm.solve(p, x, cfg)))
    batch, X = nlp.stack(programs), jnp.asarray(onp.stack(starts))
    t0 = time.perf_counter()
    sols = jax.block_until_ready(solve(batch, X))
    t1 = time.perf_counter()
    sols = jax.block_until_ready(solve(batch, X))
    warm = time.perf_counter() - t1
    print(f"machine: {machine()}; {len(programs)} lanes, one layout")
    print(f"{'lane':>4} {'IPM st':>6} {'it':>4} {'IPM f':>14} {'IPOPT st':>8} {'it':>5} {'IPOPT f':>14}")
    counts = {"same optimum": 0, "other minimum": 0, "IPM fails, IPOPT solves": 0, "IPOPT fails, IPM solves": 0,
              "both fail": 0}
    for i, (p, x) in enumerate(zip(programs, starts)):
        ip, _ = IpoptSolver(options=WARM_START).solve(p, x)
        st, f = int(sols.status[i]), float(sols.f[i])
        a, b = st in (0, 1), ip.status in (0, 1)
        if a and b:
            key = "same optimum" if abs(f - ip.f) <= 1e-6 * abs(ip.f) else "other minimum"
        else:
            key = {(False, True): "IPM fails, IPOPT solves", (True, False): "IPOPT fails, IPM solves"}.get((a, b),
                                                                                                        "both fail")
        counts[key] += 1
        it = int(sols.iterations[i])
        print(f"{i:>4} {st:>6} {it:>4} {f:>14.10g} {ip.status:>8} {ip.iterations:>5} {ip.f:>14.10g}")
    print("; ".join(f"{k} {v}" for k, v in counts.items()))
    print(f"batch: compile {t1 - t0 - warm:.1f} s, warm {warm:.3f} s ({1e3 * warm / len(programs):.0f} ms per lane)")


if __name__ == "__main__":
    main()
