"""How a posed problem is solved: starts, row screening and retries, composed over any solver.

A solver is any object with `solve(program, x0, start=None, warm=None) -> (Solution, SolveStats)`,
`exact_hessian`, `warm_options` (its options for a start near a solution), `local_options` (for a
start that is not near a solution but whose nearest local solution is wanted: a P#b's x0 where the
least-distance steps give no start), `retry_options` (a tuple of option sets to try after a
failure) and optionally `infeasible_options` (merged over a lane's options where its least-distance
steps give no start: its linearized rows are inconsistent there), e.g. `ipopt.IpoptSolver`. The strategies here only
read the program (its row mask, row scale, distance objective and data) and pass edited programs to
the solver:
- known optimum: a weighted-distance program whose x̄ satisfies every row is solved at x̄;
- least-distance start: linearized least-distance QP steps give a primal–dual start;
- row screening: an active-set wrapper that hands the solver the screened rows' program
  (`nlp.restrict`: only those rows computed, where the program's groups can) or edits the row mask;
- the P#a hand-pose IK start, the reaching fallback and multi-start retries;
- P#b retries with other warm-start options.
One frozen `SolvePolicy` holds the choices; the outcome is a `Solved` record.
"""

import dataclasses
import functools
import time

import jax
import numpy as onp

from . import ik, nlp
from ._config import compile_seconds
from .exported import Exported
from .problems import HAND_FAMILIES, hand_program, reach_program
from .robot import arm_slice
from .solution import NOT_SOLVED, Solution, SolveStats, max_violation

START_METHODS = ("ik", "previous")
"""P#a initial guess: "ik" (hand-pose IK from the previous posture, then the solver from its point,
warm-started where it puts both hands on their goals: `first_start`) or "previous" (the previous
posture, as HUMP)."""


def check_start(start: str) -> str:
    """`start` if it is one of START_METHODS, else a ValueError naming it."""
    if start not in START_METHODS:
        raise ValueError(f"start: expected one of {list(START_METHODS)}, got {start!r}")
    return start


SCREEN_ROUNDS = 10  # row screening: at most this many solves
NO_SETTLED_START = "not solved: the least-distance steps found no start"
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
    hand_start: bool = True
    """P#a: where the IK converged, the solver starts from the KKT point of the hand rows alone
    (`hand_start_many`: primal–dual), where it is one and satisfies every row."""
    restrict_rows: bool = True
    """The solver gets a program that computes only the screened rows (`nlp.restrict`, where its
    groups can: P#b), not every row with the others off the mask."""
    screen: float | None = 10.0
    """Row screening threshold on c·g (None: every row carried)."""
    screen_scaling: tuple = ()
    """((family, c), ...) of the screening test (1 for the others)."""
    other_starts: bool = True
    """P#b: where the first solve and any retries failed, least-distance steps from each of the posed
    problem's `other_starts`, the solver from those that settle (`least_distance` on); the
    successful solve of least objective is kept."""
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
    known_optimum: bool = True
    """P#b: whether x̄ may satisfy every row (SolvePolicy.known_optimum's test). False where the
    planner knows a row breaks there: a refinement, whose added samples or earlier rows do."""
    other_starts: tuple = ()
    """P#b: further initial guesses (n,), tried where the first solve and any retries failed
    (SolvePolicy.other_starts)."""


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
    """The program with another row mask (all rows computed, the others never constrain)."""
    return nlp.with_rows(program, row_mask=mask)


# --------------------------------------------------------------------------- starts


def known_optimum(program, x) -> tuple | None:
    """(Solution, SolveStats) at x when the caller knows x minimizes f without the rows (x = x̄ of a
    distance objective): if x is inside the bounds and every masked row holds (g ≥ 0), x is the
    global minimum, solved with no iteration; else None."""
    x = onp.asarray(x, dtype=onp.float64)
    t0, c0 = time.perf_counter(), compile_seconds()
    f, g = nlp.values(program, x)  # only (f, g): a solver compiles its own evaluators when it runs
    g = onp.asarray(g)
    mask = onp.asarray(program.row_mask, bool)
    lo, hi = onp.asarray(program.lower), onp.asarray(program.upper)
    ok = bool(onp.all(g[mask] >= 0.0) and onp.all(x >= lo) and onp.all(x <= hi))
    compile_time = compile_seconds() - c0
    t = max(0.0, time.perf_counter() - t0 - compile_time)
    if not ok:
        return None
    n = len(x)
    sol = Solution(x=x.copy(), f=float(f), g=g, mult_g=onp.zeros(len(g)), mult_lower=onp.zeros(n),
                   mult_upper=onp.zeros(n), status=0, iterations=0, max_violation=0.0)
    return sol, SolveStats(message=KNOWN_OPTIMUM, solve_time=t, eval_time=t, compile_time=compile_time,
                           rows_passed=0, solves=0)


