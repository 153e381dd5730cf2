"""Cost of the program evaluators per problem: (f, g), (f, ∇f, g, J), ∇²L and ∇²L of the 256 rows of
largest multiplier (the planner's IPM Hessian), with the forward kinematics differentiated by its
twist rule (`kinematics.chain_elements`), the box distance by its gradient rule
(`geometry.box_signed_distance`) and P#b's Jacobian by arm (`nlp.Group.first`), the defaults,
against the baseline of JAX's own forward mode through the formulas (`kinematics._elements`,
`geometry._box_signed_distance`), in one run.

Each problem of Task 2 is posed by a dry plan (every row carried); each evaluator is jitted anew per
mode (one compilation, not timed), then called `--repeats` times at the planner's x0 with random
row multipliers; the two modes alternate per problem. Prints the machine and medians in ms.

    python benchmarks/evaluators.py [--repeats 30] [--problems P1a1 P1b P2b P3b]
"""

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as onp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan import geometry as G  # noqa: E402
from jaxplan import kinematics as K  # noqa: E402
from jaxplan import nlp  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import load_scene  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402

PLAIN_FK = lambda pf, q, dh, T0, hand: K._elements(pf, q, dh, T0, hand)  # noqa: E731
MODES = {"JAX's own": (PLAIN_FK, G._box_signed_distance, False),
         "FK rule": (K.chain_elements, G._box_signed_distance, False),
         "FK + box rules": (K.chain_elements, G.box_signed_distance, False),
         "+ J by arm": (K.chain_elements, G.box_signed_distance, True)}
"""(forward kinematics, box distance, the groups' first-order rules `nlp.Group.first`) per mode: JAX's
own forward mode through the formulas, or the rules; without the groups' rules J is forward mode
through each group's function along every column."""
DEFAULT = (K.chain_elements, G.box_signed_distance)


def without_first(prog):
    """prog with forward mode for every group's J (no `Group.first`)."""
    groups = tuple(dataclasses.replace(g, first=None) for g in prog.layout.groups)
    return dataclasses.replace(prog, layout=dataclasses.replace(prog.layout, groups=groups))


def top_rows_hessian(prog, x, lam):
    return nlp.lagrangian_hessian(prog, x, lam, 1.0, 256)


def fresh_jit(fn):
    """jax.jit of a new function object: traced again (jit's cache is per function)."""
    return jax.jit(lambda *a: fn(*a))


def median_ms(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--problems", nargs="+", default=["P1a1", "P1b", "P2b", "P3b"])
    args = ap.parse_args()
    pl = TaskPlanner(load_scene("task2"), dry=True)
    pl.plan()
    posed = {q.name: q for q in pl.posed}  # the last posing of each name (a P#b's last sample set)
    print(f"machine: {machine()}; JAX device: {jax.devices()[0].platform}")
    print(f"{'problem':8s} {'n':>3s} {'rows':>6s} {'mode':15s} {'(f, g) ms':>10s} {'first ms':>9s} {'hessian ms':>11s} "
          f"{'K=256 ms':>9s}")
    rng = onp.random.default_rng(0)
    for name in args.problems:
        prog, x = posed[name].program, jnp.asarray(posed[name].x0, jnp.float64)
        lam = jnp.asarray(rng.uniform(0.0, 1.0, prog.m))
        for mode, (fk, box, rule) in MODES.items():
            K.chain_elements, G.box_signed_distance = fk, box
            p = prog if rule else without_first(prog)
            try:
                ms = [median_ms(fresh_jit(ev), a, args.repeats) for ev, a in (
                    (nlp.objective_and_rows, (p, x)), (nlp.first_order, (p, x)),
                    (nlp.lagrangian_hessian, (p, x, lam, 1.0)), (top_rows_hessian, (p, x, lam)))]
            finally:
                K.chain_elements, G.box_signed_distance = DEFAULT
            print(f"{name:8s} {prog.n:3d} {prog.m:6d} {mode:15s} {ms[0]:10.2f} {ms[1]:9.2f} {ms[2]:11.2f} "
                  f"{ms[3]:9.2f}", flush=True)


if __name__ == "__main__":
    main()
