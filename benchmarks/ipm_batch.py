"""The JAX IPM on a batch of perturbed Task 2 P1a1 problems, against IPOPT per lane, from the same starts.

Lane k is the throughput benchmark's case k (benchmarks/throughput.py: each hand's column and its
grasp target moved together by a translation uniform in ±30 mm per world axis, the issue's
perturbation). Its P1a1 is posed by a dry plan and started as the planner starts it
(`strategies.first_start`): from its hand-pose IK point, with the warm-start options where the IK
converged (IK column y), else with the default options (n); every row carried. The IPM solves all
lanes together (`IpmSolver.solve_many`: stacked, one layout, lanes leave the batch as they stop);
IPOPT solves each lane alone. Where a solver fails, the lane's hand goals are checked for
reachability (perturb.least_hand_residuals: the least scaled IK residual of 240 starts within the
joint limits; r² > 2: no posture meets the hand rows, clearances ignored). Prints the failing lanes
(or every lane with --verbose), the agreement counts (same optimum: f within 1e-6 relative; another
minimum; one or both failing), over all lanes and over those with reachable goals, the IPM's batch
time without compilation and IPOPT's median time per lane. `--search K`: for every lane with
reachable goals where both fail, the hand-pose IK from K uniform draws within the joint limits (120
steps each) and the IPM from every draw whose IK converged (warm options): how many converge, and
at the start that ends least violated, its largest violation and which row families it violates.

    python benchmarks/ipm_batch.py [--lanes 16] [--verbose] [--search 64]  # README: --lanes 256 --search 64
"""

import argparse
import collections
import functools
import sys
import time
from pathlib import Path

import numpy as onp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from perturb import least_hand_residuals  # noqa: E402
from throughput import perturbed_cases  # noqa: E402

from jaxplan import strategies  # noqa: E402
from jaxplan._config import compile_seconds  # noqa: E402
from jaxplan.ipm import IpmSolver  # noqa: E402
from jaxplan.ipopt import IpoptSolver  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import load_scene  # noqa: E402
from jaxplan.sweeps import Target, split_case  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402

CLASSES = ("same optimum", "other minimum", "IPM fails, IPOPT solves", "IPOPT fails, IPM solves", "both fail")


def posed_lanes(count: int):
    """[(program, x0), ...] of the cases' P1a1, and their IK starts [(x, info), ...]."""
    target = Target(load_scene("task2"), movements=1)
    posed = []
    for case in perturbed_cases(target.scene, count):
        pl = TaskPlanner(split_case(target, case)[0], dry=True, movements=1)
        pl.plan()
        posed.append((pl.posed[0].program, pl.posed[0].x0))
    return posed, strategies.ik_start_many([p for p, _ in posed], [x for _, x in posed])


def search_starts(program, x0, count: int, seed: int, solver):
    """The IPM from the converged hand-pose IK points of `count` uniform draws in the joint limits:
    (IK points converged, statuses of the solves, the least-violated solve's Solution or None)."""
    import jax
    import jax.numpy as jnp

    from jaxplan import ik

    robot, _, qref, gp, gx, gz, dho, lo, hi = strategies._ik_args(program, x0)
    u = jax.random.uniform(jax.random.PRNGKey(seed), (count,) + qref.shape, jnp.float64)
    Q, r = _search_ik_program()(lo + (hi - lo) * u, (robot, qref, gp, gx, gz, dho, lo, hi))
    conv = onp.nonzero(onp.all(onp.asarray(r) < ik.CONVERGED, axis=1))[0]
    if not len(conv):
        return 0, [], None
    out = solver.solve_many([(program, onp.asarray(Q[k]).ravel(), None, solver.warm_options) for k in conv])
    best = min((s for s, _ in out), key=lambda s: s.max_violation)
    return len(conv), [int(s.status) for s, _ in out], best


def _search_ik(seeds, a):
    from jaxplan import ik

    return ik.hand_pose_ik(a[0], seeds, *a[1:], steps=120)


@functools.cache
def _search_ik_program():
    """`_search_ik` of stacked draws, compiled once per process."""
    import jax

    return jax.jit(jax.vmap(_search_ik, in_axes=(0, None)))


def violated_families(program, sol) -> dict:
    """{family: its least row value at sol} for the masked families with a row below −1e-6."""
    g, mask = onp.asarray(sol.g), onp.asarray(program.row_mask, bool)
    out = {}
    for name, spans in program.layout.family_slices.items():
        v = min((g[a:b][mask[a:b]].min() for a, b in spans if mask[a:b].any()), default=onp.inf)
        if v < -1e-6:
            out[name] = float(v)
    return out


