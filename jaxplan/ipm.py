"""A primal–dual interior-point method in pure JAX for any `nlp.Program`: one compiled
`lax.while_loop` over a state pytree, `jax.vmap` over stacked programs, no host callbacks.

    min f(x)  s.t.  c_i g_i(x) ≥ 0 (rows of the mask, c = row_scale),  lower ≤ x ≤ upper.

Slacks s (c∘g − s = 0, s > 0) with bound multipliers z ≥ 0, row multipliers y (as IPOPT's y_d and
v_L: y = z at a solution), z_l, z_u ≥ 0 of the finite bounds; L = f − yᵀ(c∘g) − z_lᵀ(x − lower) −
z_uᵀ(upper − x). Each iteration solves the primal–dual Newton system of the barrier problem
condensed to n × n,

    K dx = −r_d − J̃ᵀ((r_c + s r_y)/s + D r_p) − r_l/(x − lower) + r_u/(upper − x),
    K = ∇²L + Σ_x + J̃ᵀ D J̃,   D = z/s,   Σ_x = z_l/(x − lower) + z_u/(upper − x),

(J̃ = diag(c) J; r_d = ∇f − J̃ᵀy − z_l + z_u, r_y = y − z, r_p = c∘g − s, r_c = s∘z − μ, r_l, r_u
likewise), by Cholesky with inertia correction (K + δI until the factor is finite with a positive
diagonal, δ by IPOPT's schedule); steps keep s, x − lower, upper − x, z, z_l, z_u positive by the
fraction to the boundary τ = max(τ_min, 1 − μ), primal and dual step lengths apart (y with the
dual's); a primal start's y is IPOPT's least-squares estimate (0 if its largest exceeds
constr_mult_init_max), its z, z_l, z_u are 1 ("constant") or centred ("mu-based"). The full step,
when the filter rejects it without θ falling, gets up to max_soc of IPOPT's second-order
corrections (the same factor, the rows' residual replaced by c_soc ← α c_soc + r_p(trial)); else
the primal step backtracks (a bounded inner loop) until IPOPT's filter accepts it: with
θ = ‖c∘g − s‖₁ and the barrier objective
φ_μ = f − μ Σ ln s − μ Σ ln(x − lower) − μ Σ ln(upper − x), Armijo on φ_μ when the switching
condition holds and θ ≤ θ_min, else a sufficient decrease of θ or φ_μ; θ ≤ θ_max; not dominated
by the filter (a fixed-size buffer, cleared when μ changes, augmented after non-Armijo steps); μ
decreases monotonically (Fiacco–McCormick: when the barrier problem's error is below
κ_ε μ, μ ← max(tol/10, min(κ_μ μ, μ^θ_μ)), as IPOPT's monotone mode). The stopping test is
IPOPT's scaled KKT error (s_max = 100) ≤ tol, or ≤ acceptable_tol for `acceptable_iter`
iterations in a row.

When the line search finds no acceptable step above IPOPT's α_min, the lane enters a restoration
phase (IPOPT's, with one elastic variable per row since the rows are one-sided):

    min ρ Σ n + (ζ/2)‖D_R(x − x_R)‖²  s.t.  c∘g(x) + n − s = 0, s, n > 0, lower ≤ x ≤ upper,

ζ = √μ, D_R = diag(min(1, 1/|x_R|)), μ_R = max(μ, ‖c∘g − s‖_∞) to begin with; the same iteration
(n is eliminated with s: D = 1/(s/z + n/w), w the multipliers of n ≥ 0), its own filter. It
returns to the main problem at the first accepted point with θ ≤ κ_resto θ(x_R) that the main
filter (augmented with x_R) accepts, with slacks max(c∘g, ε) and centred multipliers.
Every lane ends with a status of `solution.STATUS`: 0 optimal, 1 acceptable, −1 iteration limit,
2 infeasible (restoration converged to a point of local infeasibility), −2 restoration failed (no
acceptable step in it), 3 stalled (no Newton step: the factorization or step not finite), −13
non-finite values; never an exception. Masked rows carry s = 1, z = 0 and never constrain. Float64.
"""

import dataclasses
import functools
import numbers
import time

import jax
import jax.numpy as jnp
import numpy as onp

from . import nlp
from .exported import Exported
from ._pytree import array_module, pytree_dataclass
from .solution import Solution

RUNNING = -50
"""A lane's status while it iterates: no code of `solution.STATUS` (until 2026-12-17 it was −2,
restoration failed, so a lane whose restoration line search failed iterated on as running)."""
FILTER = 32  # entries of the line search's filter (a ring buffer)
S_MAX = 100.0  # IPOPT's s_max of the scaled stopping test
RESTO_SLACK = 1e-8  # the smallest slack (relative) that restoration hands back to the main phase


@dataclasses.dataclass(frozen=True)
class IpmConfig:
    """Options of the interior-point method (static: part of the compiled loop)."""

    tol: float = 1e-8
    acceptable_tol: float = 1e-6
    acceptable_iter: int = 15
    max_iter: int = 300
    mu_init: float = 0.1
    kappa_eps: float = 10.0
    kappa_mu: float = 0.2
    theta_mu: float = 1.5
    tau_min: float = 0.99
    bound_push: float = 1e-2
    bound_frac: float = 1e-2
    max_backtracks: int = 40
    max_soc: int = 4
    """Second-order corrections per iteration at most (IPOPT's max_soc)."""
    kappa_soc: float = 0.99
    """Corrections stop when θ falls by less than this factor (IPOPT's kappa_soc)."""
    armijo: float = 1e-4
    kappa_sigma: float = 1e10
    """Multiplier safeguard: z ∈ [μ/(κ_Σ s), κ_Σ μ/s] after each step (IPOPT)."""
    max_inertia_tries: int = 30
    bound_relax_factor: float = 1e-8
    """Rows g ≥ −f and bounds widened by f·max(1, |bound|), as IPOPT's option of this name (its
    default): Task 1's P1a1 ends 2.2e-6 in f and 1.8e-6 rad in x from IPOPT without it, 4.6e-15 rad
    with it (tol 1e-10; measured)."""
    mult_push: float = 1e-3
    """A primal–dual start's row multipliers: at least this fraction of their centred value μ/s."""
    hessian_rows: int | None = None
    """None: the exact Hessian of the Lagrangian (every row). K: the rows' terms only of the K rows
    of largest |y| in each group that can evaluate a subset (`nlp.lagrangian_hessian`; the P#b),
    cheaper, exact where the other rows' multipliers are 0. Measured 2026-12-17 (AMD EPYC, from x0
    with the warm options): Task 2's P2b, first sample set, 132 iterations / 1.45 s exact, K = 256
    104 / 1.11 s, the same optimum; a P1b refinement 47 / 0.88 s against 39 / 0.43 s. The planner's
    IPM uses K = 256 (IpmSolver.config_default); IpmConfig's default stays exact."""
    resto_exact_hessian: bool = False
    """With hessian_rows: the restoration phase's iterations take the exact Hessian (every row's
    terms; a lax.cond on the lane's phase, where the top rows leave some out: vectorized lanes, an
    accelerator's default, compute both branches), the main phase's the top rows'. In restoration μ
    is large (0.7–1.1 where it began in the lane traced), so every row's multiplier y ≈ μ/s is
    far from 0 and the top rows' Hessian leaves much of the curvature out: on a P1b refinement of
    benchmarks/throughput.py whose rows cannot all hold (AMD EPYC, session 42) restoration with the
    top 256 rows' Hessian ran 264 of 300 iterations without converging (the lane at max_iter); with
    the exact Hessian restoration converged to the local infeasibility at iteration 97 (status 2, as
    IPOPT after 75–103), with this option it failed at iteration 106 (status −2). The planner's IPM
    uses it (IpmSolver.config_default, measured there)."""
    resto_penalty: float = 1000.0
    """ρ of the restoration problem min ρ Σ n + (ζ/2)‖D_R(x − x_R)‖², ζ = √μ (IPOPT's resto_penalty_parameter)."""
    resto_kappa: float = 0.9
    """Restoration returns when θ ≤ resto_kappa·θ(x_R) at a point the main filter accepts (IPOPT's
    required_infeasibility_reduction)."""
    bound_mult_init_method: str = "constant"
    """How a primal start's multipliers begin (IPOPT's option of this name): "constant", every row
    multiplier (the slacks' bound multipliers) and bound multiplier at bound_mult_init_val (IPOPT's
    default); "mu-based", centred (μ/s, μ/(x − lower), μ/(upper − x)) with the row multipliers at most
    mult_init_max. Measured (benchmarks/ipm_agreement.py, 2026-12-16, before the row multipliers y
    and the second-order corrections, and while a bug left "constant"'s bound multipliers centred):
    the eleven P#a from their IK starts took 178 iterations in all with "constant", 221 with
    "mu-based" (the same optima); the nine P#b from x0 427 against 402. With y and the corrections,
    "constant": 222 and 398 ("mu-based" not measured again)."""
    bound_mult_init_val: float = 1.0
    constr_mult_init_max: float = 1000.0
    """A primal start's row multipliers y are IPOPT's least-squares estimate, or 0 where its largest
    exceeds this (IPOPT's option of this name)."""
    mult_init_max: float = 1.0
    """With "mu-based": row multipliers start at min(μ/s, this), so that rows violated at the start
    (s pushed to its floor) do not start with large multipliers, whose curvature would dominate the
    first steps (uncapped, Task 2's P1a2 stalled after 11 iterations)."""
    start_with_resto: bool = False
    """Begin in the restoration phase where the start violates a row (IPOPT's option of this name):
    for a start whose linearized rows are inconsistent, where Newton steps toward the barrier
    problem's centre crawl (step lengths about 1e-3 for 100–200 iterations with the row multipliers
    growing) until a rejected step enters restoration anyway. Measured on the 44 first-set P1b of
    benchmarks/throughput.py's 256 cases whose least-distance steps give no start (AMD EPYC,
    session 41, IpmSolver.local_options): 3975 → 2399 iterations, 3 → 1 failing, the same minimum
    on 35 of the 41 both solve, 1 lower, 5 higher (2 by more than 1.5×)."""

    def __post_init__(self):
        if self.bound_mult_init_method not in ("constant", "mu-based"):
            raise ValueError(f"IpmConfig.bound_mult_init_method = {self.bound_mult_init_method!r}: expected "
                             "'constant' or 'mu-based'")
        if self.hessian_rows is not None:
            _check_count("IpmConfig.hessian_rows", self.hessian_rows)
        for name in ("start_with_resto", "resto_exact_hessian"):
            if not isinstance(getattr(self, name), (bool, onp.bool_)):
                raise ValueError(f"IpmConfig.{name} = {getattr(self, name)!r}: expected True or False")