def primal_dual_start(program, x, rows, mult, zl, zu, g=None) -> Solution:
    """A primal–dual start (a Solution-shaped estimate, status NOT_SOLVED): x, the multipliers `mult`
    of the rows `rows` (indices into the program's m rows, or a slice; 0 for the others), the bounds'
    zl, zu; g: the rows (m,) at x where they were evaluated (else none, (0,))."""
    mult_g = onp.zeros(program.layout.m)
    mult_g[rows] = mult
    return Solution(x=onp.asarray(x, float), f=0.0, g=onp.zeros(0) if g is None else onp.asarray(g, float),
                    mult_g=mult_g, mult_lower=onp.asarray(zl, float), mult_upper=onp.asarray(zu, float),
                    status=NOT_SOLVED, iterations=0, max_violation=0.0)


def least_distance_start_many(programs, xs, row_scales) -> list:
    """Least-distance QP steps from each x on its program's masked rows, rows scaled by the
    row_scales (m,) (`least_distance.program_steps_lanes`: each layout's lanes, stacked and padded
    as `nlp.padded`, in one compiled call; the padding lanes take no step). ([(LdpStart of the lane
    (numpy), a Solution-shaped primal–dual start or None), ...], compile seconds)."""
    from .least_distance import program_steps_lanes

    c0 = compile_seconds()
    groups = {}
    for i, p in enumerate(programs):
        groups.setdefault(nlp.shape_key(p), []).append(i)
    out = [None] * len(programs)
    for idx in groups.values():
        pad = nlp.padded(idx)
        starts = program_steps_lanes(nlp.host_stack([programs[i] for i in pad]),
                                     onp.stack([onp.asarray(xs[i], dtype=onp.float64) for i in pad]),
                                     onp.stack([onp.asarray(row_scales[i], dtype=onp.float64) for i in pad]),
                                     onp.arange(len(pad)) < len(idx))  # the padding lanes take no step
        for k, i in enumerate(idx):
            st = jax.tree_util.tree_map(lambda a: a[k], starts)
            out[i] = (st, primal_dual_start(programs[i], st.x, slice(None), st.mult_g, st.mult_lo, st.mult_hi)
                      if st.started else None)
    return out, compile_seconds() - c0


def _ik_args(program, x0):
    d = program.data
    qref = onp.stack([onp.asarray(d.q_ref)[arm_slice(s)] for s in (0, 1)])
    lo, hi = (onp.reshape(onp.asarray(a), (2, 7)) for a in (program.lower, program.upper))
    return (d.robot, onp.reshape(onp.asarray(x0, float), (2, 7)), qref, d.goal_pos, d.goal_x, d.goal_z, d.d_ho,
            lo, hi)


_IK_FIRST = Exported("ik-first", jax.vmap(lambda a: ik.hand_pose_ik(*a)))
_IK_MULTI = Exported("ik-multi", jax.vmap(lambda a, seed: ik.multi_start_ik(*a, seed=seed), (0, None)))


def _arm_multi_start(lane):
    """`ik.arm_multi_start` of one arm-lane ((robot, side, u, is_ref, q_ref, goal_pos, goal_x, goal_z,
    d_ho, lo, hi), (θ, residual) of its first IK)."""
    (robot, side, u, is_ref, q_ref, gp, gx, gz, dho, lo, hi), first = lane
    return ik.arm_multi_start(robot, side, ik.arm_seeds(u, is_ref, q_ref, lo, hi), q_ref, gp, gx, gz, dho, lo, hi,
                              first=first)


_IK_ARMS = Exported("ik-arm-starts", jax.vmap(_arm_multi_start))
"""The multi-start IK of the arms whose first IK (`_IK_FIRST`) did not converge, one arm per lane:
its random draws (and θ_ref where the start was not θ_ref) solved, the first IK's point a candidate."""


@functools.cache
def _random_unit(seed: int) -> onp.ndarray:
    """ik.random_unit(MULTI_START_RANDOM, seed) on the host, (MULTI_START_RANDOM, 2, 7)."""
    return onp.asarray(ik.random_unit(ik.MULTI_START_RANDOM, seed))