def classify(ipm_ok: bool, ipopt_ok: bool, f_ipm: float, f_ipopt: float) -> str:
    if ipm_ok and ipopt_ok:
        return CLASSES[0] if abs(f_ipm - f_ipopt) <= 1e-6 * abs(f_ipopt) else CLASSES[1]
    return {(False, True): CLASSES[2], (True, False): CLASSES[3]}.get((ipm_ok, ipopt_ok), CLASSES[4])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lanes", type=int, default=16)
    ap.add_argument("--verbose", action="store_true", help="print every lane, not only the failing ones")
    ap.add_argument("--search", type=int, default=0, metavar="K",
                    help="for reachable lanes where both fail: the IPM from the IK points of K random draws")
    args = ap.parse_args()
    if args.search < 0:
        ap.error(f"--search {args.search}: expected a count >= 0 (0: no search)")
    t0 = time.perf_counter()
    posed, iks = posed_lanes(args.lanes)
    t_pose = time.perf_counter() - t0
    ipm_solver, ipopt_solver = IpmSolver(), IpoptSolver()
    jobs = [(p, *strategies.first_start(ipm_solver, x, info)) for (p, _), (x, info) in zip(posed, iks)]
    t0, c0 = time.perf_counter(), compile_seconds()
    ipm = ipm_solver.solve_many([(p, x, None, warm) for p, x, warm in jobs])
    t_ipm, c_ipm = time.perf_counter() - t0, compile_seconds() - c0
    ipopt, t_ipopt = [], []
    for (p, x, _), (_, info) in zip(jobs, iks):
        t0 = time.perf_counter()
        ipopt.append(ipopt_solver.solve(p, x, warm=strategies.first_start(ipopt_solver, x, info)[1])[0])
        t_ipopt.append(time.perf_counter() - t0)
    print(f"machine: {machine()}; {len(jobs)} lanes of Task 2 P1a1, columns and targets ±30 mm, one layout "
          f"(posing and IK starts {t_pose:.0f} s)")
    print(f"{'lane':>4} {'IK':>3} {'IPM st':>6} {'it':>4} {'IPM f':>14} {'IPOPT st':>8} {'it':>5} {'IPOPT f':>14}"
          f"  {'least r² (right, left)':>22}  class")
    counts = {"all": collections.Counter(), "reachable": collections.Counter()}
    unreachable, blocked = 0, []
    for i, ((a, _), b, (_, info)) in enumerate(zip(ipm, ipopt, iks)):
        a_ok, b_ok = int(a.status) in (0, 1), int(b.status) in (0, 1)
        key = classify(a_ok, b_ok, float(a.f), float(b.f))
        r2 = least_hand_residuals(*posed[i]) if not (a_ok and b_ok) else onp.zeros(2)
        reachable = bool(onp.all(r2 <= 2.0))
        unreachable += not reachable
        counts["all"][key] += 1
        if reachable:
            counts["reachable"][key] += 1
        if args.verbose or not (a_ok and b_ok):
            r2s = f"{r2[0]:.3g}, {r2[1]:.3g}" if not (a_ok and b_ok) else "-"
            print(f"{i:>4} {'y' if info['converged'] else 'n':>3} {int(a.status):>6} {int(a.iterations):>4} "
                  f"{float(a.f):>14.10g} {int(b.status):>8} {int(b.iterations):>5} {float(b.f):>14.10g}  {r2s:>22}  "
                  f"{key}{'' if reachable else ' (unreachable)'}")
        if args.search and reachable and key == CLASSES[4]:
            blocked.append(i)
    if blocked:
        print(f"reachable lanes where both fail, the IPM from the IK points of {args.search} random draws each:")
        solved = 0
        for i in blocked:
            conv, statuses, best = search_starts(*posed[i], args.search, i, ipm_solver)
            ok = sum(s in (0, 1) for s in statuses)
            solved += ok > 0
            worst = "" if best is None else (f"; least max violation {best.max_violation:.3g}, violated: " + ", ".join(
                f"{k} {v:.3g}" for k, v in violated_families(posed[i][0], best).items()))
            print(f"  lane {i}: {conv} IK points converged, {ok} converge from them, statuses "
                  f"{dict(collections.Counter(statuses))}{worst}")
        print(f"  {solved} of {len(blocked)} such lanes converge from some draw")
    for name, c in counts.items():
        n = sum(c.values())
        ipm_ok = c[CLASSES[0]] + c[CLASSES[1]] + c[CLASSES[3]]
        ipopt_ok = c[CLASSES[0]] + c[CLASSES[1]] + c[CLASSES[2]]
        print(f"{name} lanes ({n}): IPM converges {ipm_ok} ({100 * ipm_ok / max(n, 1):.1f} %), IPOPT {ipopt_ok} "
              f"({100 * ipopt_ok / max(n, 1):.1f} %); " + "; ".join(f"{k} {c[k]}" for k in CLASSES))
    print(f"goals unreachable within the joint limits (least r² > 2): {unreachable} lanes")
    print(f"IPM batch: {t_ipm - c_ipm:.2f} s without compilation ({1e3 * (t_ipm - c_ipm) / len(jobs):.1f} ms per "
          f"lane; compile {c_ipm:.1f} s); IPOPT per lane: median {1e3 * onp.median(t_ipopt):.0f} ms, "
          f"total {sum(t_ipopt):.1f} s")


if __name__ == "__main__":
    main()