@pytree_dataclass
class IpmState:
    x: jnp.ndarray
    s: jnp.ndarray
    z: jnp.ndarray
    """(m,) the slacks' bound multipliers (s z = μ), stepped with the dual step length."""
    y: jnp.ndarray
    """(m,) the rows' multipliers (of c∘g − s = 0: the Hessian's and the stationarity's), stepped
    with the dual step length (IPOPT's alpha_for_y "bound-mult"; "primal", its default, let y lag
    z for hundreds of iterations on perturbed Task 2 lanes, measured); y = z at a solution."""
    zl: jnp.ndarray
    zu: jnp.ndarray
    mu: jnp.ndarray
    filter_theta: jnp.ndarray
    """(FILTER,) θ of the filter's entries (inf: empty)."""
    filter_phi: jnp.ndarray
    filter_next: jnp.ndarray
    theta_max: jnp.ndarray
    theta_min: jnp.ndarray
    delta: jnp.ndarray
    """Last inertia correction (0 when none was needed)."""
    it: jnp.ndarray
    status: jnp.ndarray
    acceptable: jnp.ndarray
    """Consecutive iterations within acceptable_tol."""
    error: jnp.ndarray
    """Scaled KKT error (μ = 0) at x."""
    alpha_p: jnp.ndarray
    """Last primal step length (after the line search)."""
    alpha_d: jnp.ndarray
    """Last dual step length."""
    resto: jnp.ndarray
    """True while the lane is in the restoration phase."""
    n: jnp.ndarray
    """(m,) the restoration phase's elastic variables (0 outside it)."""
    w: jnp.ndarray
    """(m,) their bound multipliers."""
    mu_main: jnp.ndarray
    """The main phase's μ, kept while restoration runs with its own."""
    x_ref: jnp.ndarray
    """(n,) x_R: where restoration began (its proximity term's centre)."""
    theta_ref: jnp.ndarray
    """θ at x_R: restoration returns once θ ≤ resto_kappa·θ(x_R)."""
    rfilter_theta: jnp.ndarray
    """(FILTER,) the restoration problem's own filter."""
    rfilter_phi: jnp.ndarray
    rfilter_next: jnp.ndarray
    resto_iter: jnp.ndarray
    """Iterations spent in restoration."""
    f: jnp.ndarray
    g: jnp.ndarray
    """(m,) f and g at x where `at_x` (the last evaluation was there), so that `solution` need not
    evaluate them again."""
    at_x: jnp.ndarray


@pytree_dataclass
class _Direction:
    """A step of every variable: x, s, n and the multipliers y, z, w, z_l, z_u."""

    dx: jnp.ndarray
    ds: jnp.ndarray
    dn: jnp.ndarray
    dy: jnp.ndarray
    dz: jnp.ndarray
    dw: jnp.ndarray
    dzl: jnp.ndarray
    dzu: jnp.ndarray


def _bound_masks(p):
    lo, up = p.lower, p.upper
    return jnp.isfinite(lo), jnp.isfinite(up)


def _gaps(p, x):
    """(x − lower, upper − x) with 1 where a bound is infinite."""
    bl, bu = _bound_masks(p)
    return jnp.where(bl, x - jnp.where(bl, p.lower, 0.0), 1.0), jnp.where(bu, jnp.where(bu, p.upper, 0.0) - x, 1.0)


def _scaled_rows(p, g):
    """c∘g + r: the rows as the method sees them (relaxed by r = the program's `relax`)."""
    return p.row_scale * g + p.relax


@pytree_dataclass
class _Relaxed:
    """A program with its scaled rows relaxed by `relax` (m,) and its bounds widened (IPOPT's
    bound_relax_factor)."""

    program: object
    relax: jnp.ndarray

    def __getattr__(self, name):
        return getattr(self.program, name)


def relaxed(p, factor):
    """p with bounds lower − f·max(1, |lower|), upper + f·max(1, |upper|) and rows g ≥ −f (in the
    rows' own units, as IPOPT relaxes the bounds of the unscaled problem)."""
    lo = p.lower - factor * jnp.maximum(1.0, jnp.abs(p.lower))
    up = p.upper + factor * jnp.maximum(1.0, jnp.abs(p.upper))
    return _Relaxed(dataclasses.replace(p, lower=lo, upper=up), factor * p.row_scale)


def _merit(p, x, s, n, resto, mu, mu_main, x_ref, rho):
    """`_merit_of` f and g at x."""
    return _merit_of(p, *nlp.objective_and_rows(p, x), x, s, n, resto, mu, mu_main, x_ref, rho)


def _merit_of(p, f, g, x, s, n, resto, mu, mu_main, x_ref, rho):
    """(θ, φ) of the problem the lane solves (the main one or, with `resto`, restoration's), and
    (θ_o, φ_o, s_o) of the main problem at the same point with the main phase's μ, and c∘g + r there:
    θ = ‖c∘g + n − s‖₁ over the masked rows (n = 0 outside restoration), φ = f − μ (Σ ln s +
    Σ ln(x − lower) + Σ ln(upper − x)) with, in restoration, f replaced by ρ Σ n + (ζ/2)‖D_R(x − x_R)‖²
    and − μ Σ ln n added (ζ = √μ). s_o is the slack the main problem would take here: s itself outside
    restoration, max(c∘g, ε·max(1, |c∘g|)) in it (ε = RESTO_SLACK: n ≥ μ/ρ keeps every row's
    c∘g − s ≠ 0, so restoration's own slacks would leave m·μ/ρ of θ on rows that hold);
    θ_o = ‖c∘g − s_o‖₁, φ_o as φ with f, s_o and μ_main. Values are inf where a log argument is not
    positive or a value is not finite; f, g (m,) the objective and rows at x."""
    m = p.row_mask
    el = m & resto
    bl, bu = _bound_masks(p)
    dl, du = _gaps(p, x)
    gt = _scaled_rows(p, g)
    ok = jnp.all(jnp.where(bl, dl > 0, True)) & jnp.all(jnp.where(bu, du > 0, True)) & jnp.all(s > 0) \
        & jnp.all(jnp.where(el, n > 0, True))
    barrier = (jnp.sum(jnp.where(m, jnp.log(jnp.where(m, s, 1.0)), 0.0))
               + jnp.sum(jnp.where(bl, jnp.log(jnp.where(bl & (dl > 0), dl, 1.0)), 0.0))
               + jnp.sum(jnp.where(bu, jnp.log(jnp.where(bu & (du > 0), du, 1.0)), 0.0)))
    log_n = jnp.sum(jnp.where(el, jnp.log(jnp.where(el & (n > 0), n, 1.0)), 0.0))
    d_ref = _resto_scaling(x_ref)
    resto_f = rho * jnp.sum(jnp.where(el, n, 0.0)) + 0.5 * jnp.sqrt(mu) * jnp.sum((d_ref * (x - x_ref)) ** 2)
    phi = jnp.where(resto, resto_f - mu * log_n, f) - mu * barrier
    s_o = jnp.where(resto, _pushed_slacks(p, gt, RESTO_SLACK), jnp.where(m, s, 1.0))
    barrier_o = barrier + jnp.where(resto, jnp.sum(jnp.where(m, jnp.log(s_o) - jnp.log(jnp.where(m, s, 1.0)), 0.0)),
                                    0.0)
    phi_o = f - mu_main * barrier_o
    theta_o = jnp.sum(jnp.where(m, jnp.abs(gt - s_o), 0.0))
    theta = jnp.sum(jnp.where(m, jnp.abs(gt + jnp.where(el, n, 0.0) - s), 0.0))
    good = ok & jnp.isfinite(phi) & jnp.isfinite(theta) & jnp.isfinite(phi_o)
    inf = jnp.inf
    return (jnp.where(good, theta, inf), jnp.where(good, phi, inf), jnp.where(good, theta_o, inf),
            jnp.where(good, phi_o, inf), s_o, gt)