def ik_start_many(programs, x0s, seed: int = 0) -> list:
    """Hand-pose IK of posed P#a from their x0, all lanes in one vmapped call; then per arm whose IK
    did not converge the multi-start IK of that arm (its start, θ_ref and ik.MULTI_START_RANDOM
    random draws; the arms are independent problems, so an arm that converged keeps its point), all
    such arms in one vmapped call: [(x (14,), info), ...] with the residuals, whether they are
    below ik.CONVERGED, the arms that took the multi-start, and each lane's share of the time.
    seed > 0: the multi-start IK of both arms alone, with that seed's random starts (a retry)."""
    args = [_ik_args(p, x) for p, x in zip(programs, x0s)]
    infos = [{"method": "ik", "starts": 1, "time_s": 0.0, "compile_time_s": 0.0} for _ in args]
    qs, res = [None] * len(args), [None] * len(args)

    def share(info, t, tc, n, k):
        info["time_s"] += t / n
        info["compile_time_s"] += tc if k == 0 else 0.0

    if seed:
        outs, t, tc = nlp.map_lanes(_IK_MULTI, args, seed)
        for i, (q, r) in enumerate(outs):
            share(infos[i], t, tc, len(args), i)
            qs[i], res[i] = q, r
            infos[i].update(starts=2 + ik.MULTI_START_RANDOM, multi_start_arms=[0, 1])
    else:
        outs, t, tc = nlp.map_lanes(_IK_FIRST, args)
        for i, (q, r) in enumerate(outs):
            share(infos[i], t, tc, len(args), i)
            qs[i], res[i] = onp.array(q), onp.array(r)
        arms = [(i, s) for i in range(len(args)) for s in (0, 1) if not res[i][s] < ik.CONVERGED]
        if arms:
            u = _random_unit(0)
            lanes = []
            for i, s in arms:
                robot, q0, qref, gp, gx, gz, dho, lo, hi = args[i]
                # a start at θ_ref has solved θ_ref's seed already (its first IK)
                uk, is_ref = (u[:, s], onp.zeros(len(u), bool)) if onp.array_equal(q0[s], qref[s]) else \
                    (onp.concatenate([onp.zeros((1, 7)), u[:, s]]), onp.arange(len(u) + 1) == 0)
                gp, gx, gz, dho = (onp.asarray(a)[s] for a in (gp, gx, gz, dho))  # host views: no device op per slice
                lanes.append(((robot, onp.asarray(s), uk, is_ref, qref[s], gp, gx, gz, dho, lo[s], hi[s]),
                              (qs[i][s], res[i][s])))
            by_shape = {}
            for k, lane in enumerate(lanes):
                by_shape.setdefault(len(lane[0][2]), []).append(k)
            for ks in by_shape.values():
                outs, t, tc = nlp.map_lanes(_IK_ARMS, [lanes[k] for k in ks])
                for n, (k, (q, r)) in enumerate(zip(ks, outs)):
                    i, s = arms[k]
                    share(infos[i], t, tc, len(ks), n)
                    qs[i][s], res[i][s] = q, r
                    infos[i]["starts"] = 2 + ik.MULTI_START_RANDOM
                    infos[i].setdefault("multi_start_arms", []).append(s)
    for i in range(len(args)):
        infos[i]["residuals"] = onp.asarray(res[i]).tolist()
        infos[i]["converged"] = bool(onp.all(onp.asarray(res[i]) < ik.CONVERGED))
    return [(onp.asarray(q).ravel(), info) for q, info in zip(qs, infos)]


def ik_start(program, x0, seed: int = 0):
    """`ik_start_many` of one problem: (x (14,), info)."""
    return ik_start_many([program], [x0], seed)[0]


def _hand_kkt_lanes(args):
    """`ik.hand_kkt` of stacked lanes: vmapped on an accelerator, one lane after another on the CPU
    (lax.map). Vmapped on the CPU, 64 lanes never finished (12 minutes at 4 % CPU: waiting, not
    computing; 1–32 lanes took 3–83 ms; not isolated further); one after another 64 take 0.18 s."""
    if jax.default_backend() == "cpu":
        return jax.lax.map(lambda a: ik.hand_kkt(*a), args)
    return jax.vmap(lambda a: ik.hand_kkt(*a))(args)


_HAND_KKT = Exported("hand-kkt", _hand_kkt_lanes)
HAND_ROW_TOL = 1e-7  # a start's hand rows may miss their bound by this, scaled (c·g ≥ −tol: the solvers' relaxation)


def _holding_rows(program, x):
    """P#a's rows g (m,) at x where every masked row holds there, its hand rows to HAND_ROW_TOL
    scaled (a KKT point of the hand rows lies on them); else None."""
    g = onp.asarray(nlp.values(program, x)[1])
    c = g * onp.asarray(program.row_scale)
    tol = onp.zeros_like(c)
    for name in HAND_FAMILIES:
        for a, b in program.layout.family_slices[name]:
            tol[a:b] = HAND_ROW_TOL
    mask = onp.asarray(program.row_mask, bool)
    return g if onp.all(c[mask] >= -tol[mask]) else None


