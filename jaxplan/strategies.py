"""How a posed problem is solved: starts, row screening and retries, composed over any solver.

A solver is any object with `solve(program, x0, start=None, warm=None) -> (Solution, SolveStats)`,
`exact_hessian`, `warm_options` (its options for a start near a solution) and `retry_options` (a
tuple of option sets to try after a failure), e.g. `ipopt.IpoptSolver`. The strategies here only
read the program (its row mask, row scale, distance objective and data) and pass edited programs to
the solver:
- known optimum: a weighted-distance program whose x̄ satisfies every row is solved at x̄;
- least-distance start: linearized least-distance QP steps give a primal–dual start;
- row screening: an active-set wrapper that only edits the row mask;
- the P#a hand-pose IK start, the reaching fallback and multi-start retries;
- P#b retries with other warm-start options.
One frozen `SolvePolicy` holds the choices; the outcome is a `Solved` record.
"""

import dataclasses
import time

import jax.numpy as jnp
import numpy as onp

from . import ik, nlp
from .problems import reach_program
from .robot import arm_slice
from .solution import NOT_SOLVED, Solution, SolveStats, max_violation

START_METHODS = ("ik", "previous")
"""P#a initial guess: "ik" (hand-pose IK from the previous posture, then the solver warm-started from
it when it puts both hands on their goals) or "previous" (the previous posture, as HUMP)."""


def check_start(start: str) -> str:
    """`start` if it is one of START_METHODS, else a ValueError naming it."""
    if start not in START_METHODS:
        raise ValueError(f"start: expected one of {list(START_METHODS)}, got {start!r}")
    return start


SCREEN_ROUNDS = 10  # row screening: at most this many solves
KNOWN_OPTIMUM = "Solve_Succeeded: the start is feasible and a known global minimum (no solver run)"


@dataclasses.dataclass(frozen=True)
class SolvePolicy:
    """The choices of how problems are solved (one value replaces the planner's flags)."""

    start: str = "ik"
    """P#a initial guess, one of START_METHODS."""
    known_optimum: bool = True
    """P#b: when x̄ (θ_b = θ_0) satisfies every row, return it without the solver."""
    least_distance: bool = True
    """P#b: the solver starts from least-distance QP steps (its objective is a distance to x̄)."""
    screen: float | None = 10.0
    """Row screening threshold on c·g (None: every row carried)."""
    screen_scaling: tuple = ()
    """((family, c), ...) of the screening test (1 for the others)."""
    retries: int = 0
    """P#a: after a failed solve and the reaching fallback, the solver again from the multi-start IK
    of up to this many further seed sets; P#b: from x0 with up to this many of the solver's retry_options."""
    dry: bool = False
    """Pose only: the start stands for the solution (status NOT_SOLVED)."""


@dataclasses.dataclass(frozen=True)
class Posed:
    """A problem as a planner poses it: what a driver solves (and a benchmark can solve again)."""

    name: str
    kind: str
    """"P#a" or "P#b"."""
    program: nlp.Program
    x0: onp.ndarray
    """The planner's initial guess (P#a: the previous posture, before the IK start)."""


@dataclasses.dataclass(frozen=True)
class Solved:
    """A solved `Posed`: the solution, how it was reached, and what was tried first."""

    solution: Solution
    stats: SolveStats
    start: dict
    """How the initial guess was found (method, and for the IK start its residuals and time)."""
    fallback: dict | None = None
    """Set when the first solve failed: what was tried next, with statuses."""


def _screen_vector(policy: SolvePolicy, program) -> onp.ndarray:
    return program.layout.family_vector(dict(policy.screen_scaling))


def with_mask(program, mask):
    """The program with another row mask (the only edit a strategy makes to the rows)."""
    return dataclasses.replace(program, row_mask=jnp.asarray(mask, bool))


# --------------------------------------------------------------------------- starts