def _pushed_slacks(p, gt, push):
    """Slacks max(c∘g, push·max(1, |c∘g|)) on the masked rows, 1 on the others: a start's, and those
    that restoration hands back to the main problem."""
    return jnp.where(p.row_mask, jnp.maximum(gt, push * jnp.maximum(1.0, jnp.abs(gt))), 1.0)


def _centred_multipliers(p, s, dl, du, mu, cfg: IpmConfig):
    """The "mu-based" multipliers at slacks s and bound gaps dl, du: z = min(μ/s, mult_init_max),
    z_l = μ/dl, z_u = μ/du (0 on masked rows and absent bounds)."""
    bl, bu = _bound_masks(p)
    return (jnp.where(p.row_mask, jnp.minimum(mu / s, cfg.mult_init_max), 0.0), jnp.where(bl, mu / dl, 0.0),
            jnp.where(bu, mu / du, 0.0))


def _resto_scaling(x_ref):
    """D_R = min(1, 1/|x_R|) (IPOPT's restoration proximity scaling)."""
    return jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.abs(x_ref), 1e-300))


def _residuals(p, grad, gt, Jt, st: IpmState, mu, rho):
    """(r_d, r_p, r_c, r_l, r_u, r_n, r_w, r_y) of the barrier problem with parameter mu at the
    state (masked): `grad` is the gradient of the lane's objective (restoration's in restoration),
    r_n = ρ − y − w and r_w = n∘w − μ the elastic variables' dual and complementarity residuals (0
    outside restoration), r_y = y − z the slacks' stationarity."""
    m = p.row_mask
    el = m & st.resto
    bl, bu = _bound_masks(p)
    dl, du = _gaps(p, st.x)
    z, s, y = jnp.where(m, st.z, 0.0), jnp.where(m, st.s, 1.0), jnp.where(m, st.y, 0.0)
    zl, zu = jnp.where(bl, st.zl, 0.0), jnp.where(bu, st.zu, 0.0)
    r_d = grad - Jt.T @ y - zl + zu
    return (r_d, jnp.where(m, gt + jnp.where(el, st.n, 0.0) - s, 0.0), jnp.where(m, s * z - mu, 0.0),
            jnp.where(bl, dl * zl - mu, 0.0), jnp.where(bu, du * zu - mu, 0.0),
            jnp.where(el, rho - y - st.w, 0.0), jnp.where(el, st.n * st.w - mu, 0.0), y - z)


def _error(p, st: IpmState, residuals):
    """IPOPT's scaled KKT error from `_residuals` (of the restoration problem in restoration)."""
    r_d, r_p, r_cs, r_l, r_u, r_n, r_w, r_y = residuals
    m = p.row_mask
    el = m & st.resto
    bl, bu = _bound_masks(p)
    zl, zu = jnp.where(bl, st.zl, 0.0), jnp.where(bu, st.zu, 0.0)
    z, w = jnp.where(m, st.z, 0.0), jnp.where(el, st.w, 0.0)
    r_c = jnp.concatenate([r_cs, r_l, r_u, r_w])
    count = jnp.sum(m) + jnp.sum(bl) + jnp.sum(bu) + jnp.sum(el)
    total = jnp.sum(jnp.abs(z)) + jnp.sum(jnp.abs(zl)) + jnp.sum(jnp.abs(zu)) + jnp.sum(jnp.abs(w))
    s_d = jnp.maximum(S_MAX, total / jnp.maximum(count, 1)) / S_MAX
    bound_total = jnp.sum(jnp.abs(zl)) + jnp.sum(jnp.abs(zu)) + jnp.sum(jnp.abs(w))
    s_c = jnp.maximum(S_MAX, bound_total / jnp.maximum(jnp.sum(bl) + jnp.sum(bu) + jnp.sum(el), 1)) / S_MAX
    dual = jnp.maximum(jnp.max(jnp.abs(r_d)), jnp.maximum(jnp.max(jnp.abs(r_n), initial=0.0),
                                                         jnp.max(jnp.abs(r_y), initial=0.0)))
    return jnp.maximum(jnp.maximum(dual / s_d, jnp.max(jnp.abs(r_p), initial=0.0)),
                       jnp.max(jnp.abs(r_c), initial=0.0) / s_c)


def _cholesky(K, delta_last, cfg: IpmConfig):
    """(Cholesky factor of K + δI, δ): δ = 0 if K is positive definite, else IPOPT's schedule from
    max(1e-4, δ_last/3) (×100 the first time, ×8 after) until the factor is finite and positive."""
    n = K.shape[0]
    eye = jnp.eye(n, dtype=K.dtype)

    def ok(L):
        d = jnp.diagonal(L)
        return jnp.all(jnp.isfinite(L)) & jnp.all(d > 0)

    L0 = jnp.linalg.cholesky(K)
    first = jnp.where(delta_last > 0, jnp.maximum(1e-20, delta_last / 3.0), 1e-4)

    def cond(c):
        L, delta, k, good = c
        return (~good) & (k < cfg.max_inertia_tries)

    def body(c):
        L, delta, k, good = c
        d = jnp.where(k == 0, first, delta * jnp.where(delta_last > 0, 8.0, jnp.where(k == 1, 100.0, 8.0)))
        L = jnp.linalg.cholesky(K + d * eye)
        return L, d, k + 1, ok(L)

    L, delta, _, good = jax.lax.while_loop(cond, body, (L0, jnp.asarray(0.0, K.dtype), 0, ok(L0)))
    return L, delta, good


def _chol_solve(L, b):
    y = jax.scipy.linalg.solve_triangular(L, b, lower=True)
    return jax.scipy.linalg.solve_triangular(L.T, y, lower=False)