def hand_start_many(solver, programs, xs) -> list:
    """Primal–dual starts of posed P#a from their converged IK points xs: the KKT point of the hand
    rows alone (`ik.hand_kkt`, all lanes in one compiled call), else where it did not converge the
    solver's solution of the hand rows alone (`problems.hand_program`, from the IK point with its
    warm options); a start only where every row of P#a holds there. [(Solution or None, info), ...],
    info: {"method": "kkt" | "hand_program" | None, "time_s": seconds, ...}."""
    args = []
    for p, x in zip(programs, xs):
        robot, q, qref, gp, gx, gz, dho, lo, hi = _ik_args(p, x)
        lam = onp.reshape(onp.asarray(p.data.lam), (2, 7))
        args.append((robot, q, qref, lam, gp, gx, gz, dho, p.data.beta, p.data.delta, lo, hi))
    outs, t, tc = nlp.map_lanes(_HAND_KKT, args)
    hand = onp.arange(4)  # P#a's hand rows: position (2), orientation (2)
    starts = [None] * len(args)
    infos = [{"method": None, "time_s": t / len(args), "compile_time_s": tc if i == 0 else 0.0}
             for i in range(len(args))]
    again = []
    for i, (p, (q, z, zl, zu, ok)) in enumerate(zip(programs, outs)):
        t0 = time.perf_counter()
        g = _holding_rows(p, q.ravel()) if onp.all(ok) else None
        if g is not None:
            z_rows = onp.concatenate([z[:, 0], z[:, 1]])
            starts[i] = primal_dual_start(p, q.ravel(), hand, z_rows, zl.ravel(), zu.ravel(), g)
            infos[i]["method"] = "kkt"
        else:
            again.append(i)
        infos[i]["time_s"] += time.perf_counter() - t0
    if again:
        solved = solve_jobs(solver, [(hand_program(programs[i]), xs[i], None, solver.warm_options) for i in again])
        for i, (sol, stats) in zip(again, solved):
            t0 = time.perf_counter()
            infos[i]["hand_program"] = {"status": int(sol.status), "iterations": int(sol.iterations)}
            g = _holding_rows(programs[i], sol.x) if sol.success else None
            if g is not None:
                starts[i] = primal_dual_start(programs[i], sol.x, hand, sol.mult_g, sol.mult_lower, sol.mult_upper,
                                              g)
                infos[i]["method"] = "hand_program"
            infos[i]["time_s"] += stats.solve_time + time.perf_counter() - t0
            infos[i]["compile_time_s"] += stats.compile_time
    return list(zip(starts, infos))


def first_start(solver, x_ik, info) -> tuple:
    """Where a P#a's first solve starts: its hand-pose IK point, with the solver's warm options where
    the IK converged, else with its defaults: (x, warm options or None). An IK point that missed
    its goals is still nearer them than x0: of 256 perturbed Task 2 P1a1 lanes (±30 mm) 62 had no
    converged IK; from the IK points the JAX IPM and IPOPT each solved 24 of them, from x0 (42 of
    them measured) the IPM none and IPOPT 5, all 5 among the 24."""
    return x_ik, (solver.warm_options if info.get("converged") else None)


def solve_jobs(solver, jobs) -> list:
    """[(program, x0, start, warm), ...] solved: by the solver's batched `solve_many` where it has
    one (the JAX IPM stacks each layout's jobs), else one `solve` after another."""
    many = getattr(solver, "solve_many", None)
    if many is not None:
        return many(jobs)
    return [solver.solve(p, x, start=s, warm=w) for p, x, s, w in jobs]