def known_optimum(program, x) -> tuple | None:
    """(Solution, SolveStats) at x when the caller knows x minimizes f without the rows (x = x̄ of a
    distance objective): if x is inside the bounds and every masked row holds (g ≥ 0), x is the
    global minimum, solved with no iteration; else None."""
    x = onp.asarray(x, dtype=onp.float64)
    compile_time = nlp.warm_up(program, x)
    t0 = time.perf_counter()
    f, g = nlp.values(program, x)
    g = onp.asarray(g)
    mask = onp.asarray(program.row_mask, bool)
    lo, hi = onp.asarray(program.lower), onp.asarray(program.upper)
    ok = bool(onp.all(g[mask] >= 0.0) and onp.all(x >= lo) and onp.all(x <= hi))
    t = time.perf_counter() - t0
    if not ok:
        return None
    n = len(x)
    sol = Solution(x=x.copy(), f=float(f), g=g, mult_g=onp.zeros(len(g)), mult_lower=onp.zeros(n),
                   mult_upper=onp.zeros(n), status=0, iterations=0, max_violation=0.0)
    return sol, SolveStats(message=KNOWN_OPTIMUM, solve_time=t, eval_time=t, compile_time=compile_time,
                           rows_passed=0, solves=0)


def least_distance_start(program, x, row_scale):
    """Least-distance QP steps from x on the masked rows (`least_distance.sequential_ldp`, rows
    scaled by `row_scale` (m,)): (LdpStart, a Solution-shaped primal–dual start or None)."""
    from .least_distance import sequential_ldp

    rows = onp.nonzero(onp.asarray(program.row_mask, bool))[0]

    def linearize(z):
        _, _, g, J = nlp.first(program, z)
        return onp.asarray(g)[rows], onp.asarray(J)[rows]

    d = program.distance
    lo, hi = onp.asarray(program.lower, float), onp.asarray(program.upper, float)
    st = sequential_ldp(linearize, x, onp.asarray(d.w, float), onp.asarray(d.x_bar, float), lo, hi,
                        onp.asarray(row_scale)[rows])
    if st.step is None:
        return st, None
    mult = onp.zeros(program.layout.m)
    mult[rows] = st.step.mult_g
    return st, Solution(x=st.x, f=0.0, g=onp.zeros(0), mult_g=mult, mult_lower=st.step.mult_lo,
                        mult_upper=st.step.mult_hi, status=NOT_SOLVED, iterations=0, max_violation=0.0)


def ik_start(program, x0, seed: int = 0):
    """Hand-pose IK of a posed P#a from x0 (then from several starts when that one does not
    converge): (x (14,), info with the residuals, whether they are below ik.CONVERGED, and the time
    spent). seed > 0: the multi-start IK alone, with that seed's random starts (a retry)."""
    d = program.data
    qref = onp.stack([onp.asarray(d.q_ref)[arm_slice(s)] for s in (0, 1)])
    lo, hi = (jnp.reshape(a, (2, 7)) for a in (program.lower, program.upper))
    args = (d.robot, jnp.asarray(onp.reshape(x0, (2, 7))), jnp.asarray(qref), d.goal_pos, d.goal_x,
            d.goal_z, d.d_ho, lo, hi)
    info = {"method": "ik", "starts": 1, "time_s": 0.0, "compile_time_s": 0.0}
    calls = [(ik.multi_start_ik_jit, {"seed": seed})] if seed else [(ik.hand_pose_ik_jit, {}),
                                                                  (ik.multi_start_ik_jit, {})]
    for fn, kw in calls:
        (q, res), t, tc = nlp.timed(fn, *args, **kw)
        info["time_s"] += t
        info["compile_time_s"] += tc
        res = onp.asarray(res)
        if onp.all(res < ik.CONVERGED):
            break
        info["starts"] = 2 + ik.MULTI_START_RANDOM
    info["residuals"] = res.tolist()
    info["converged"] = bool(onp.all(res < ik.CONVERGED))
    return onp.asarray(q).ravel(), info