def _max_step(v, dv, tau, mask):
    """Largest α ∈ (0, 1] with v + α dv ≥ (1 − τ) v on the masked entries (v > 0)."""
    ratio = jnp.where(mask & (dv < 0), -tau * v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


@pytree_dataclass
class Start:
    """Where and how a lane starts, as traced values (lanes with other starts or barrier options
    share one compiled loop): x0 (n,), row multipliers z0 (m,, unscaled) and bound multipliers zl,
    zu (n,) (used where `dual`), μ_0 and IPOPT's bound_push / bound_frac."""

    x: jnp.ndarray
    z: jnp.ndarray
    zl: jnp.ndarray
    zu: jnp.ndarray
    dual: jnp.ndarray
    mu: jnp.ndarray
    bound_push: jnp.ndarray
    bound_frac: jnp.ndarray
    mult_push: jnp.ndarray
    """A primal–dual start's row multipliers are at least mult_push·μ/s (its centred value)."""
    resto: jnp.ndarray
    """Begin in restoration where a row is violated at the start (IpmConfig.start_with_resto)."""


def make_start(p, x0, cfg: IpmConfig, mu_init=None, z0=None, zl0=None, zu0=None) -> Start:
    """The Start of x0 (and, for a primal–dual start, row multipliers z0 and bound multipliers zl0,
    zu0, 0 where not given) with cfg's μ_0 (or mu_init) and pushes."""
    # numpy on the host (a batch stacks them there: no device op per leaf), jnp where traced
    xp = array_module(x0, z0, zl0, zu0, mu_init)
    f64 = xp.float64
    zeros = lambda k, v: xp.zeros(k, f64) if v is None else xp.asarray(v, f64)  # noqa: E731
    return Start(x=xp.asarray(x0, f64), z=zeros(p.layout.m, z0), zl=zeros(p.n, zl0), zu=zeros(p.n, zu0),
                 dual=xp.asarray(z0 is not None), mu=xp.asarray(cfg.mu_init if mu_init is None else mu_init, f64),
                 bound_push=xp.asarray(cfg.bound_push, f64), bound_frac=xp.asarray(cfg.bound_frac, f64),
                 mult_push=xp.asarray(cfg.mult_push, f64), resto=xp.asarray(bool(cfg.start_with_resto)))


def init_state(p, start: Start, cfg: IpmConfig) -> IpmState:
    """The start: x0 pushed into the bounds' interior (IPOPT's bound_push / bound_frac), slacks
    s = max(c∘g(x), push), multipliers by cfg.bound_mult_init_method (constant: all
    bound_mult_init_val; mu-based: z = min(μ/s, mult_init_max), z_l = μ/(x − lower), z_u =
    μ/(upper − x)) or, for a primal–dual start, z = max(z0/c, mult_push·μ/s), z_l = max(zl0,
    mult_push·μ/(x − lower)), z_u = max(zu0, mult_push·μ/(upper − x))."""
    x = _pushed_start(p, start)
    return _init_at(p, start, x, nlp.first_order(p, x), cfg)


def _pushed_start(p, start: Start):
    """x0 pushed into the bounds' interior (IPOPT's bound_push / bound_frac)."""
    lo, up = p.lower, p.upper
    bl, bu = _bound_masks(p)
    lo0, up0 = jnp.where(bl, lo, -1e300), jnp.where(bu, up, 1e300)
    width = jnp.where(bl & bu, up0 - lo0, jnp.inf)
    pl = jnp.minimum(start.bound_push * jnp.maximum(1.0, jnp.abs(jnp.where(bl, lo, 0.0))), start.bound_frac * width)
    pu = jnp.minimum(start.bound_push * jnp.maximum(1.0, jnp.abs(jnp.where(bu, up, 0.0))), start.bound_frac * width)
    return jnp.clip(start.x, jnp.where(bl, lo0 + pl, -jnp.inf), jnp.where(bu, up0 - pu, jnp.inf))


def _init_at(p, start: Start, x, first_order, cfg: IpmConfig) -> IpmState:
    """`init_state` at the pushed x with nlp.first_order's (f, ∇f, g, J) there."""
    mu = start.mu
    bl, bu = _bound_masks(p)
    f, grad, g, J = first_order
    gt, Jt, finite = _scaled_first_order(p, f, grad, g, J)
    m = p.row_mask
    s = _pushed_slacks(p, gt, start.bound_push)
    dl, du = _gaps(p, x)
    constant = cfg.bound_mult_init_method == "constant"
    v = cfg.bound_mult_init_val
    z_c, zl_c, zu_c = _centred_multipliers(p, s, dl, du, mu, cfg)
    z = jnp.where(m, jnp.where(start.dual, jnp.maximum(start.z / p.row_scale, start.mult_push * mu / s),
                               v if constant else z_c), 0.0)
    zl = jnp.where(start.dual, jnp.where(bl, jnp.maximum(start.zl, start.mult_push * zl_c), 0.0),
                   zl_c if not constant else jnp.where(bl, v, 0.0))
    zu = jnp.where(start.dual, jnp.where(bu, jnp.maximum(start.zu, start.mult_push * zu_c), 0.0),
                   zu_c if not constant else jnp.where(bu, v, 0.0))
    zero = jnp.asarray(0.0, jnp.float64)
    theta0 = jnp.sum(jnp.where(m, jnp.abs(gt - s), 0.0))
    empty = jnp.full(FILTER, jnp.inf)
    y = jax.lax.cond(start.dual, lambda: z,  # (one branch where the lane is not batched)
                     lambda: _least_squares_multipliers(grad - zl + zu, Jt, z, cfg.constr_mult_init_max))
    st = IpmState(x=x, s=s, z=z, y=y, zl=zl, zu=zu, mu=mu, filter_theta=empty, filter_phi=empty,
                  filter_next=jnp.asarray(0), theta_max=1e4 * jnp.maximum(1.0, theta0),
                  theta_min=1e-4 * jnp.maximum(1.0, theta0), delta=zero,
                  it=jnp.asarray(0), status=jnp.asarray(RUNNING), acceptable=jnp.asarray(0),
                  error=jnp.asarray(jnp.inf, jnp.float64), alpha_p=zero, alpha_d=zero,
                  resto=jnp.asarray(False), n=jnp.zeros_like(s), w=jnp.zeros_like(s), mu_main=mu, x_ref=x,
                  theta_ref=zero, rfilter_theta=empty, rfilter_phi=empty, rfilter_next=jnp.asarray(0),
                  resto_iter=jnp.asarray(0), f=f, g=g, at_x=jnp.asarray(True))
    # iteration 0's stopping test (optimal or non-finite: the status it would set there), so that a
    # start at a solution (a converged least-distance start) needs no iteration call; the
    # acceptable count is left to the iterations
    err0 = _error(p, st, _residuals(p, grad, gt, Jt, st, 0.0, cfg.resto_penalty))
    status = jnp.where(~finite, -13, jnp.where(err0 <= cfg.tol, 0, RUNNING)).astype(st.status.dtype)
    st = dataclasses.replace(st, status=status, error=err0)
    # start_with_resto: a running lane that violates a row begins in restoration (no iteration counted)
    phi0 = _merit_of(p, f, g, x, s, jnp.zeros_like(s), False, mu, mu, x, cfg.resto_penalty)[1]
    resto = start.resto & (status == RUNNING) & jnp.any(m & (gt < 0.0))
    entered = dataclasses.replace(_enter_restoration(p, st, gt, mu, theta0, phi0, cfg), it=st.it)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(resto, a, b), entered, st)


def _least_squares_multipliers(q, Jt, z, cap):
    """IPOPT's least-squares row multipliers: y minimizing ‖q − J̃ᵀy‖² + ‖y − z‖² (the dual
    infeasibility in x and s; q = ∇f − z_l + z_u), y = z + J̃(J̃ᵀJ̃ + I)⁻¹(q − J̃ᵀz) (an n × n
    solve); 0 where max |y| exceeds `cap` (IPOPT's constr_mult_init_max)."""
    n = Jt.shape[1]
    t = Jt @ jnp.linalg.solve(Jt.T @ Jt + jnp.eye(n, dtype=Jt.dtype), q - Jt.T @ z)
    y = z + t
    return jnp.where(jnp.max(jnp.abs(y), initial=0.0) <= cap, y, 0.0)


def _enter_restoration(p, st: IpmState, gt, mu, theta0, phi0, cfg: IpmConfig) -> IpmState:
    """The restoration phase's start at st.x (IPOPT's): μ_R = max(μ, ‖c∘g − s‖_∞); elastic
    n = max(s − c∘g, 0) + μ_R/ρ and slacks s = c∘g + n (the rows c∘g + n − s = 0 hold), multipliers
    centred (z = min(μ_R/s, ρ/2), w = μ_R/n, z_l, z_u likewise); the main filter keeps (θ, φ) of x_R,
    so that restoration returns to a point that improves on it."""
    m = p.row_mask
    rho = cfg.resto_penalty
    bl, bu = _bound_masks(p)
    s = jnp.where(m, st.s, 1.0)
    mu_r = jnp.maximum(mu, jnp.max(jnp.where(m, jnp.abs(gt - s), 0.0)))
    n = jnp.where(m, jnp.maximum(s - gt, 0.0) + mu_r / rho, 0.0)
    s_r = jnp.where(m, gt + n, 1.0)
    dl, du = _gaps(p, st.x)
    z_r = jnp.where(m, jnp.minimum(mu_r / s_r, 0.5 * rho), 0.0)
    slot = st.filter_next % FILTER
    empty = jnp.full(FILTER, jnp.inf)
    return dataclasses.replace(
        st, resto=jnp.asarray(True), mu=mu_r, mu_main=mu, x_ref=st.x, theta_ref=theta0, n=n, s=s_r,
        z=z_r, y=z_r, w=jnp.where(m, mu_r / jnp.where(m, n, 1.0), 0.0),
        zl=jnp.where(bl, mu_r / dl, 0.0), zu=jnp.where(bu, mu_r / du, 0.0),
        filter_theta=st.filter_theta.at[slot].set((1.0 - 1e-5) * theta0),
        filter_phi=st.filter_phi.at[slot].set(phi0 - 1e-8 * theta0), filter_next=st.filter_next + 1,
        rfilter_theta=empty, rfilter_phi=empty, rfilter_next=jnp.asarray(0), delta=jnp.asarray(0.0, jnp.float64),
        acceptable=jnp.asarray(0), alpha_p=jnp.asarray(0.0, jnp.float64), alpha_d=jnp.asarray(0.0, jnp.float64),
        it=st.it + 1)


def _alpha_min(theta0, dphi, theta_min):
    """IPOPT's smallest step length before restoration: γ_α·min(γ_θ, γ_φ θ/(−∇φᵀd), δ θ^s_θ/(−∇φᵀd)^s_φ)
    (the last term only where θ ≤ θ_min), γ_α γ_θ for an ascent direction."""
    descent = dphi < 0
    neg = jnp.where(descent, -dphi, 1.0)
    a = jnp.minimum(1e-5, 1e-8 * theta0 / neg)
    a = jnp.where(theta0 <= theta_min, jnp.minimum(a, theta0 ** 1.1 / neg ** 2.3), a)
    return 0.05 * jnp.where(descent, a, 1e-5)


def _scaled_first_order(p, f, grad_f, g, J):
    """(c∘g, c∘J, whether f, ∇f and the masked rows' values and derivatives are finite), the rows
    off the mask 0."""
    m = p.row_mask
    gt, Jt = _scaled_rows(p, g), p.row_scale[:, None] * J
    finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(grad_f)) & jnp.all(jnp.where(m, jnp.isfinite(gt), True)) \
        & jnp.all(jnp.where(m[:, None], jnp.isfinite(Jt), True))
    return jnp.where(m, gt, 0.0), jnp.where(m[:, None], Jt, 0.0), finite


