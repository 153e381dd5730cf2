"""IPOPT through cyipopt for any `nlp.NLP`: sparse Jacobian, exact sparse Hessian, cached values.

Knows nothing about robots. Option presets: `default` (exact Hessian, tol 1e-8, MUMPS) and `hump`
(the original planner's options, reference §8.1).
"""

import dataclasses
import time

import cyipopt
import jax.numpy as jnp
import numpy as onp

INF = 1e19  # IPOPT's infinity (nlp_upper_bound_inf)

PRESETS = {
    "default": {"tol": 1e-8, "hessian_approximation": "exact", "linear_solver": "mumps",
                "max_iter": 3000},
    "hump": {"tol": 1e-2, "acceptable_tol": 1e-1, "hessian_approximation": "limited-memory",
             "mu_init": 0.1, "mu_strategy": "monotone", "linear_solver": "mumps", "max_iter": 3000},
}

WARM_START = {"mu_init": 1e-3, "bound_push": 1e-6, "bound_frac": 1e-6}
"""Options added to either preset when the start is already near a solution (IPOPT's warm-start
advice: a small initial barrier parameter, and the start not pushed away from the bounds)."""

PRIMAL_DUAL_START = {"warm_start_init_point": "yes", "mu_init": 1e-9, "warm_start_bound_push": 1e-9,
                     "warm_start_bound_frac": 1e-9, "warm_start_slack_bound_push": 1e-9,
                     "warm_start_slack_bound_frac": 1e-9, "warm_start_mult_bound_push": 1e-12}
"""Options added under the caller's when IPOPT starts from a primal–dual estimate (the least-distance
steps' point and multipliers): start there, not pushed into the interior, with a barrier parameter
at the level of the tolerance, and the zero multipliers of inactive rows kept near 0 (with 1e-9
instead of 1e-12, Task 2's P1b and P2b took one more IPOPT iteration; measured)."""

STATUS_OK = (0, 1)  # Solve_Succeeded, Solved_To_Acceptable_Level


@dataclasses.dataclass
class IpoptResult:
    """Outcome of one IPOPT solve. Times in seconds."""

    x: onp.ndarray
    objective: float
    g: onp.ndarray
    status: int
    message: str
    iterations: int
    solve_time: float
    """Wall time of `solve` alone (JAX compile time excluded, reported apart)."""
    eval_time: float
    """Part of solve_time spent in the JAX callbacks (the rest is IPOPT itself)."""
    compile_time: float
    max_violation: float
    """max(0, -g_i, x_lb - x, x - x_ub): the largest violation of any row or bound."""
    mult_g: onp.ndarray
    options: dict
    """The options IPOPT ran with (of the last solve)."""
    rows_passed: int = 0
    """Rows IPOPT carried in the last solve (after screening)."""
    solves: int = 1
    """IPOPT solves (more than one when screening added rows)."""
    ldp_steps: int = 0
    """Least-distance QP steps taken before IPOPT (all solves; `solve(distance=...)`)."""

    @property
    def success(self) -> bool:
        return self.status in STATUS_OK


class _Callbacks:
    """cyipopt's problem object. (f, g) and (∇f, J) are each computed once per x and shared by the
    callbacks that ask for them; the line search only pays for (f, g)."""

    def __init__(self, nlp, data, rows):
        self.nlp, self.data, self.rows = nlp, data, rows
        st = nlp.structure
        keep = onp.zeros(st.m, bool)
        keep[rows] = True
        self._nz = onp.nonzero(keep[st.jac_rows])[0]  # Jacobian entries of the passed rows
        new_index = onp.full(st.m, -1)
        new_index[rows] = onp.arange(len(rows))
        self._jac = (new_index[st.jac_rows[self._nz]], st.jac_cols[self._nz])
        self._lam = onp.zeros(st.m)
        self._xv = self._xd = None
        self.iterations = 0
        self.eval_time = 0.0

    def _values(self, x):
        if self._xv is None or not onp.array_equal(x, self._xv):
            t0 = time.perf_counter()
            f, g = self.nlp._values(x, self.data)
            self._v = (float(f), onp.asarray(g)[self.rows])
            self.eval_time += time.perf_counter() - t0
            self._xv = onp.array(x, copy=True)
            if not (onp.isfinite(self._v[0]) and onp.all(onp.isfinite(self._v[1]))):
                raise cyipopt.CyIpoptEvaluationError()
        return self._v

    def _derivs(self, x):
        if self._xd is None or not onp.array_equal(x, self._xd):
            t0 = time.perf_counter()
            _, grad, _, blocks = self.nlp._first(x, self.data)
            self._d = (onp.asarray(grad), self.nlp.jac_values(blocks)[self._nz])
            self.eval_time += time.perf_counter() - t0
            self._xd = onp.array(x, copy=True)
        return self._d

    def objective(self, x):
        return self._values(x)[0]

    def gradient(self, x):
        return self._derivs(x)[0]

    def constraints(self, x):
        return self._values(x)[1]

    def jacobian(self, x):
        return self._derivs(x)[1]

    def jacobianstructure(self):
        return self._jac

    def hessianstructure(self):
        s = self.nlp.structure
        return s.hess_rows, s.hess_cols

    def hessian(self, x, lagrange, obj_factor):
        t0 = time.perf_counter()
        self._lam[self.rows] = lagrange
        h = self.nlp.hess_values(self.nlp._hess(x, self._lam, jnp.asarray(obj_factor, dtype=jnp.float64),
                                                self.data))
        self.eval_time += time.perf_counter() - t0
        return h

    def intermediate(self, alg_mod, iter_count, *args):
        self.iterations = iter_count
        return True