def _solve_once(solver, program, x0, warm, least_distance, scale):
    """One solve on the program's rows: from least-distance steps when asked (and consistent), else
    from x0 with the `warm` options."""
    if not least_distance:
        return solver.solve(program, x0, warm=warm)
    t0 = time.perf_counter()
    ldp, start = least_distance_start(program, x0, scale)
    t = time.perf_counter() - t0
    sol, stats = solver.solve(program, x0, start=start, warm=warm)
    return sol, dataclasses.replace(stats, solve_time=stats.solve_time + t, eval_time=stats.eval_time + t,
                                    ldp_steps=ldp.steps)


def screened(solver, program, x0, threshold, scale, warm=None, least_distance=False):
    """Solve with row screening: the solver carries only the masked rows with c·g < threshold at
    x0 (c = `scale`, (m,)); at its solution every masked row is evaluated, and if one left out is
    below threshold/2 (or violated), the rows below the threshold there are added and the solver
    runs again from that solution (at most SCREEN_ROUNDS runs). The result is a solution of the full
    program: every left-out row is inactive, with a zero multiplier. threshold None: one solve."""
    mask = onp.asarray(program.row_mask, bool)
    lo, hi = onp.asarray(program.lower, float), onp.asarray(program.upper, float)
    x_start = onp.clip(onp.asarray(x0, dtype=onp.float64), lo, hi)
    passed = mask.copy()
    if threshold is not None:
        _, g0 = nlp.values(program, x_start)
        passed &= onp.asarray(g0) * scale < threshold
    runs, iterations = [], 0
    while True:
        sol, stats = _solve_once(solver, with_mask(program, passed), x_start, warm, least_distance, scale)
        runs.append(stats)
        iterations += int(sol.iterations)
        if threshold is None:
            break
        g = onp.asarray(sol.g)
        left = mask & ~passed
        if not onp.any(left & (g * scale < 0.5 * threshold)) or len(runs) >= SCREEN_ROUNDS:
            break
        passed |= mask & (g * scale < threshold)
        x_start = onp.asarray(sol.x)
    sol = dataclasses.replace(sol, iterations=iterations,
                              max_violation=max_violation(sol.x, sol.g, mask, lo, hi))
    return sol, runs[0].plus(*runs[1:])


def _dry(program, x0):
    lo, hi = onp.asarray(program.lower, float), onp.asarray(program.upper, float)
    x = onp.clip(onp.asarray(x0, float), lo, hi)
    f, g = nlp.values(program, x)
    n, m = len(x), program.layout.m
    sol = Solution(x=x, f=float(f), g=onp.asarray(g), mult_g=onp.zeros(m), mult_lower=onp.zeros(n),
                   mult_upper=onp.zeros(n), status=NOT_SOLVED, iterations=0, max_violation=float("nan"))
    return Solved(sol, SolveStats(message="not solved (dry run)", solves=0), {"method": "dry"})


# --------------------------------------------------------------------------- the problems


def solve(policy: SolvePolicy, solver, posed: Posed) -> Solved:
    """Solve a posed P#a or P#b as the policy says."""
    if policy.dry:
        return _dry(posed.program, posed.x0)
    if posed.kind == "P#b":
        return solve_bounce(policy, solver, posed)
    return solve_final(policy, solver, posed)