def _iteration(p, st: IpmState, cfg: IpmConfig, first_order=None) -> IpmState:
    """One iteration from st (first_order: nlp.first_order's (f, ∇f, g, J) at st.x, else evaluated)."""
    m = p.row_mask
    resto = st.resto
    el = m & resto
    rho = cfg.resto_penalty
    bl, bu = _bound_masks(p)
    f, grad_f, g, J = nlp.first_order(p, st.x) if first_order is None else first_order
    c = p.row_scale
    gt, Jt, finite = _scaled_first_order(p, f, grad_f, g, J)
    d_ref2 = _resto_scaling(st.x_ref) ** 2

    def grad_obj(mu_):
        """∇ of the lane's objective: f's, or restoration's proximity term's (ζ = √μ)."""
        return jnp.where(resto, jnp.sqrt(mu_) * d_ref2 * (st.x - st.x_ref), grad_f)

    err0 = _error(p, st, _residuals(p, grad_obj(st.mu), gt, Jt, st, 0.0, rho))
    # a lane that stops at x (optimal, acceptable, restoration converged, non-finite) takes no step:
    # lax.cond skips the step's Hessian and line search where the lane is not batched (one lane)
    acc = jnp.where(resto, 0, jnp.where(err0 <= cfg.acceptable_tol, st.acceptable + 1, 0))
    early = ~finite | (err0 <= cfg.tol) | (~resto & (acc >= cfg.acceptable_iter))
    early_status = jnp.where(~finite, -13, jnp.where(resto, 2, jnp.where(err0 <= cfg.tol, 0, 1)))
    early_status = early_status.astype(st.status.dtype)

    def step():
        # μ update (monotone): the barrier problem solved well enough
        err_mu = _error(p, st, _residuals(p, grad_obj(st.mu), gt, Jt, st, st.mu, rho))
        mu = jnp.where(err_mu <= cfg.kappa_eps * st.mu,
                       jnp.maximum(cfg.tol / 10.0, jnp.minimum(cfg.kappa_mu * st.mu, st.mu ** cfg.theta_mu)), st.mu)
        # the Newton system, condensed (the elastic variables eliminated with the slacks)
        z, y = jnp.where(m, st.z, 0.0), jnp.where(m, st.y, 0.0)
        s = jnp.where(m, st.s, 1.0)
        n = jnp.where(el, st.n, 0.0)
        w = jnp.where(el, st.w, 1.0)
        dl, du = _gaps(p, st.x)
        zl, zu = jnp.where(bl, st.zl, 0.0), jnp.where(bu, st.zu, 0.0)
        grad = grad_obj(mu)
        r_d, r_p, r_c, r_l, r_u, r_n, r_w, r_y = _residuals(p, grad, gt, Jt, st, mu, rho)
        denom = s + jnp.where(el, z * n / w, 0.0)  # s/z + n/w = denom/z
        D = jnp.where(m, z / denom, 0.0)
        sigma_x = jnp.where(bl, zl / dl, 0.0) + jnp.where(bu, zu / du, 0.0)
        lam, sigma = -c * y, jnp.where(resto, 0.0, 1.0)
        if cfg.resto_exact_hessian and nlp.top_rows_leave_out(p.layout, cfg.hessian_rows):  # restoration: every row
            H = jax.lax.cond(resto, lambda: nlp.lagrangian_hessian(p, st.x, lam, sigma),
                             lambda: nlp.lagrangian_hessian(p, st.x, lam, sigma, cfg.hessian_rows))
        else:
            H = nlp.lagrangian_hessian(p, st.x, lam, sigma, cfg.hessian_rows)
        K = H + (Jt * D[:, None]).T @ Jt + jnp.diag(sigma_x + jnp.where(resto, jnp.sqrt(mu) * d_ref2, 0.0))
        L, delta, factored = _cholesky(0.5 * (K + K.T), st.delta, cfg)
        tau = jnp.maximum(cfg.tau_min, 1.0 - mu)

        def newton(rp):
            """(direction, primal and dual step lengths) of the factored system with the rows' residual
            rp: r_p for the Newton step, a second-order correction's c_soc for that."""
            Dr = jnp.where(m, D * rp + (r_c + s * r_y) / denom - jnp.where(el, z * (r_w + n * r_n) / (w * denom), 0.0),
                           0.0)
            rhs = -r_d - Jt.T @ Dr - jnp.where(bl, r_l / dl, 0.0) + jnp.where(bu, r_u / du, 0.0)
            dx = _chol_solve(L, rhs)
            dy = jnp.where(m, -(D * (Jt @ dx) + Dr), 0.0)
            dw = jnp.where(el, r_n - dy, 0.0)
            dn = jnp.where(el, -(r_w + n * dw) / w, 0.0)
            d = _Direction(dx=dx, ds=jnp.where(m, Jt @ dx + rp + dn, 0.0), dn=dn, dy=dy, dz=jnp.where(m, dy + r_y, 0.0),
                           dw=dw, dzl=jnp.where(bl, -(r_l + zl * dx) / dl, 0.0),
                           dzu=jnp.where(bu, -(r_u - zu * dx) / du, 0.0))
            a_p_ = jnp.minimum(jnp.minimum(jnp.minimum(_max_step(s, d.ds, tau, m), _max_step(dl, dx, tau, bl)),
                                           _max_step(du, -dx, tau, bu)), _max_step(n, dn, tau, el))
            a_d_ = jnp.minimum(jnp.minimum(jnp.minimum(_max_step(z, d.dz, tau, m), _max_step(zl, d.dzl, tau, bl)),
                                           _max_step(zu, d.dzu, tau, bu)), _max_step(w, dw, tau, el))
            return d, a_p_, a_d_

        d0, a_p, a_d0 = newton(r_p)
        dx, ds, dn = d0.dx, d0.ds, d0.dn
        # filter line search (IPOPT's: switching condition, Armijo or sufficient decrease, filter), on the
        # lane's problem and its own filter (restoration has one of its own)
        reset = mu != st.mu
        f_theta = jnp.where(reset, jnp.inf, jnp.where(resto, st.rfilter_theta, st.filter_theta))
        f_phi = jnp.where(reset, jnp.inf, jnp.where(resto, st.rfilter_phi, st.filter_phi))
        theta_max = jnp.where(resto, 1e4, st.theta_max)
        theta_min = jnp.where(resto, 1e-4, st.theta_min)
        mu_main = jnp.where(resto, st.mu_main, mu)

        def merit(x_, s_, n_):
            return _merit(p, x_, s_, n_, resto, mu, mu_main, st.x_ref, rho)

        theta0, phi0 = _merit_of(p, f, g, st.x, s, n, resto, mu, mu_main, st.x_ref, rho)[:2]  # f, g at st.x
        grad_phi = grad - mu * jnp.where(bl, 1.0 / dl, 0.0) + mu * jnp.where(bu, 1.0 / du, 0.0)
        dphi = grad_phi @ dx - mu * jnp.sum(jnp.where(m, ds / s, 0.0)) \
            + jnp.sum(jnp.where(el, rho * dn - mu * dn / jnp.where(el, n, 1.0), 0.0))
        alpha_min = _alpha_min(theta0, dphi, theta_min)

        def acceptable(alpha, d, alpha_test):
            """The filter's verdict on x + α d (α_test: the step length of the switching and Armijo
            conditions, the Newton step's also for a correction): (ok, Armijo step, θ, θ_o, φ_o, s_o,
            the trial's rows' residual c∘g + n − s)."""
            theta_t, phi_t, theta_o, phi_o, s_o, gt_t = merit(st.x + alpha * d.dx, s + alpha * d.ds, n + alpha * d.dn)
            switching = (dphi < 0) & (alpha_test * (-dphi) ** 2.3 > theta0 ** 1.1)
            armijo = phi_t <= phi0 + cfg.armijo * alpha_test * dphi
            f_type = switching & (theta0 <= theta_min)
            decrease = (theta_t <= (1.0 - 1e-5) * theta0) | (phi_t <= phi0 - 1e-8 * theta0)
            dominated = jnp.any((theta_t >= f_theta) & (phi_t >= f_phi))
            ok = jnp.isfinite(phi_t) & (theta_t <= theta_max) & ~dominated & jnp.where(f_type, armijo, decrease)
            rp_t = jnp.where(m, gt_t + alpha * d.dn + n - (s + alpha * d.ds), 0.0)
            return ok, f_type & armijo, theta_t, theta_o, phi_o, s_o, rp_t

        # the full step first; rejected with θ not decreased, up to max_soc second-order corrections
        # (IPOPT's: c_soc ← α_soc c_soc + (c∘g + n − s)(trial), the same factorization), until one is
        # accepted or θ falls by less than κ_soc; then backtracking along the Newton step. One loop
        # of trials (the program's rows traced once): phase FULL, SOC, BACKTRACK, then DONE.
        FULL, SOC, BACK, DONE = 0, 1, 2, 3

        def trial_body(c_):
            phase, k = c_["phase"], c_["k"]
            in_soc = phase == SOC
            c_new = c_["a_soc"] * c_["c_soc"] + c_["rp"]
            # the trial's direction: a correction's in SOC, else the Newton step's
            d, a2, ad2 = jax.lax.cond(in_soc, lambda: newton(c_new), lambda: (d0, a_p, a_d0))
            alpha = jnp.where(phase == BACK, c_["alpha"], a2)
            ok, arm, theta_t, tho, pho, so, rp_t = acceptable(alpha, d, jnp.where(phase == BACK, alpha, a_p))
            # rejected: FULL → corrections where θ did not fall; SOC → another while θ fell by κ_soc
            # and corrections are left; else backtracking (from α_p/2 after FULL and SOC)
            soc_next = jnp.where(in_soc, (theta_t <= cfg.kappa_soc * c_["theta_prev"]) & (k + 1 < cfg.max_soc),
                                 (phase == FULL) & (theta_t >= theta0) & (cfg.max_soc > 0))
            a_next = 0.5 * jnp.where(phase == BACK, alpha, a_p)
            k_back = jnp.where(phase == BACK, k + 1, 1)
            back = (k_back < cfg.max_backtracks) & (a_next >= alpha_min)
            nxt = jnp.where(ok, DONE, jnp.where(soc_next, SOC, jnp.where(back, BACK, DONE)))
            return dict(phase=nxt.astype(phase.dtype), accepted=ok, soc=in_soc & ok,
                        k=jnp.where(soc_next, jnp.where(in_soc, k + 1, 0), k_back).astype(k.dtype),
                        alpha=jnp.where(ok, alpha, a_next), theta_prev=theta_t,
                        c_soc=jnp.where(in_soc, c_new, r_p), a_soc=alpha, rp=rp_t, d=d,
                        a_d=ad2, armijo=arm, theta_o=tho, phi_o=pho, s_o=so)

        inf = jnp.asarray(jnp.inf, jnp.float64)
        start = dict(phase=jnp.asarray(FULL, jnp.int32), accepted=jnp.asarray(False), soc=jnp.asarray(False),
                     k=jnp.asarray(0, jnp.int32), alpha=a_p, theta_prev=inf, c_soc=r_p, a_soc=a_p,
                     rp=jnp.zeros_like(r_p), d=d0, a_d=a_d0, armijo=jnp.asarray(False), theta_o=inf, phi_o=inf,
                     s_o=s)
        t = jax.lax.while_loop(lambda c_: c_["phase"] != DONE, trial_body, start)
        accepted, soc_ok = t["accepted"], t["soc"]
        # a corrected step (only tried where the full step was rejected): its direction, its step lengths
        d = jax.tree_util.tree_map(lambda u, v: jnp.where(soc_ok, u, v), t["d"], d0)
        alpha, a_d = t["alpha"], jnp.where(soc_ok, t["a_d"], a_d0)
        armijo_step, theta_o, phi_o, s_o = t["armijo"], t["theta_o"], t["phi_o"], t["s_o"]
        dx, ds, dn, dy, dz, dw, dzl, dzu = d.dx, d.ds, d.dn, d.dy, d.dz, d.dw, d.dzl, d.dzu
        augment = accepted & ~armijo_step
        slot = jnp.where(resto, st.rfilter_next, st.filter_next) % FILTER
        f_theta = jnp.where(augment, f_theta.at[slot].set((1.0 - 1e-5) * theta0), f_theta)
        f_phi = jnp.where(augment, f_phi.at[slot].set(phi0 - 1e-8 * theta0), f_phi)
        nxt = augment.astype(st.filter_next.dtype)
        x = st.x + alpha * dx
        s_new = jnp.where(m, s + alpha * ds, 1.0)
        n_new = jnp.where(el, n + alpha * dn, 0.0)
        # restoration ends at an accepted point that the main filter accepts with θ ≤ κ θ(x_R)
        back = resto & accepted & (theta_o <= cfg.resto_kappa * st.theta_ref) \
            & ~jnp.any((theta_o >= st.filter_theta) & (phi_o >= st.filter_phi))
        mu_next = jnp.where(back, st.mu_main, mu)

        # IPOPT's safeguard keeps each multiplier within a factor κ_Σ of its centred value μ/gap
        def safeguard(v, gap, mask):
            return jnp.where(mask, jnp.clip(v, mu_next / (cfg.kappa_sigma * gap), cfg.kappa_sigma * mu_next / gap), 0.0)

        dl_n, du_n = _gaps(p, x)
        z_new = safeguard(z + a_d * dz, s_new, m)
        zl_new, zu_new = safeguard(zl + a_d * dzl, dl_n, bl), safeguard(zu + a_d * dzu, du_n, bu)
        w_new = jnp.where(el & ~back, safeguard(w + a_d * dw, jnp.where(el, n_new, 1.0), el), 0.0)
        # back from restoration: the main problem's slacks s_o there, multipliers centred (mu-based)
        s_new = jnp.where(back, s_o, s_new)
        z_c, zl_c, zu_c = _centred_multipliers(p, s_new, dl_n, du_n, mu_next, cfg)
        z_new, zl_new, zu_new = (jnp.where(back, a, b) for a, b in ((z_c, z_new), (zl_c, zl_new), (zu_c, zu_new)))
        y_new = jnp.where(back, z_c, jnp.where(m, y + a_d * dy, 0.0))
        step_ok = factored & jnp.all(jnp.isfinite(dx))
        new = dataclasses.replace(
            st, x=x, s=s_new, z=z_new, y=y_new, zl=zl_new, zu=zu_new, mu=mu_next,
            filter_theta=jnp.where(resto, st.filter_theta, f_theta), filter_phi=jnp.where(resto, st.filter_phi, f_phi),
            filter_next=st.filter_next + jnp.where(resto, 0, nxt),
            rfilter_theta=jnp.where(resto, f_theta, st.rfilter_theta),
            rfilter_phi=jnp.where(resto, f_phi, st.rfilter_phi),
            rfilter_next=st.rfilter_next + jnp.where(resto, nxt, 0),
            delta=delta, it=st.it + 1, error=err0, alpha_p=alpha, alpha_d=a_d, resto=resto & ~back,
            n=jnp.where(back, 0.0, n_new), w=w_new, resto_iter=st.resto_iter + resto.astype(st.resto_iter.dtype))
        # a failed step (the lane did not stop at x, `early`): stalled, or restoration failed (in it);
        # a step the line search rejects in the main phase enters restoration
        status = jnp.where(~step_ok, 3, jnp.where(resto & ~accepted, -2, RUNNING)).astype(st.status.dtype)
        stop = status != RUNNING
        kept = dataclasses.replace(st, status=status, error=err0, acceptable=acc)
        stepped = dataclasses.replace(new, acceptable=acc)
        entered = _enter_restoration(p, dataclasses.replace(st, error=err0, acceptable=acc), gt, mu, theta0, phi0, cfg)
        out = jax.tree_util.tree_map(lambda a, b: jnp.where(accepted | resto, a, b), stepped, entered)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(stop, a, b), kept, out)

    out = jax.lax.cond(early, lambda: dataclasses.replace(st, status=early_status, error=err0, acceptable=acc),
                       step)
    at_x = jnp.all(out.x == st.x)  # x kept (a stop, a failed step): this iteration's f and g are at it
    return dataclasses.replace(out, f=jnp.where(at_x, f, out.f), g=jnp.where(at_x, g, out.g), at_x=at_x)