def _solve_once_many(solver, programs, x0s, warms, least_distance, scales, starts=None, settled_only=False):
    """One solve of each program on its rows: from least-distance steps when asked (and
    consistent), else from the given primal–dual `starts` (Solutions, None: none), else from x0
    with its `warm` options. settled_only: a lane whose least-distance steps give no start is not
    solved (`_unsolved`: NOT_SOLVED at x0, no solver run)."""
    starts = [None] * len(programs) if starts is None else list(starts)
    if least_distance:  # each lane's share of the steps' time; their compilation to the first lane
        t0 = time.perf_counter()
        ldps, tc = least_distance_start_many(programs, x0s, scales)
        share = max(0.0, time.perf_counter() - t0 - tc) / len(programs)
        starts = [start for _, start in ldps]
    run = [i for i, st in enumerate(starts) if st is not None or not (least_distance and settled_only)]
    extra = getattr(solver, "infeasible_options", None) if least_distance else None
    if extra:  # a lane the steps give no start: x0 with the solver's options for inconsistent rows
        warms = [w if st is not None else {**(w or {}), **extra} for w, st in zip(warms, starts)]
    outs = [None] * len(programs)
    for i, out in zip(run, solve_jobs(solver, [(programs[i], x0s[i], starts[i], warms[i]) for i in run])):
        outs[i] = out
    outs = [out if out is not None else _unsolved(p, x, NO_SETTLED_START) for p, x, out in zip(programs, x0s, outs)]
    if not least_distance:
        return outs
    return [(sol, dataclasses.replace(stats, solve_time=stats.solve_time + share, eval_time=stats.eval_time + share,
                                      compile_time=stats.compile_time + (tc if i == 0 else 0.0),
                                      ldp_steps=int(ldp.steps) if start is not None else 0,
                                      elastic_steps=int(ldp.elastic), elastic_failed=bool(ldp.failed),
                                      elastic_stalled=bool(ldp.stalled)))
            for i, ((sol, stats), (ldp, start)) in enumerate(zip(outs, ldps))]


def _expanded(program, rows, sol, stats):
    """A restricted program's (`nlp.restrict`) Solution as one of the full `program`: its rows g
    evaluated at x (the time added to the stats), the multipliers at their rows, 0 elsewhere."""
    t0 = time.perf_counter()
    _, g = nlp.values(program, sol.x)
    g = onp.asarray(g)
    t = time.perf_counter() - t0
    mult, on = onp.zeros(program.layout.m), onp.asarray(sol.mult_g) != 0.0
    mult[rows[on]] = onp.asarray(sol.mult_g)[on]
    return (dataclasses.replace(sol, g=g, mult_g=mult),
            dataclasses.replace(stats, solve_time=stats.solve_time + t, eval_time=stats.eval_time + t))


def screened_rows(program, x, threshold, scale, g=None) -> onp.ndarray:
    """(m,) bool: the masked rows that screening passes at x, c·g(x) < threshold (c = `scale`, (m,);
    threshold None: every masked row); g: the rows at x where they are known."""
    mask = onp.asarray(program.row_mask, bool)
    if threshold is None:
        return mask.copy()
    if g is None:
        _, g = nlp.values(program, x)
    return mask & (onp.asarray(g) * scale < threshold)


def screened_many(solver, programs, x0s, thresholds, scales, warms, least_distance=False, restrict=True,
                  starts=None, settled_only=False) -> list:
    """`screened` of several programs together: each round solves every lane that needs another
    one in one `solve_jobs` call. thresholds, scales, warms: one per lane. `restrict`: the solver
    gets the program restricted to the passed rows (`nlp.restrict`: groups that can evaluate a
    subset of their rows compute only those), else all rows with the passed ones on the mask.
    starts: primal–dual starts (Solutions of the full programs, or None) of the first round.
    settled_only (with least_distance): a lane whose first least-distance steps give no start is
    not solved (status NOT_SOLVED, `_solve_once_many`)."""
    L = len(programs)
    masks = [onp.asarray(p.row_mask, bool) for p in programs]
    bounds = [(onp.asarray(p.lower, float), onp.asarray(p.upper, float)) for p in programs]
    x_start = [onp.clip(onp.asarray(x, dtype=onp.float64), lo, hi) for x, (lo, hi) in zip(x0s, bounds)]
    # a lane with a primal–dual start is screened where the solver starts: at the start's x
    first = [None] * L if starts is None else list(starts)
    passed = [screened_rows(p, x, th, c) if st is None else
              screened_rows(p, st.x, th, c, st.g if len(st.g) == p.layout.m else None)
              for p, x, th, c, st in zip(programs, x_start, thresholds, scales, first)]
    runs, iterations, result = [[] for _ in range(L)], [0] * L, [None] * L
    active = list(range(L))
    while active:
        posed = [nlp.restrict(programs[i], passed[i]) if restrict else (with_mask(programs[i], passed[i]), None)
                 for i in active]
        outs = _solve_once_many(solver, [q for q, _ in posed], [x_start[i] for i in active],
                                [warms[i] for i in active], least_distance,
                                [scales[i] if r is None else scales[i][r] for i, (_, r) in zip(active, posed)],
                                None if starts is None else
                                [starts[i] if r is None else None for i, (_, r) in zip(active, posed)],
                                settled_only)
        starts, settled_only = None, False  # the first round's only
        outs = [out if r is None else _expanded(programs[i], r, *out) for i, (_, r), out in zip(active, posed, outs)]
        again = []
        for i, (sol, stats) in zip(active, outs):
            runs[i].append(stats)
            iterations[i] += int(sol.iterations)
            result[i] = sol
            th, c = thresholds[i], scales[i]
            if th is None or int(sol.status) == NOT_SOLVED:
                continue
            g = onp.asarray(sol.g)
            left = masks[i] & ~passed[i]
            if not onp.any(left & (g * c < 0.5 * th)) or len(runs[i]) >= SCREEN_ROUNDS:
                continue
            passed[i] |= masks[i] & (g * c < th)
            x_start[i] = onp.asarray(sol.x)
            again.append(i)
        active = again
    return [(dataclasses.replace(result[i], iterations=iterations[i],
                                 max_violation=max_violation(result[i].x, result[i].g, masks[i], *bounds[i])),
             runs[i][0].plus(*runs[i][1:])) for i in range(L)]