def warm_up(nlp, data, x0) -> float:
    """Compile the evaluators for this structure (no-op when already compiled); seconds spent,
    with the NLP's structure detection (which compiles `_first` and `_hess`) on its first use."""
    t0 = time.perf_counter() - nlp.unreported_compile_time
    nlp.unreported_compile_time = 0.0
    _, g = nlp.values(x0, data)
    nlp.first(x0, data), nlp.hessian(x0, onp.zeros(nlp.structure.m), 1.0, data)  # host arrays: done
    g.block_until_ready()
    return time.perf_counter() - t0


KNOWN_OPTIMUM = "Solve_Succeeded: the start is feasible and a known global minimum (IPOPT not run)"


def known_optimum(nlp, data, x, x_lb, x_ub, preset: str = "default", options=None, row_mask=None):
    """The result of a solve at x, when the caller knows x minimizes f without the constraints (e.g.
    f = Σλ(x − x̄)² at x̄): if x is inside the bounds and every row of `row_mask` holds (g ≥ 0), x is
    the global minimum and this returns it as solved (status 0, no iterations); else None."""
    from .nlp import canonical

    data = canonical(data)
    x = onp.asarray(x, dtype=onp.float64)
    compile_time = warm_up(nlp, data, x)
    t0 = time.perf_counter()
    f, g = nlp.values(x, data)
    g = onp.asarray(g)
    mask = onp.ones(len(g), bool) if row_mask is None else onp.asarray(row_mask, bool)
    ok = bool(onp.all(g[mask] >= 0.0) and onp.all(x >= x_lb) and onp.all(x <= x_ub))
    t = time.perf_counter() - t0
    if not ok:
        return None
    return IpoptResult(
        x=x.copy(), objective=float(f), g=g, status=0, message=KNOWN_OPTIMUM, iterations=0,
        solve_time=t, eval_time=t, compile_time=compile_time, max_violation=0.0,
        mult_g=onp.zeros(len(g)), options=_options(preset, options), rows_passed=0, solves=0,
    )