def _run(p, st: IpmState, limit, cfg: IpmConfig) -> IpmState:
    """st iterated on p (the original program; relaxed here) until it stops or reaches `limit`
    iterations."""
    q = relaxed(p, cfg.bound_relax_factor)
    return jax.lax.while_loop(lambda s_: _going(s_, limit), lambda s_: _iteration(q, s_, cfg), st)


def _going(st: IpmState, limit):
    """Whether a lane iterates on: still running and below `limit` iterations (jax or numpy)."""
    return (st.status == RUNNING) & (st.it < limit)


def _finished(st: IpmState) -> IpmState:
    """A lane still running at the end has reached the iteration limit (status −1)."""
    return dataclasses.replace(st, status=jnp.where(st.status == RUNNING, -1, st.status))


def solve_state(p, start: Start, cfg: IpmConfig = IpmConfig()) -> IpmState:
    """The final IpmState of the method from a Start (pure; jit and vmap apply)."""
    return _finished(_run(p, init_state(relaxed(p, cfg.bound_relax_factor), start, cfg), cfg.max_iter, cfg))


def solution(p, st: IpmState) -> Solution:
    """The Solution of a final state: x projected onto the original bounds (IPOPT's
    honor_original_bounds: the relaxed bounds let x pass them by up to bound_relax_factor), f and
    g there (the state's own where its last evaluation was there), unscaled row multipliers λ = c∘z,
    violation over the masked rows."""
    x = jnp.clip(st.x, p.lower, p.upper)
    f, g = jax.lax.cond(st.at_x & jnp.all(x == st.x), lambda: (st.f, st.g), lambda: nlp.objective_and_rows(p, x))
    viol = jnp.max(jnp.where(p.row_mask, -g, 0.0), initial=0.0)
    return Solution(x=x, f=f, g=g, mult_g=jnp.where(p.row_mask, p.row_scale * st.y, 0.0), mult_lower=st.zl,
                    mult_upper=st.zu, status=st.status, iterations=st.it, max_violation=jnp.maximum(viol, 0.0))