def solve_bounce(policy: SolvePolicy, solver, posed: Posed) -> Solved:
    """θ_b = θ_0 when it satisfies every row (`known_optimum`), else the solver with screening, from
    the point and multipliers of least-distance QP steps (`least_distance`) or from x0 with
    the solver's warm options; after a failure, up to `retries` more solves from x0 with its
    retry_options."""
    p, scale = posed.program, _screen_vector(policy, posed.program)
    if policy.known_optimum:
        # f is 0 only at x̄: if that satisfies every row, it is the optimum
        done = known_optimum(p, p.distance.x_bar)
        if done is not None:
            return Solved(*done, {"method": "known_optimum"})
    sol, stats = screened(solver, p, posed.x0, policy.screen, scale, solver.warm_options, policy.least_distance)
    if stats.ldp_steps:
        start = {"method": "least_distance", "steps": stats.ldp_steps}
    else:
        start = {"method": "previous"}
        if policy.least_distance:
            start["least_distance"] = "the linearized rows are inconsistent"
    if sol.success or not policy.retries:
        return Solved(sol, stats, start)
    # Retries from x0 with other barrier strategies (a warm start near an infeasible region can
    # stall in local infeasibility; adaptive μ or the preset's μ_0 explore more)
    runs, iterations = [stats], int(sol.iterations)
    fallback = {"first_status": int(sol.status), "retries": []}
    for options in solver.retry_options[:policy.retries]:
        sol, stats = screened(solver, p, posed.x0, policy.screen, scale, options)
        runs.append(stats)
        iterations += int(sol.iterations)
        fallback["retries"].append({"options": options, "status": int(sol.status)})
        if sol.success:
            break
    return Solved(dataclasses.replace(sol, iterations=iterations), runs[0].plus(*runs[1:]), start, fallback)


def solve_final(policy: SolvePolicy, solver, posed: Posed) -> Solved:
    """The hand-pose IK start (`start="ik"`) and the solver warm-started from it when it converged
    (with row screening, under an exact Hessian), else from x0; if that fails, the reaching program
    from x0 and the problem from its solution; then up to `retries` multi-start IK seed sets.
    Iterations and times of every run (and of the IK) add up."""
    p, x0 = posed.program, posed.x0
    scale = _screen_vector(policy, p)
    x_start, warm, start = x0, {}, {"method": "previous"}
    if policy.start == "ik":
        x_ik, start = ik_start(p, x0)
        if start["converged"]:
            x_start, warm = x_ik, solver.warm_options
    # Near the solution (a converged IK start), the solver carries only the rows within reach of
    # activity; not with the L-BFGS Hessian (hump), which then fails Task 1's P2a1 (3000
    # iterations with its 8 nearest rows, 43 with all 118; measured).
    exact = solver.exact_hessian
    screen = policy.screen if start.get("converged") and exact else None
    sol, stats = screened(solver, p, x_start, screen, scale, warm)
    stats = stats.plus(extra_time=start.get("time_s", 0.0), extra_compile=start.get("compile_time_s", 0.0))
    if sol.success:
        return Solved(sol, stats, start)
    # Fallback: reach the goal without the thin hand rows first (a collision-free posture near the
    # target), then solve P#a from there.
    first = sol
    r_sol, r_stats = solver.solve(reach_program(p), x0)
    sol, last = solver.solve(p, r_sol.x)
    fallback = {"first_status": int(first.status), "reach_status": int(r_sol.status),
                "reach_iterations": int(r_sol.iterations)}
    runs = [stats, r_stats, last]
    iterations = int(first.iterations) + int(r_sol.iterations) + int(sol.iterations)
    extra = 0.0
    for seed in range(1, policy.retries + 1):  # multi-start IK with other seeds
        if sol.success:
            break
        x_ik, info = ik_start(p, x0, seed)
        extra += info["time_s"]
        if not info["converged"]:
            fallback.setdefault("retries", []).append({"seed": seed, "ik_converged": False})
            continue
        sol, last = screened(solver, p, x_ik, policy.screen if exact else None, scale, solver.warm_options)
        runs.append(last)
        iterations += int(sol.iterations)
        fallback.setdefault("retries", []).append({"seed": seed, "status": int(sol.status)})
    return Solved(dataclasses.replace(sol, iterations=iterations), runs[0].plus(*runs[1:], extra_time=extra),
                  start, fallback)