def screened(solver, program, x0, threshold, scale, warm=None, least_distance=False, restrict=True):
    """Solve with row screening: the solver carries only the masked rows with c·g < threshold at
    x0 (c = `scale`, (m,)); at its solution every masked row is evaluated, and if one left out is
    below threshold/2 (or violated), the rows below the threshold there are added and the solver
    runs again from that solution (at most SCREEN_ROUNDS runs). The result is a solution of the full
    program: every left-out row is inactive, with a zero multiplier. threshold None: one solve."""
    return screened_many(solver, [program], [x0], [threshold], [scale], [warm], least_distance, restrict)[0]


def _unsolved(program, x0, message):
    """(Solution at x0 clipped to the bounds, status NOT_SOLVED, and its SolveStats): no solver ran."""
    lo, hi = onp.asarray(program.lower, float), onp.asarray(program.upper, float)
    x = onp.clip(onp.asarray(x0, float), lo, hi)
    f, g = nlp.values(program, x)
    n, m = len(x), program.layout.m
    sol = Solution(x=x, f=float(f), g=onp.asarray(g), mult_g=onp.zeros(m), mult_lower=onp.zeros(n),
                   mult_upper=onp.zeros(n), status=NOT_SOLVED, iterations=0, max_violation=float("nan"))
    return sol, SolveStats(message=message, solves=0)


def _dry(program, x0):
    return Solved(*_unsolved(program, x0, "not solved (dry run)"), {"method": "dry"})


# --------------------------------------------------------------------------- the problems


def solve(policy: SolvePolicy, solver, posed: Posed) -> Solved:
    """Solve a posed P#a or P#b as the policy says."""
    return solve_many(policy, solver, [posed])[0]


def solve_many(policy: SolvePolicy, solver, posed: list) -> list:
    """Solve several posed problems as the policy says, each strategy's solver runs of all of them
    together (`solve_jobs`: one vmapped call per layout on the JAX IPM); [Solved, ...] in order. A
    lane's result is what `solve` gives it alone (up to the batched arithmetic's roundoff)."""
    if policy.dry:
        return [_dry(p.program, p.x0) for p in posed]
    out = [None] * len(posed)
    for kind, fn in (("P#b", solve_bounce_many), ("P#a", solve_final_many)):
        idx = [i for i, p in enumerate(posed) if p.kind == kind]
        if idx:
            for i, solved in zip(idx, fn(policy, solver, [posed[i] for i in idx])):
                out[i] = solved
    return out


