"""IPOPT through cyipopt for any `nlp.Program`: sparse Jacobian, exact sparse Hessian, cached values.

The adapter alone: callbacks, options, the status mapping (IPOPT's codes are the shared table of
`solution.STATUS`); it knows no robot and no strategy (`strategies` composes starts, screening and
retries over it). Option presets: `default` (exact Hessian, tol 1e-8, MUMPS) and `hump` (the
original planner's options, reference §8.1).
"""

import time

import numpy as onp

from . import nlp
from .solution import STATUS_OK, Solution, SolveStats, max_violation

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

def check_preset(preset: str) -> str:
    """`preset` if it is one of PRESETS, else a ValueError naming it."""
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    return preset


RETRY_OPTIONS = ({"mu_strategy": "adaptive"}, {})
"""Option sets tried after a failed warm-started solve (`strategies`: P#b retries take the first k):
IPOPT from x0 with adaptive μ, then with the preset alone (μ_0 = 0.1, the start pushed into the
interior), instead of WARM_START."""

__all__ = ["INF", "PRESETS", "WARM_START", "PRIMAL_DUAL_START", "RETRY_OPTIONS", "STATUS_OK", "IpoptSolver",
           "check_preset"]


class _Callbacks:
    """cyipopt's problem object. (f, g) and (∇f, J) are each computed once per x and shared by the
    callbacks that ask for them; the line search only pays for (f, g). Only the rows of the
    program's row mask are passed."""

    def __init__(self, program, structure, rows):
        self.p, self.st, self.rows = program, structure, rows
        st = structure
        keep = onp.zeros(st.m, bool)
        keep[rows] = True
        self._nz = onp.nonzero(keep[st.jac_rows])[0]  # Jacobian entries of the passed rows
        new_index = onp.full(st.m, -1)
        new_index[rows] = onp.arange(len(rows))
        self._jac = (new_index[st.jac_rows[self._nz]], st.jac_cols[self._nz])
        self._jr, self._jc = st.jac_rows[self._nz], st.jac_cols[self._nz]
        self._lam = onp.zeros(st.m)
        self._xv = self._xd = None
        self.iterations = 0
        self.eval_time = 0.0

    def _values(self, x):
        if self._xv is None or not onp.array_equal(x, self._xv):
            t0 = time.perf_counter()
            f, g = nlp.values_jit(self.p, x)
            self._v = (float(f), onp.asarray(g)[self.rows])
            self.eval_time += time.perf_counter() - t0
            self._xv = onp.array(x, copy=True)
            if not (onp.isfinite(self._v[0]) and onp.all(onp.isfinite(self._v[1]))):
                import cyipopt

                raise cyipopt.CyIpoptEvaluationError()
        return self._v

    def _derivs(self, x):
        if self._xd is None or not onp.array_equal(x, self._xd):
            t0 = time.perf_counter()
            _, grad, _, J = nlp.first_order_jit(self.p, x)
            self._d = (onp.asarray(grad), onp.asarray(J)[self._jr, self._jc])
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
        return self.st.hess_rows, self.st.hess_cols

    def hessian(self, x, lagrange, obj_factor):
        t0 = time.perf_counter()
        self._lam[self.rows] = lagrange
        h = self.st.hess_values(nlp.hessian_jit(self.p, x, self._lam, onp.float64(obj_factor)))
        self.eval_time += time.perf_counter() - t0
        return h

    def intermediate(self, alg_mod, iter_count, *args):
        self.iterations = iter_count
        return True