def solve_from(p, start: Start, cfg: IpmConfig = IpmConfig()) -> Solution:
    """Solve a program from a Start (pure; `jax.vmap(solve_from, (0, 0, None))` over stacked
    programs of one layout and their stacked starts)."""
    return solution(p, solve_state(p, start, cfg))


def solve(p, x0, cfg: IpmConfig = IpmConfig(), mu_init=None, z0=None) -> Solution:
    """Solve a program from x0 (and row multipliers z0), μ_0 = mu_init or cfg's (pure; jit and vmap
    apply: `jax.vmap(solve, (0, 0))` over stacked programs of one layout and their starts)."""
    return solve_from(p, make_start(p, x0, cfg, mu_init, z0), cfg)


solve_jit = jax.jit(solve, static_argnames=("cfg",))


def _init_batch(programs, starts, cfg: IpmConfig) -> IpmState:
    return jax.vmap(lambda p, s: init_state(relaxed(p, cfg.bound_relax_factor), s, cfg))(programs, starts)


def _advance_batch(programs, states, limits, cfg: IpmConfig, width: int | None) -> IpmState:
    B = limits.shape[0]
    w = B if width is None else min(width, B)
    if w == B and B > 1:
        return jax.vmap(lambda p, st, limit: _run(p, st, limit, cfg))(programs, states, limits)
    # lanes one after another (w = 1: unbatched, so that a stopping iteration skips its step under
    # lax.cond and each lane's loops run their own trip counts), or w at a time vmapped
    return jax.lax.map(lambda a: _run(*a, cfg), (programs, states, limits), batch_size=None if w == 1 else w)


def _finish_batch(programs, states) -> Solution:
    return jax.vmap(solution)(programs, _finished(states))


def _run_from(p, start: Start, limit, cfg: IpmConfig) -> IpmState:
    """`init_state` and `_run` of one unbatched lane in one loop: its first pass initializes, the
    others iterate, each from the pass's own nlp.first_order (traced once; a lax.cond picks the
    pass, which under vmap would compute both: for lanes one after another)."""
    q = relaxed(p, cfg.bound_relax_factor)
    x = _pushed_start(q, start)
    n, m = x.shape[0], q.layout.m
    shapes = (jax.ShapeDtypeStruct((), x.dtype), jax.ShapeDtypeStruct((n,), x.dtype),
              jax.ShapeDtypeStruct((m,), x.dtype), jax.ShapeDtypeStruct((m, n), x.dtype))
    blank = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype),
                                   jax.eval_shape(lambda fo: _init_at(q, start, x, fo, cfg), shapes))

    def body(c):
        st, first = c
        fo = nlp.first_order(q, st.x)
        return jax.lax.cond(first, lambda: _init_at(q, start, st.x, fo, cfg), lambda: _iteration(q, st, cfg, fo)), False

    st, _ = jax.lax.while_loop(lambda c: c[1] | _going(c[0], limit), body,
                               (dataclasses.replace(blank, x=x), True))
    return st


def _solve_batch(programs, starts, limits, cfg: IpmConfig) -> Solution:
    """Lanes one after another (unbatched), each from its Start to its end or `limits` iterations:
    init, iterations and Solution in one call (vector width 1)."""
    def one(a):
        p, start, limit = a
        return solution(p, _finished(_run_from(p, start, limit, cfg)))

    return jax.lax.map(one, (programs, starts, limits))


@functools.cache
def _init_program(cfg: IpmConfig) -> Exported:
    """The compiled initial-state step for cfg (exported.Exported: loaded by later processes)."""
    return Exported("ipm-init", functools.partial(_init_batch, cfg=cfg), repr(cfg))


@functools.cache
def _advance_program(cfg: IpmConfig, width: int | None) -> Exported:
    """The compiled iteration step for cfg and a vector width (exported.Exported)."""
    return Exported("ipm-advance", functools.partial(_advance_batch, cfg=cfg, width=width), f"{cfg!r}|width={width}")


_FINISH = Exported("ipm-finish", _finish_batch)


@functools.cache
def _solve_program(cfg: IpmConfig) -> Exported:
    """The compiled whole solve of lanes one after another for cfg (exported.Exported)."""
    return Exported("ipm-solve", functools.partial(_solve_batch, cfg=cfg), repr(cfg))


def init_batch(programs, starts, cfg: IpmConfig) -> IpmState:
    """The initial states of stacked programs (of one layout) from stacked Starts."""
    return _init_program(cfg)(programs, starts)


def advance_batch(programs, states, limits, cfg: IpmConfig, width: int | None = None) -> IpmState:
    """Stacked states iterated until each lane stops or reaches its iteration count `limits` (B,);
    `width` lanes vectorized together (vector_lanes)."""
    return _advance_program(cfg, width)(programs, states, limits)


def finish_batch(programs, states) -> Solution:
    """The Solutions of stacked final states (lanes still running: the iteration limit)."""
    return _FINISH(programs, states)


def solve_batch(programs, starts, limits, cfg: IpmConfig) -> Solution:
    """The Solutions of stacked programs from stacked Starts, each lane solved alone (one after
    another) to its end or its iteration count `limits` (B,), in one compiled call."""
    return _solve_program(cfg)(programs, starts, limits)


TRACED = ("mu_init", "bound_push", "bound_frac", "mult_push", "start_with_resto")
"""IpmConfig fields that a Start carries as values (they never make another compilation)."""


@functools.lru_cache(maxsize=64)
def _options(cfg: IpmConfig) -> dict:
    """dataclasses.asdict(cfg), once per configuration (a SolveStats' options; copy before changing)."""
    return dataclasses.asdict(cfg)


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


def _check_count(what: str, v, also: str = "") -> int:
    """v as an int, or a ValueError naming `what` when v is not an integer >= 1 (`also`: what else
    the field takes, for the message)."""
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
        raise ValueError(f"{what} = {v!r}: expected an integer >= 1{also}")
    return int(v)


def segment_limit(it: int, segment: int, first: int = 2) -> int:
    """The iteration count the running lanes (all at `it`) advance to in their next compiled call:
    the count doubles (`first` at the start) and grows by at most `segment`. Under vmap a lane that
    stopped inside a call computes until the call ends, so short calls first waste little where most
    lanes stop after a few iterations (P#b from the least-distance start: 2–3)."""
    return it + min(segment, max(first, it))


def solve_lanes(programs, starts, cfg: IpmConfig, segment: int = 40, width: int | None = None) -> Solution:
    """Solve programs of one layout from their Starts, stacked (numpy, host), `width` lanes
    vectorized together (None: all; see vector_lanes). Vectorized lanes are compacted: the running
    lanes (padded to `nlp.lanes_bucket`) advance per compiled call to `segment_limit` (2, 4, 8, …
    iterations, then `segment` more per call), then the lanes that stopped leave the batch (which
    shrinks to the bucket of the lanes still running), so a lane that takes many iterations (or runs
    to max_iter) does not keep the finished ones computing under vmap; with width 1 every lane is
    initialized, runs to its end and is finished in one compiled call (`solve_batch`; padding lanes
    take no iteration). Returns the stacked Solutions (numpy);
    every lane's result is the one of `solve_from` (up to the batched arithmetic's roundoff)."""
    _check_count("solve_lanes segment", segment)
    if width is not None:
        _check_count("solve_lanes width", width, " or None (every lane vectorized)")
    L = len(programs)
    P = nlp.host_stack(programs)
    lanes = onp.arange(L)
    pad = nlp.padded(lanes)
    st0 = nlp.host_stack(starts)
    P_pad, S_pad = (P, st0) if len(pad) == L else (_take(P, pad), _take(st0, pad))  # padded only where needed
    if width == 1:  # every lane to its end in one call; the padding lanes take no iteration
        limits = onp.where(onp.arange(len(pad)) < L, cfg.max_iter, 0).astype(onp.int64)
        return jax.tree_util.tree_map(lambda a: onp.asarray(a)[:L], solve_batch(P_pad, S_pad, limits, cfg))
    states = init_batch(P_pad, S_pad, cfg)
    states = jax.tree_util.tree_map(lambda a: onp.array(onp.asarray(a)[:L]), states)  # sliced on the host
    running = lanes[states.status == RUNNING]  # the others stopped at their start (init_state's test)
    while len(running):
        sel = nlp.padded(running)
        S = _take(states, sel)
        k = len(running)
        limits = onp.full_like(S.it, min(segment_limit(int(S.it.max()), segment), cfg.max_iter))
        limits[k:] = S.it[k:]  # the padding lanes: no iteration (where lanes are not vectorized)
        S = jax.tree_util.tree_map(onp.asarray, advance_batch(_take(P, sel), S, limits, cfg, width))
        for a, b in zip(jax.tree_util.tree_leaves(states), jax.tree_util.tree_leaves(S)):
            a[running] = b[:k]
        keep = _going(S, cfg.max_iter)[:k]
        running = running[keep]
    return jax.tree_util.tree_map(onp.asarray, finish_batch(P, states))