def solve_bounce_many(policy: SolvePolicy, solver, posed: list) -> list:
    """P#b: θ_b = θ_0 when it satisfies every row (`known_optimum`), else the solver with screening,
    from the point and multipliers of least-distance QP steps (`least_distance`) or from x0 with
    the solver's local options; after a failure, up to `retries` more solves from x0 with the
    solver's retry_options, then least-distance steps from each of the posed problem's
    `other_starts` and the solver from those that settle (`SolvePolicy.other_starts`: the successful
    solve of least objective is kept)."""
    out, todo = [None] * len(posed), []
    use_others = policy.other_starts and policy.least_distance
    for i, ps in enumerate(posed):
        if policy.known_optimum and ps.known_optimum:
            # f is 0 only at x̄: if that satisfies every row, it is the optimum
            done = known_optimum(ps.program, ps.program.distance.x_bar)
            if done is not None:
                out[i] = Solved(*done, {"method": "known_optimum"})
                continue
        todo.append(i)
    if not todo:
        return out
    progs = [posed[i].program for i in todo]
    scales = [_screen_vector(policy, p) for p in progs]
    x0s = [posed[i].x0 for i in todo]
    first = screened_many(solver, progs, x0s, [policy.screen] * len(todo), scales,
                          [solver.local_options] * len(todo), policy.least_distance, policy.restrict_rows)
    lanes = {}
    for k, (i, (sol, stats)) in enumerate(zip(todo, first)):
        if stats.ldp_steps:
            start = {"method": "least_distance", "steps": stats.ldp_steps}
            if stats.elastic_steps:
                start["elastic_steps"] = stats.elastic_steps
        else:
            start = {"method": "previous"}
            if policy.least_distance:
                start["least_distance"] = "the linearized rows are inconsistent"
                if stats.elastic_failed:
                    start["least_distance"] += (f"; elastic step {stats.elastic_steps + 1}'s active set outgrew its "
                                                f"capacity (least_distance.ELASTIC_SLOTS)")
                elif stats.elastic_stalled:
                    start["least_distance"] += (f"; the elastic steps stalled after {stats.elastic_steps} (their "
                                                f"violation no longer falling: least_distance.STALL_WINDOW)")
                elif stats.elastic_steps:
                    start["least_distance"] += f"; {stats.elastic_steps} elastic steps found no settled start"
        if sol.success or not (policy.retries or (use_others and len(posed[i].other_starts))):
            out[i] = Solved(sol, stats, start)
        else:
            lanes[k] = {"sol": sol, "runs": [stats], "it": int(sol.iterations), "start": start,
                        "fallback": {"first_status": int(sol.status)}}
            if policy.retries:
                lanes[k]["fallback"]["retries"] = []
    # Retries from x0 with other barrier strategies (a warm start near an infeasible region can
    # stall in local infeasibility; adaptive μ or the preset's μ_0 explore more)
    for options in solver.retry_options[:policy.retries]:
        failing = [k for k, v in lanes.items() if not v["sol"].success]
        if not failing:
            break
        res = screened_many(solver, [progs[k] for k in failing], [x0s[k] for k in failing],
                            [policy.screen] * len(failing), [scales[k] for k in failing], [options] * len(failing),
                            restrict=policy.restrict_rows)
        for k, (sol, stats) in zip(failing, res):
            v = lanes[k]
            v["sol"], v["it"] = sol, v["it"] + int(sol.iterations)
            v["runs"].append(stats)
            v["fallback"]["retries"].append({"options": options, "status": int(sol.status)})
    # Then other starts: least-distance steps from each, the solver where they settle (a start whose
    # steps do not settle is not solved: from such a point the solver is where the first one was)
    jobs = [(k, j, x) for k, v in lanes.items() if use_others and not v["sol"].success  # (every one failed so far)
            for j, x in enumerate(posed[todo[k]].other_starts)]
    if jobs:
        res = screened_many(solver, [progs[k] for k, _, _ in jobs], [x for _, _, x in jobs],
                            [policy.screen] * len(jobs), [scales[k] for k, _, _ in jobs],
                            [solver.warm_options] * len(jobs), True, policy.restrict_rows, settled_only=True)
        tried = {}
        for (k, j, _), solved in zip(jobs, res):
            tried.setdefault(k, []).append((j, *solved))
        for k, outs in tried.items():
            v = lanes[k]
            best = min((o for o in outs if o[1].success), key=lambda o: float(o[1].f), default=None)
            v["fallback"]["other_starts"] = [{"start": j, "status": int(sol.status),
                                              "objective": float(sol.f) if sol.success else None} for j, sol, _ in outs]
            v["it"] += sum(int(sol.iterations) for _, sol, _ in outs)
            rest = [stats for j, _, stats in outs if best is None or j != best[0]]
            if best is None:  # the first solve's stats stay the last (they describe its solution)
                v["runs"] = rest + v["runs"]
            else:
                v["sol"], v["fallback"]["kept"] = best[1], best[0]
                v["runs"] += rest + [best[2]]
    for k, v in lanes.items():
        out[todo[k]] = Solved(dataclasses.replace(v["sol"], iterations=v["it"]), v["runs"][0].plus(*v["runs"][1:]),
                              v["start"], v["fallback"])
    return out