class IpoptSolver:
    """IPOPT with an option preset and the user's options (which override the preset and the
    start-dependent options)."""

    def __init__(self, preset: str = "default", options=None):
        check_preset(preset)
        if options is not None and (not isinstance(options, dict) or not all(isinstance(k, str) for k in options)):
            raise ValueError(f"ipopt_options = {options!r}: expected a dict of IPOPT option names")
        self.preset, self.options = preset, dict(options or {})

    warm_options = WARM_START
    local_options = WARM_START
    infeasible_options = {"start_with_resto": "yes"}
    """Merged over a lane's options where the least-distance steps give it no start (strategies): begin
    in the restoration phase. The 44 first-set P1b of benchmarks/throughput.py's 256 cases whose steps
    give no start (AMD EPYC, session 41, from x0 with the warm-start options, every row carried):
    5559 → 4392 iterations, 21 → 16 failing; of the 23 both solve, 4 at a lower minimum, 1 higher."""
    retry_options = RETRY_OPTIONS
    screen = 10.0
    """The planner's row screening threshold with `screen="auto"` (its default): IPOPT's sparse
    derivatives and linear algebra cost grows with the rows it carries."""

    @property
    def exact_hessian(self) -> bool:
        return {**PRESETS[self.preset], **self.options}.get("hessian_approximation") == "exact"

    def run_options(self, extra=None) -> dict:
        """The options of a run: the preset, quiet output, `extra` (start-dependent), the user's."""
        return {**PRESETS[self.preset], "print_level": 0, "sb": "yes", **(extra or {}), **self.options}

    def solve(self, program, x0, start=None, warm=None):
        """(Solution, SolveStats) of the program from x0 (clipped to the bounds), with the `warm`
        options, or from a primal–dual start (a Solution: x, mult_g (m,) ≥ 0, mult_lower,
        mult_upper) with PRIMAL_DUAL_START."""
        st = nlp.analyze(program)
        lo, hi = onp.asarray(program.lower, float), onp.asarray(program.upper, float)
        x0 = onp.clip(onp.asarray(x0, dtype=onp.float64), lo, hi)
        compile_time = nlp.warm_up(program, x0)
        mask = onp.asarray(program.row_mask, bool)
        rows = onp.nonzero(mask)[0]
        opts = self.run_options(PRIMAL_DUAL_START if start is not None else warm)
        cb = _Callbacks(program, st, rows)
        import cyipopt  # imported here: the JAX-only path (the batched IPM) runs without it

        prob = cyipopt.Problem(n=st.n, m=len(rows), problem_obj=cb, lb=lo, ub=hi,
                               cl=onp.zeros(len(rows)), cu=onp.full(len(rows), INF))
        scale = onp.asarray(program.row_scale, float)
        if onp.any(scale != 1.0):
            prob.set_problem_scaling(obj_scaling=1.0, g_scaling=scale[rows])
            opts.setdefault("nlp_scaling_method", "user-scaling")
        for k, v in opts.items():
            prob.add_option(k, v)
        t0 = time.perf_counter()
        if start is not None:  # IPOPT's multipliers of g >= 0 rows are <= 0 (its Lagrangian is f + λᵀg)
            x, info = prob.solve(start.x, lagrange=-onp.asarray(start.mult_g)[rows],
                                 zl=onp.asarray(start.mult_lower), zu=onp.asarray(start.mult_upper))
        else:
            x, info = prob.solve(x0)
        t = time.perf_counter() - t0
        x = onp.asarray(x)
        f, g = nlp.values(program, x)
        g = onp.asarray(g)
        mult = onp.zeros(st.m)
        mult[rows] = -onp.asarray(info["mult_g"])
        msg = info["status_msg"]
        sol = Solution(x=x, f=float(f), g=g, mult_g=mult, mult_lower=onp.asarray(info["mult_x_L"]),
                       mult_upper=onp.asarray(info["mult_x_U"]), status=int(info["status"]),
                       iterations=cb.iterations, max_violation=max_violation(x, g, mask, lo, hi))
        stats = SolveStats(message=msg.decode() if isinstance(msg, bytes) else str(msg), solve_time=t,
                           eval_time=cb.eval_time, compile_time=compile_time, rows_passed=int(len(rows)),
                           options=opts)
        return sol, stats