def solve(nlp, data, x0, x_lb, x_ub, preset: str = "default", options=None,
          g_scaling=None, row_mask=None, screen=None, screen_scaling=None, distance=None,
          warm=None) -> IpoptResult:
    """Solve min f s.t. g(x) >= 0 (rows in `row_mask`), x_lb <= x <= x_ub from x0 with IPOPT.

    g_scaling: optional (m,) row scaling factors (IPOPT's user scaling; the problem is unchanged).
    row_mask: (m,) rows of the model (default all); the others are computed but never passed.
    screen: optional threshold on screening-scaled row values, c_i·g_i(x) (c = `screen_scaling`,
      default the row scaling). IPOPT then carries only the rows below it at x0; at the solution
      every model row is evaluated, and if one that was left out is below screen/2 (or violated),
      the rows below `screen` there are added and IPOPT solves again from that solution. The result
      is a solution of the full problem: every left-out row is inactive, with zero multiplier.
    distance: optional (w (n,), x̄ (n,)) when f(x) = Σ w (x − x̄)²: each solve then begins with
      least-distance QP steps on the carried rows (`least_distance.sequential_ldp`) and IPOPT starts
      from their point and multipliers (PRIMAL_DUAL_START under `options`). Their time is part of
      solve_time and eval_time. When the first linearized QP is inconsistent (a start far from
      feasible), IPOPT starts from x0 with the `warm` options.
    warm: options added under `options` when IPOPT starts from x0 (e.g. WARM_START).
    """
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    from .nlp import canonical

    data = canonical(data)
    m = nlp.structure.m
    mask = onp.ones(m, bool) if row_mask is None else onp.asarray(row_mask, bool)
    scale = onp.ones(m) if g_scaling is None else onp.asarray(g_scaling, float)
    x = x_start = onp.clip(onp.asarray(x0, dtype=onp.float64), x_lb, x_ub)
    compile_time = warm_up(nlp, data, x)
    passed = mask.copy()
    cs = scale if screen_scaling is None else onp.asarray(screen_scaling, float)
    if screen is not None:
        _, g0 = nlp.values(x, data)
        passed &= onp.asarray(g0) * cs < screen
    total = dict(iterations=0, solve_time=0.0, eval_time=0.0, solves=0, ldp_steps=0)
    while True:
        rows = onp.nonzero(passed)[0]
        start, t_ldp = None, 0.0
        if distance is not None:
            t0 = time.perf_counter()
            start = _ldp_start(nlp, data, x_start, x_lb, x_ub, distance, rows, cs)
            t_ldp = time.perf_counter() - t0
            total["ldp_steps"] += start.steps
        x, info, cb, t, used = _solve_rows(nlp, data, x_start, x_lb, x_ub, preset, options, scale, rows, start,
                                           warm)
        total["iterations"] += cb.iterations
        total["solve_time"] += t + t_ldp
        total["eval_time"] += cb.eval_time + t_ldp
        total["solves"] += 1
        f, g = nlp.values(x, data)
        g = onp.asarray(g)
        if screen is None:
            break
        left = mask & ~passed
        if not onp.any(left & (g * cs < 0.5 * screen)) or total["solves"] >= 10:
            break
        passed |= mask & (g * cs < screen)
        x_start = x
    gm = g[mask]
    viol = max(0.0, float(-gm.min()) if gm.size else 0.0, float(onp.max(x_lb - x)), float(onp.max(x - x_ub)))
    msg = info["status_msg"]
    mult = onp.zeros(m)
    mult[rows] = info["mult_g"]
    return IpoptResult(
        x=onp.asarray(x), objective=float(f), g=g, status=int(info["status"]),
        message=msg.decode() if isinstance(msg, bytes) else str(msg),
        iterations=total["iterations"], solve_time=total["solve_time"], eval_time=total["eval_time"],
        compile_time=compile_time, max_violation=viol, mult_g=mult, options=used,
        rows_passed=int(len(rows)), solves=total["solves"], ldp_steps=total["ldp_steps"],
    )


def _ldp_start(nlp, data, x, x_lb, x_ub, distance, rows, row_scale):
    """Least-distance steps from x on `rows` (their Jacobian dense, from the group blocks)."""
    from .least_distance import sequential_ldp

    def linearize(z):
        _, _, g, J = nlp.first_dense(z, data)
        return onp.asarray(g)[rows], J[rows]

    w, xbar = (onp.asarray(a, float) for a in distance)
    return sequential_ldp(linearize, x, w, xbar, onp.asarray(x_lb, float), onp.asarray(x_ub, float),
                          row_scale[rows])


def _options(preset, options):
    return {**PRESETS[preset], "print_level": 0, "sb": "yes", **(options or {})}


def _solve_rows(nlp, data, x0, x_lb, x_ub, preset, options, scale, rows, start=None, warm=None):
    """One IPOPT solve on `rows`, from x0 (with the `warm` options) or from a least-distance
    start's primal–dual point."""
    primal_dual = start is not None and start.step is not None
    opts = _options(preset, {**(PRIMAL_DUAL_START if primal_dual else warm or {}), **(options or {})})
    cb = _Callbacks(nlp, data, rows)
    prob = cyipopt.Problem(
        n=nlp.n, m=len(rows), problem_obj=cb, lb=onp.asarray(x_lb, float), ub=onp.asarray(x_ub, float),
        cl=onp.zeros(len(rows)), cu=onp.full(len(rows), INF),
    )
    if onp.any(scale != 1.0):
        prob.set_problem_scaling(obj_scaling=1.0, g_scaling=scale[rows])
        opts.setdefault("nlp_scaling_method", "user-scaling")
    for k, v in opts.items():
        prob.add_option(k, v)
    t0 = time.perf_counter()
    if primal_dual:  # IPOPT's multipliers of g >= 0 rows are <= 0 (its Lagrangian is f + λᵀg)
        s = start.step
        x, info = prob.solve(start.x, lagrange=-s.mult_g, zl=s.mult_lo, zu=s.mult_hi)
    else:
        x, info = prob.solve(x0)
    return onp.asarray(x), info, cb, time.perf_counter() - t0, opts
