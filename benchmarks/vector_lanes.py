"""How many lanes of an IPM batch to vectorize together: `ipm.solve_lanes` with width None (every
lane in one vmapped program, compacted between segments), 1 (one lane after another inside one
compiled call) and 4, on the same lanes, in one process.

Lanes: Task 2 movement 1 of the throughput benchmark's perturbed cases (benchmarks/throughput.py,
±30 mm). P1a1: posed by a dry plan, from its hand-pose IK start with the warm options (as
benchmarks/ipm_batch.py). P1b: each case planned with the IPM one after another
(`TaskPlanner(solver="ipm")`), its first posed P1b (first sample set) solved again from the
planner's x0 with the warm options, every row carried (the hard start that the least-distance steps
avoid: tens of iterations per lane). Prints per width: the median wall time of `repeats` calls
after a first (compiling) one, the lanes' iterations in all, ms per lane-iteration, and the largest
relative |Δf| against width 1 (vectorized arithmetic's roundoff can change a fragile lane's path).

    python benchmarks/vector_lanes.py [--lanes 8] [--repeats 3] [--hessian-rows K]
"""

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as onp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from ipm_batch import posed_lanes  # noqa: E402
from throughput import perturbed_cases  # noqa: E402

from jaxplan import ipm, nlp  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import load_scene  # noqa: E402
from jaxplan.sweeps import Target, split_case  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402


def bounce_lanes(count: int):
    """[(program, x0), ...]: the first posed P1b of each case's IPM plan of movement 1, one layout."""
    target = Target(load_scene("task2"), movements=1)
    out = []
    for case in perturbed_cases(target.scene, 4 * count):
        scene, overrides = split_case(target, case)
        pl = TaskPlanner(scene, None, overrides, movements=1, solver="ipm")
        pl.plan()
        b = next(b for b in pl.posed if b.kind == "P#b")
        if not out or nlp.shape_key(b.program) == nlp.shape_key(out[0][0]):
            out.append((b.program, b.x0))
        if len(out) == count:
            break
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hessian-rows", type=int, help="IpmConfig.hessian_rows (default: the IpmSolver's)")
    args = ap.parse_args()
    solver = ipm.IpmSolver()
    base = solver.run_config(solver.warm_options)
    if args.hessian_rows is not None:
        base = dataclasses.replace(base, hessian_rows=args.hessian_rows)
    t0 = time.perf_counter()
    posed, iks = posed_lanes(2 * args.lanes)
    sets = {"P1a1": [(p, x) for (p, _), (x, _) in zip(posed, iks)],
            "P1b": bounce_lanes(args.lanes)}
    print(f"machine: {machine()}; IPM config warm options, hessian_rows {base.hessian_rows}; "
          f"lanes posed in {time.perf_counter() - t0:.0f} s")
    print("| problem | rows | lanes | width | median s | lane-iterations | ms per lane-iteration | max rel. diff f |")
    print("|---|---|---|---|---|---|---|---|")
    for name, lanes in sets.items():
        programs = [p for p, _ in lanes]
        starts = [ipm.make_start(p, x, base) for p, x in lanes]
        ref = None
        for width in (1, None, 4):
            sols = ipm.solve_lanes(programs, starts, base, 40, width)  # compiles
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                sols = ipm.solve_lanes(programs, starts, base, 40, width)
                times.append(time.perf_counter() - t0)
            its = int(onp.sum(sols.iterations))
            f = onp.asarray(sols.f)
            ref = f if ref is None else ref
            diff = float(onp.max(onp.abs(f - ref) / onp.maximum(onp.abs(ref), 1e-300)))
            med = statistics.median(times)
            print(f"| {name} | {int(programs[0].layout.m)} | {len(lanes)} | {width or 'all'} | {med:.3f} | {its} | "
                  f"{1e3 * med / max(its, 1):.2f} | {diff:.1e} |", flush=True)


if __name__ == "__main__":
    main()