class IpmSolver:
    """The interior-point method behind the solver interface of `strategies` (as ipopt.IpoptSolver):
    `solve(program, x0, start=None, warm=None) -> (Solution, SolveStats)` and the batched
    `solve_many([(program, x0, start, warm), ...])`, which stacks the jobs of each layout and solves
    them together (`solve_lanes`: at most `max_lanes` at once, `vector_lanes` of them vectorized
    together, at most `segment` more iterations per compiled call where they are). `warm` and
    `options` may set the IpmConfig fields that IPOPT's options of
    the same name mean (mu_init, bound_push, bound_frac, tol, acceptable_tol, acceptable_iter,
    max_iter, start_with_resto); others are ignored. A
    primal–dual start (a Solution) starts from its x and row multipliers with
    `primal_dual_options`."""

    exact_hessian = True
    warm_options = {"mu_init": 1e-3, "bound_push": 1e-6, "bound_frac": 1e-6}
    local_options = {"mu_init": 1e-6, "bound_push": 1e-6, "bound_frac": 1e-6}
    """A start from x0 whose nearest minimum is wanted (a P#b's θ_0 where the least-distance steps give
    no start): μ_0 = 1e-6. The 64 first-set P1b of benchmarks/throughput.py from θ_0 (every row
    carried; AMD EPYC, session 38): μ_0 1e-3 (the warm options) 3955 iterations, 2 failures; 1e-4
    2738, 0; 1e-5 2744, 1; 1e-6 2117, 0. On the 53 whose steps settle, 1e-6 ends at the steps' own
    minimum on 42, a lower one on 11, never higher (1e-3: 11, 31 lower, 11 higher); on the 11 that do
    not settle 726 iterations against 1552, none failing against 2."""
    infeasible_options = {"start_with_resto": True}
    """Merged over a lane's options where the least-distance steps give it no start (the linearized
    rows inconsistent at x0): the IPM begins in restoration (IpmConfig.start_with_resto). The 256
    cases of benchmarks/throughput.py through the JAX sweep backend: see the README ("Session 41")."""
    retry_options = ({"mu_init": 1e-1}, {"mu_init": 1e-1, "bound_push": 1e-2, "bound_frac": 1e-2})
    screen = None
    """The planner's row screening threshold with `screen="auto"` (its default): none, every row
    carried. The IPM computes a program's masked rows anyway (a group is restricted to the rows passed
    only below nlp.RESTRICT_FRACTION of them, which the planner's screen never is on Task 2's P#b), so
    screening saves it no work, and each further screening round is another solve with its own
    least-distance steps. The 64 perturbed cases of benchmarks/throughput.py through the JAX sweep
    backend (AMD EPYC, session 39, alternated in one process, medians of 2 warm runs): 36.75 s per run
    with the screen 10, 28.33 s without; the same 44 solved, P1b iterations 1831 → 1532, P1a1 and P1a2
    objectives the same on all 64, P1b's on 61 (one 1.0 % lower, two 0.35 % and 1.3 % higher)."""
    primal_dual_options = {"mu_init": 1e-9, "bound_push": 1e-9, "bound_frac": 1e-9, "mult_push": 1e-6}
    """A start from a primal–dual estimate (the least-distance steps): μ_0 and the pushes below tol/10,
    so that a start at a KKT point can pass the first test. Task 2's P1b at t_b 0.3, 0.5, 0.7 took
    30, 29, 20 iterations in all with 1e-8 and 24, 24, 19 with 1e-9, the same optima; 14 perturbed
    P1b from their least-distance starts 1–9 (10 of them 1) where 1e-8 took 2–10 (2026-12-17, with
    the bounds' multipliers centred; with the steps' bound multipliers Task 2's P#b take 0)."""

    config_default = IpmConfig(hessian_rows=256, resto_exact_hessian=True)
    """The planner's IPM: the Lagrangian's Hessian over the 256 rows of largest |y| (IpmConfig.hessian_rows;
    exact for every P#a, whose rows are not a subset group), exact in restoration
    (IpmConfig.resto_exact_hessian; measured on the CPU, where lanes run one after another and
    compute only the branch taken). That choice, on the 27 P1b solves of benchmarks/throughput.py's
    256 cases through the JAX sweep backend that took 60 or more iterations or failed (their programs,
    starts and options taken from the sweep; AMD EPYC, session 42, warm, in one process): 4190 →
    3395 iterations, 6 → 4 failing, 47.6 → 39.2 s (the exact Hessian everywhere: 3342, 4, 48.8 s); the
    256 cases through the JAX sweep backend: README, "Session 42". The top rows' Hessian (in both
    phases then), measured on the AMD EPYC, 2026-12-17 (README, "The top-rows Hessian"): Task 2's
    plan the same objectives, P2b 132 → 104 iterations (its solves 2.5–2.9 s → 2.3–2.6 s in all); 16
    perturbed cases of its movement 1, the same objectives,
    the batches' P1b solves 12.7 s → 7.5–8.2 s. With every row carried (no screening) P2b takes more
    iterations (78 → 104, from x0 127 → 204): an `IpmConfig()` is the exact Hessian."""

    def __init__(self, config: IpmConfig | None = None, options=None, max_lanes: int = 256, segment: int = 40,
                 vector_lanes="auto"):
        self.config = type(self).config_default if config is None else config
        """The IpmConfig of its runs (None: config_default, read when the solver is made)."""
        self.options = dict(options or {})
        self.max_lanes = _check_count("IpmSolver max_lanes", max_lanes)
        self.segment = _check_count("IpmSolver segment", segment)
        if isinstance(vector_lanes, str) and vector_lanes == "auto":
            vector_lanes = nlp.default_vector_lanes()
        self.vector_lanes = None if vector_lanes is None else _check_count(
            "IpmSolver vector_lanes", vector_lanes, ", None (every lane of a batch vectorized) or 'auto'")
        """Lanes vectorized together in a compiled call (None: all of them, one vmapped program; 1: one
        lane after another; nlp.default_vector_lanes())."""

    def run_config(self, extra=None) -> IpmConfig:
        names = {f.name for f in dataclasses.fields(IpmConfig)}
        chosen = {k: v for k, v in {**(extra or {}), **self.options}.items() if k in names}
        return dataclasses.replace(self.config, **chosen)

    def _start(self, program, x0, start, warm):
        """(static cfg, Start) of one job: the traced fields (TRACED) in the Start, defaults in cfg."""
        if start is not None:
            cfg = self.run_config(self.primal_dual_options)
            st = make_start(program, start.x, cfg, None, start.mult_g, start.mult_lower, start.mult_upper)
        else:
            cfg = self.run_config(warm)
            st = make_start(program, x0, cfg)
        return dataclasses.replace(cfg, **{k: getattr(self.config, k) for k in TRACED}), st, cfg

    def solve(self, program, x0, start=None, warm=None):
        return self.solve_many([(program, x0, start, warm)])[0]

    def solve_many(self, jobs):
        """[(program, x0, start, warm), ...] -> [(Solution, SolveStats), ...] in order: jobs of one
        layout and static options are solved together, `max_lanes` at a time (`solve_lanes`); each
        lane's solve_time is its share of the wall time without compilation (JAX's compile events),
        which goes to the first lane."""
        from .solution import SolveStats, status_name

        from ._config import compile_seconds

        prepared = [self._start(p, x, s, w) for p, x, s, w in jobs]
        groups = {}
        for i, ((p, _, _, _), (cfg, _, _)) in enumerate(zip(jobs, prepared)):
            groups.setdefault((nlp.shape_key(p), cfg), []).append(i)  # the layout and every leaf's shape
        out = [None] * len(jobs)
        for (_, cfg), idx in groups.items():
            for a in range(0, len(idx), self.max_lanes):
                chunk = idx[a:a + self.max_lanes]
                t0, c0 = time.perf_counter(), compile_seconds()
                sols = solve_lanes([jobs[i][0] for i in chunk], [prepared[i][1] for i in chunk], cfg, self.segment,
                                   self.vector_lanes)
                compile_time = compile_seconds() - c0
                share = max(0.0, time.perf_counter() - t0 - compile_time) / len(chunk)
                for k, i in enumerate(chunk):
                    sol = jax.tree_util.tree_map(lambda v: v[k], sols)
                    sol = dataclasses.replace(sol, f=float(sol.f), status=int(sol.status),
                                              iterations=int(sol.iterations), max_violation=float(sol.max_violation))
                    out[i] = (sol, SolveStats(message=status_name(sol.status), solve_time=share, eval_time=share,
                                              compile_time=compile_time if k == 0 else 0.0,
                                              rows_passed=int(onp.asarray(jobs[i][0].row_mask).sum()),
                                              options=dict(_options(prepared[i][2]))))
        return out