def solve_final_many(policy: SolvePolicy, solver, posed: list) -> list:
    """P#a: the hand-pose IK start (`start="ik"`) and the solver from its point (`first_start`:
    warm-started, with row screening under an exact Hessian, where the IK converged; else with the
    solver's defaults); if that fails, the reaching program from x0 and the problem from its
    solution; then up to `retries` multi-start IK seed sets.
    Iterations and times of every run (and of the IK) add up."""
    progs, x0s = [p.program for p in posed], [p.x0 for p in posed]
    L = len(posed)
    scales = [_screen_vector(policy, p) for p in progs]
    x_start, warm, start = list(x0s), [{}] * L, [{"method": "previous"} for _ in range(L)]
    pd_start = [None] * L
    if policy.start == "ik":
        for i, (x_ik, info) in enumerate(ik_start_many(progs, x0s)):
            start[i] = info
            x_start[i], warm[i] = first_start(solver, x_ik, info)
        conv = [i for i in range(L) if start[i].get("converged")]
        if policy.hand_start and conv:
            hands = hand_start_many(solver, [progs[i] for i in conv], [x_start[i] for i in conv])
            for i, (pd, info) in zip(conv, hands):
                pd_start[i] = pd
                start[i]["hand_start"] = info
                start[i]["time_s"] += info["time_s"]
                start[i]["compile_time_s"] += info["compile_time_s"]
    # Near the solution (a converged IK start), the solver carries only the rows within reach of
    # activity; not with the L-BFGS Hessian (hump), which then fails Task 1's P2a1 (3000
    # iterations with its 8 nearest rows, 43 with all 118; measured).
    exact = solver.exact_hessian
    screens = [policy.screen if s.get("converged") and exact else None for s in start]
    first = screened_many(solver, progs, x_start, screens, scales, warm, starts=pd_start)
    # a lane that fails from its hand start (a row it left out is active at the optimum: its
    # multiplier is missing at μ_0 = 1e-9) is solved again from its IK point, as without the start
    again = [i for i in range(L) if pd_start[i] is not None and not first[i][0].success]
    if again:
        redo = screened_many(solver, [progs[i] for i in again], [x_start[i] for i in again],
                             [screens[i] for i in again], [scales[i] for i in again], [warm[i] for i in again])
        for i, (sol, stats) in zip(again, redo):
            start[i]["hand_start"]["solve_status"] = int(first[i][0].status)
            first[i] = (dataclasses.replace(sol, iterations=int(first[i][0].iterations) + int(sol.iterations)),
                        first[i][1].plus(stats))
    out, lanes = [None] * L, {}
    for i, (sol, stats) in enumerate(first):
        stats = stats.plus(extra_time=start[i].get("time_s", 0.0), extra_compile=start[i].get("compile_time_s", 0.0))
        if sol.success:
            out[i] = Solved(sol, stats, start[i])
        else:
            lanes[i] = {"first": sol, "runs": [stats]}
    if not lanes:
        return out
    # Fallback: reach the goal without the thin hand rows first (a collision-free posture near the
    # target), then solve P#a from there.
    idx = list(lanes)
    reached = solve_jobs(solver, [(reach_program(progs[i]), x0s[i], None, None) for i in idx])
    again = solve_jobs(solver, [(progs[i], r.x, None, None) for i, (r, _) in zip(idx, reached)])
    for i, (r_sol, r_stats), (sol, last) in zip(idx, reached, again):
        v = lanes[i]
        v["fallback"] = {"first_status": int(v["first"].status), "reach_status": int(r_sol.status),
                         "reach_iterations": int(r_sol.iterations)}
        v["runs"] += [r_stats, last]
        v["it"] = int(v["first"].iterations) + int(r_sol.iterations) + int(sol.iterations)
        v["sol"], v["extra"] = sol, 0.0
    for seed in range(1, policy.retries + 1):  # multi-start IK with other seeds
        failing = [i for i in idx if not lanes[i]["sol"].success]
        if not failing:
            break
        iks = ik_start_many([progs[i] for i in failing], [x0s[i] for i in failing], seed)
        ok = []
        for i, (x_ik, info) in zip(failing, iks):
            lanes[i]["extra"] += info["time_s"]
            if info["converged"]:
                ok.append((i, x_ik))
            else:
                lanes[i]["fallback"].setdefault("retries", []).append({"seed": seed, "ik_converged": False})
        if not ok:
            continue
        res = screened_many(solver, [progs[i] for i, _ in ok], [x for _, x in ok],
                            [policy.screen if exact else None] * len(ok), [scales[i] for i, _ in ok],
                            [solver.warm_options] * len(ok))
        for (i, _), (sol, last) in zip(ok, res):
            v = lanes[i]
            v["runs"].append(last)
            v["it"] += int(sol.iterations)
            v["sol"] = sol
            v["fallback"].setdefault("retries", []).append({"seed": seed, "status": int(sol.status)})
    for i in idx:
        v = lanes[i]
        out[i] = Solved(dataclasses.replace(v["sol"], iterations=v["it"]),
                        v["runs"][0].plus(*v["runs"][1:], extra_time=v["extra"]), start[i], v["fallback"])
    return out
