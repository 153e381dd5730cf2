"""A primal–dual start for least-distance programs, min Σ w (x − x̄)² s.t. g(x) ≥ 0, lo ≤ x ≤ hi.

Sequential linearization (SQP): at x_k solve the least-distance QP
  min Σ w (x − x̄)²  s.t.  g(x_k) + J(x_k)(x − x_k) ≥ 0,  lo ≤ x ≤ hi
exactly, by Lawson & Hanson's LDP reduction to non-negative least squares (their NNLS active-set
method, here in JAX with a passive set of fixed capacity), which also gives the QP's multipliers;
from the second step on the NNLS starts on the previous step's active set. The LDP's matrix is never
formed (`LdpMatrix`: its columns and products through the rows' Jacobian). The QP's quadratic term
is the objective's (Gauss–Newton) until a step keeps its active set; from then on a damped BFGS
model of the Lagrangian's curvature (the rows' included), which the objective alone leaves out and
which made the Gauss–Newton steps converge only linearly (`LdpConfig.quasi_newton`). Near a solution whose
rows are nearly linear (P#b: θ_b close to θ_0) a few steps land next to the optimum with its active
set and multipliers, from which an interior-point solver needs few iterations. Where the first
linearization is inconsistent (no x meets the linearized rows and bounds, e.g. rows violated where
x has little effect on them), elastic steps come first: the same QP with every violated row relaxed
by an elastic e ≥ 0 priced ρ Σ e² and the step kept within a box of half-width Δ (a trust region),
so it is always feasible and mostly reduces the violation; the least-distance steps begin at the
first point where the linearized QP is consistent and its step stays within Δ (a longer one leaps
across the rows' curvature: an elastic step is taken instead), and their point is a start only
where they settle.

Pure JAX: `steps` runs the whole sequence (linearizations, QPs, stopping rules) in one
`lax.while_loop`, `program_steps_lanes` does it for stacked programs in one compiled call. Knows
nothing about robots.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as onp
from jax.scipy.linalg import solve_triangular

from . import nlp
from ._pytree import pytree_dataclass
from .exported import Exported

MAX_STEPS = 20
GROWTH = 2.0
"""The steps stop after MAX_STEPS, or when a Gauss–Newton step would move x more than GROWTH times as
far as the step before it (the linearization is not contracting; that step is not taken; a
quasi-Newton step is not held to it). Until 2026-12-17
they stopped at any growth and after 10: Task 2's P1b moves 7.8e-3 and then 1.3e-2 rad before it
converges quadratically, and two of its refinements stopped one step in, 9–11 IPM iterations (about
0.2 s each) from the optimum; its P2b refined once (the arms' rows nearly tangent) converges in 19.
On 96 P1b solves of 16 perturbed Task 2 cases (`benchmarks/throughput.py`'s first 16): IPM
iterations 438 → 306 (0 iterations on 79 against 63), steps 570 → 754, every status 0, the same
optima (within 1.7e-6 relative) except two (0.02054 → 0.01140, 0.006706 → 0.007929)."""

MAX_ELASTIC = 20
ELASTIC_RADIUS = 0.02
ELASTIC_RHO = 1e4
SETTLED = 1e-6
"""Elastic steps: at most MAX_ELASTIC, the first within ±ELASTIC_RADIUS of the point (x's units: 0.02
rad for joint angles), ELASTIC_RHO the price of the squared scaled violation; the least-distance
steps after them give a start where their last move is under SETTLED·(1 + max|x|). Chosen on Task
2's P2b (first sample set: 12 elastic steps to IPOPT's minimum) and the perturbed cases of
benchmarks/throughput.py (README, "The planner")."""

RADIUS_GROWTH = 2.0
MAX_RADIUS = 0.16
"""The elastic steps' radius Δ as a trust region's: after a step whose elastic objective φ (the QP's
objective at the linearization's own rows, φ(x) = Σ w (x − x̄)² + ρ Σ min(0, c g)²) fell by more than
3/4 of what its QP predicted, Δ ← min(RADIUS_GROWTH·Δ, MAX_RADIUS); by less than 1/4, Δ ←
max(Δ / RADIUS_GROWTH, ELASTIC_RADIUS); the least-distance steps begin where one stays within the
Δ of then. Session 29: Task 2's P2b (first sample set) 12 → 5 elastic steps and 6 → 8 least-distance
steps to the same point (x within 4e-10); on the first-set P1b of 32 perturbed cases 2 more of 32
lanes start (README, "The planner")."""

STALL_WINDOW = 3
STALL_FRACTION = 0.05
STALL_FLOOR = 1e-3
STALL_FROM = 6
"""The elastic steps stop (no start, as after MAX_ELASTIC) where, from the STALL_FROM-th elastic step
on, the violation v = ρ Σ min(0, c g)² of the point fell by less than STALL_FRACTION over the last
STALL_WINDOW elastic steps while still above STALL_FLOOR times its value at the first: a lane whose
linearization does not become consistent reaches such a plateau (a point of least violation within
the radius). The first steps are left out: at the first radius a step may raise φ (Task 2's P2b at
its first sample set, every row carried: 5 steps at ELASTIC_RADIUS, v 3.45e8 → 3.49e8 → 3.41e8,
then the radius grows and a start follows after 13). Chosen on the 94 first-set and
first-refinement P1b lanes with elastic steps of benchmarks/throughput.py's 256 cases and that P2b
(AMD EPYC, sessions 42–43): the 52 that never start took 1035 elastic steps, of which the rule
leaves out 419; no lane that starts is stopped (over their windows from step 6 on v fell to at most
0.76 of its value; from step 5 on the P2b's to 0.93, so 6). Windows 2 and 4, fractions 0.1,
floors to 1e-2, the test only at the largest radius tried: a window of 2 stops lanes that start
unless the test waits for the largest radius, which leaves out 270 steps; 4 leaves out 330."""

ELASTIC_SLOTS = 32
"""Relaxed rows an elastic QP's active set may hold beyond the n + 1 of a least-distance QP (its
NNLS passive set has n + 1 + ELASTIC_SLOTS places; Task 2's P2b needs at most 20 in all, n = 14)."""

INCONSISTENT = 1e-12
"""The LDP's rows are inconsistent where the NNLS residual's last entry is below this (Lawson & Hanson)."""


@dataclasses.dataclass(frozen=True)
class LdpConfig:
    """Options of the steps (static: part of the compiled loop)."""

    max_steps: int = MAX_STEPS
    tol: float = 1e-8
    """The steps stop when one moves x by less than tol·(1 + max|x|). 1e-9 until session 28: 1e-8
    takes Task 2's plan 115 → 105 steps with every P#b still solved in 0 IPM iterations, both tasks'
    objectives on both solvers the same to 10 digits, and 16 perturbed Task 2 movement-1 cases the
    same IPM iterations and objectives (12 digits)."""
    max_elastic: int = MAX_ELASTIC
    radius: float = ELASTIC_RADIUS
    radius_growth: float = RADIUS_GROWTH
    """1: every elastic step within `radius` (before session 29)."""
    max_radius: float = MAX_RADIUS
    """The largest radius the elastic steps grow to (one below `radius` counts as `radius`)."""
    rho: float = ELASTIC_RHO
    growth: float = GROWTH
    settled: float = SETTLED
    elastic_slots: int = ELASTIC_SLOTS
    stall_window: int = STALL_WINDOW
    """The stall test's window (STALL_WINDOW); 0: no stall test, the elastic steps run to max_elastic
    (the default of session 42, where the test had no stall_from)."""
    stall_fraction: float = STALL_FRACTION
    stall_floor: float = STALL_FLOOR
    stall_from: int = STALL_FROM
    """The elastic step from which the stall test applies (at least stall_window)."""
    quasi_newton: bool = True
    """The least-distance QPs model the Lagrangian's curvature by damped BFGS (`steps`), not by the
    objective's alone (Gauss–Newton)."""

    def __post_init__(self):
        if isinstance(self.stall_window, bool) or not isinstance(self.stall_window, int) or self.stall_window < 0:
            raise ValueError(f"LdpConfig.stall_window = {self.stall_window!r}: expected an integer >= 0 "
                             "(0: no stall test)")
        if not 0.0 < self.stall_fraction < 1.0:
            raise ValueError(f"LdpConfig.stall_fraction = {self.stall_fraction!r}: expected a number in (0, 1)")
        if not self.stall_floor >= 0.0:
            raise ValueError(f"LdpConfig.stall_floor = {self.stall_floor!r}: expected a number >= 0")
        if isinstance(self.stall_from, bool) or not isinstance(self.stall_from, int) or self.stall_from < 0:
            raise ValueError(f"LdpConfig.stall_from = {self.stall_from!r}: expected an integer >= 0")


# --------------------------------------------------------------------------- NNLS (Lawson & Hanson)


@pytree_dataclass
class LdpMatrix:
    """E = [Gᵀ; hᵀ] (n + 1, M) of a step's LDP, G = A S, h = b − A x_c, where the rows A x' ≥ b are
    c (g + J (x' − x)) ≥ 0, x' ≥ lo, −x' ≥ −hi (M = m + 2n; a row off `free` is 0 ≥ 0). Neither E
    nor A is formed: columns and products are taken through J (m, n) (a step's rows are thousands,
    its passive set at most a few tens)."""

    J: jnp.ndarray
    scale: jnp.ndarray
    """(m,) c: the rows' scale."""
    free: jnp.ndarray
    """(M,) bool: the rows that count (the finite bounds among the last 2n)."""
    b: jnp.ndarray
    """(M,), 0 off `free`."""
    S: jnp.ndarray
    center: jnp.ndarray

    @property
    def shape(self):
        return self.J.shape[1] + 1, self.b.shape[0]

    def rows(self, idx):
        """A[idx] ((K, n))."""
        m, n = self.J.shape
        e = (idx[:, None] - m) % n == jnp.arange(n)[None, :]
        Ai = jnp.where((idx < m + n)[:, None], 1.0, -1.0) * e
        if m:  # (no rows: bounds alone)
            j = jnp.clip(idx, 0, m - 1)
            Ai = jnp.where((idx < m)[:, None], self.scale[j][:, None] * self.J[j], Ai)
        return jnp.where(self.free[idx][:, None], Ai, 0.0)

    def matvec(self, u):
        """A u ((M,))."""
        return jnp.where(self.free, jnp.concatenate([self.scale * (self.J @ u), u, -u]), 0.0)

    def cols(self, idx):
        """E[:, idx] ((n + 1, K))."""
        Ai = self.rows(idx)
        return jnp.concatenate([(Ai @ self.S).T, (self.b[idx] - Ai @ self.center)[None, :]])

    def rmatvec(self, v):
        """Eᵀ v ((M,)) = A (S v_{:n} − x_c v_n) + b v_n."""
        n = self.S.shape[0]
        return self.matvec(self.S @ v[:n] - self.center * v[n]) + self.b * v[n]

    def bound(self):
        """An upper bound on max|E| (|a_i S_j| ≤ ‖a_i‖ ‖S_j‖), E not formed."""
        m = self.J.shape[0]
        norms = jnp.abs(self.scale) * jnp.sqrt(jnp.sum(self.J * self.J, axis=1))
        a = jnp.maximum(jnp.max(jnp.where(self.free[:m], norms, 0.0), initial=0.0),
                        jnp.any(self.free[m:]).astype(norms.dtype))
        cols = jnp.sqrt(jnp.max(jnp.sum(self.S * self.S, axis=0)))
        return jnp.maximum(a * cols, jnp.max(jnp.abs(self.b - self.matvec(self.center))))


def _passive_lsq(E, f, d, idx, valid):
    """min ‖E_P z − f‖² + Σ_P d z² over the passive slots (idx (K,), valid (K,)); 0 on empty slots.
    By the R of a QR of [E_P f; diag(√d) 0] (empty slots: a unit row, so z = 0 there): its last
    column is Qᵀ[f; 0], so Q is never formed (LAPACK's orgqr left out: 38 → 22 µs a solve at K = 47)."""
    K = idx.shape[0]
    A = E.cols(idx) * valid[None, :]
    reg = jnp.where(valid, jnp.sqrt(d[idx]), 1.0)
    top = jnp.concatenate([A, f[:, None]], axis=1)
    bottom = jnp.concatenate([jnp.diag(reg), jnp.zeros((K, 1), A.dtype)], axis=1)
    r = jnp.linalg.qr(jnp.concatenate([top, bottom], axis=0), mode="r")
    z = solve_triangular(r[:K, :K], r[:K, K])
    return jnp.where(valid, z, 0.0)


@pytree_dataclass
class Nnls:
    """An NNLS solution: u on the passive slots idx (K,) where valid; converged (optimal within its
    capacity, finite); warm: the given passive set was the solution's (no slot changed)."""

    idx: jnp.ndarray
    valid: jnp.ndarray
    u: jnp.ndarray
    converged: jnp.ndarray
    warm: jnp.ndarray


def nnls(E: LdpMatrix, f, d, idx0, valid0) -> Nnls:
    """Lawson & Hanson's active-set method for min ‖E u − f‖² + Σ d u² s.t. u ≥ 0, u_j = 0 off
    E.free: E (k, M) an LdpMatrix, f (k,), d (M,) ≥ 0 (0: a plain column). The passive set holds at
    most K = len(idx0) columns; it starts on the slots idx0 where valid0 (a guess, taken where its
    least-squares solution is positive, else the method starts from u = 0)."""
    k, M = E.shape
    K = idx0.shape[0]
    tol = 10.0 * jnp.finfo(f.dtype).eps * max(k, M) * jnp.maximum(1.0, E.bound())
    z0 = _passive_lsq(E, f, d, idx0, valid0)
    warm = jnp.any(valid0) & jnp.all(jnp.where(valid0, z0 > 0.0, True))
    valid = valid0 & warm
    u = jnp.where(valid, z0, 0.0)
    idx = jnp.where(valid, idx0, 0)

    def dual(idx, valid, u):  # −∇ of ½‖E u − f‖² + ½ Σ d u², on the free columns outside the passive set
        w = E.rmatvec(f - E.cols(idx) @ (u * valid))
        inside = jnp.zeros(M, bool).at[idx].max(valid)
        return jnp.where(E.free & ~inside, w, -jnp.inf)

    def inner(c):  # back onto u ≥ 0: move towards z until a passive u reaches 0, drop it
        idx, valid, u, z, it = c
        bad = valid & (z <= 0.0)
        ratio = jnp.where(bad, u / jnp.maximum(u - z, jnp.finfo(u.dtype).tiny), jnp.inf)
        j = jnp.argmin(ratio)
        alpha = jnp.clip(ratio[j], 0.0, 1.0)
        u = u + alpha * (z - u)
        drop = valid & ((u <= 0.0) | (jnp.arange(K) == j))
        valid = valid & ~drop
        u = jnp.where(valid, u, 0.0)
        return idx, valid, u, _passive_lsq(E, f, d, idx, valid), it + 1

    def outer(c):
        idx, valid, u, it, done, ok, changed, excluded = c
        w = jnp.where(excluded, -jnp.inf, dual(idx, valid, u))
        t = jnp.argmax(w)
        optimal = w[t] <= tol
        full = jnp.all(valid)
        slot = jnp.argmin(valid)
        idx_n = idx.at[slot].set(t)
        valid_n = valid.at[slot].set(True)
        u_n = u.at[slot].set(0.0)
        z = _passive_lsq(E, f, d, idx_n, valid_n)
        idx_n, valid_n, u_n, z, _ = jax.lax.while_loop(
            lambda c: jnp.any(c[1] & (c[3] <= 0.0)) & (c[4] < K), inner, (idx_n, valid_n, u_n, z, 0))
        # the column just added dropped at once (its w was roundoff): never try it again
        stuck = ~valid_n[slot] | (idx_n[slot] != t)
        step = ~(optimal | full)
        return (jnp.where(step, idx_n, idx), jnp.where(step, valid_n, valid),
                jnp.where(step, jnp.where(valid_n, z, 0.0), u), it + 1, ~step, optimal, changed | step,
                excluded.at[t].set(excluded[t] | (step & stuck)))

    idx, valid, u, it, done, ok, changed, _ = jax.lax.while_loop(
        lambda c: ~c[4] & (c[3] < 3 * K + 10), outer,
        (idx, valid, u, 0, False, False, ~warm, jnp.zeros(M, bool)))
    return Nnls(idx=idx, valid=valid, u=u, converged=ok & jnp.all(jnp.isfinite(u) & (u >= 0.0)), warm=~changed)


# --------------------------------------------------------------------------- one QP


@pytree_dataclass
class LdpStep:
    """Solution of one linearized least-distance QP (of the rows g + J dx ≥ 0 and the bounds)."""

    x: jnp.ndarray
    mult_g: jnp.ndarray
    """(m,) ≥ 0: multipliers of the rows g + J dx ≥ 0 for the objective Σ w (x − x̄)²."""
    mult_lo: jnp.ndarray
    mult_hi: jnp.ndarray
    ok: jnp.ndarray
    """The QP was solved (false: its rows are inconsistent, or the NNLS found no solution)."""
    idx: jnp.ndarray
    valid: jnp.ndarray
    """Its active set: NNLS passive slots (indices into [rows, lower bounds, upper bounds])."""
    warm: jnp.ndarray
    """Solved on the given active set (no slot changed)."""


def ldp_step(g, J, x, w, xbar, lo, hi, row_scale=None, row_ok=None, warm=None, relax=None, metric=None) -> LdpStep:
    """The linearized least-distance QP at x (see the module docstring). g (m,), J (m, n), x, w > 0,
    x̄, lo, hi (n,; ±inf: no bound); row_scale (m,) > 0 rescales the rows for conditioning (the
    solution and its multipliers are those of the unscaled rows); row_ok (m,) bool: the rows that
    count (default all); warm: (idx, valid) of a previous step's active set, tried first (its
    capacity K; default n + 1); relax (m,) ≥ 0: a row with relax > 0 is elastic, its violation
    priced 1/relax per squared scaled unit (an elastic QP); metric (n, n) symmetric positive
    definite M: the QP's model f(x) + ∇f(x)·d + dᵀ M d of the objective, d = x' − x (a quasi-Newton
    model of the Lagrangian's curvature; None: M = diag(w), the objective itself)."""
    g, J, x, w = jnp.asarray(g), jnp.asarray(J), jnp.asarray(x), jnp.asarray(w)
    xbar, lo, hi = jnp.asarray(xbar), jnp.asarray(lo), jnp.asarray(hi)
    m, n = J.shape
    c = jnp.ones(m) if row_scale is None else jnp.asarray(row_scale)
    has_lo, has_hi = jnp.isfinite(lo), jnp.isfinite(hi)
    free = jnp.concatenate([jnp.ones(m, bool) if row_ok is None else jnp.asarray(row_ok, bool), has_lo, has_hi])
    eye = jnp.eye(n)
    # rows A x' >= b: c(g + J(x' − x)) >= 0, x' >= lo, −x' >= −hi (only the finite bounds are free)
    b = jnp.where(free, jnp.concatenate([c * (J @ x - g), lo, -hi]), 0.0)  # an infinite bound's row: 0 ≥ 0
    # x' = x_c + S y: min ‖y‖² s.t. G y >= h (G = A S, h = b − A x_c); its dual: NNLS of E = [Gᵀ; hᵀ], f = e_n
    if metric is None:  # the objective's model: S = diag(1/√w), x_c = x̄
        S, center = jnp.diag(1.0 / jnp.sqrt(w)), xbar
    else:  # M = L Lᵀ: the model is (x' − x_c)ᵀ M (x' − x_c) + const, x_c = x − M⁻¹ w (x − x̄), S = L⁻ᵀ
        S = solve_triangular(jnp.linalg.cholesky(metric), eye, lower=True).T
        center = x - S @ (S.T @ (w * (x - xbar)))
    x_of = lambda y: center + S @ y  # noqa: E731
    E = LdpMatrix(J=J, scale=c, free=free, b=b, S=S, center=center)
    f = jnp.zeros(n + 1).at[n].set(1.0)
    d = jnp.zeros(m + 2 * n) if relax is None else jnp.concatenate([jnp.asarray(relax), jnp.zeros(2 * n)])
    idx0, valid0 = (jnp.zeros(n + 1, int), jnp.zeros(n + 1, bool)) if warm is None else warm
    sol = nnls(E, f, d, idx0, valid0)
    r = E.cols(sol.idx) @ (sol.u * sol.valid) - f
    gap = -r[n]
    ok = sol.converged & (gap >= INCONSISTENT) & jnp.all(jnp.isfinite(r))
    gap = jnp.where(ok, gap, 1.0)
    y = r[:n] / gap  # Lawson & Hanson: y = −r[:n] / r[n]
    # multipliers for the model ‖y‖² (Σ w (x − x̄)² without a metric; LDP's own are for ½‖y‖²)
    mu = jnp.zeros(m + 2 * n).at[sol.idx].add(jnp.where(sol.valid, 2.0 * sol.u / gap, 0.0))
    mu = jnp.where(ok, mu, 0.0)
    return LdpStep(x=x_of(y), mult_g=c * mu[:m], mult_lo=mu[m:m + n], mult_hi=mu[m + n:], ok=ok,
                   idx=sol.idx, valid=sol.valid & ok, warm=sol.warm & ok)


def relaxed_rows(g, row_ok):
    """(m,) bool: the rows an elastic QP relaxes, those that count (row_ok) and are violated (g < 0)."""
    return row_ok & (g < 0.0)


def elastic_step(g, J, x, w, xbar, lo, hi, row_scale=None, row_ok=None, radius: float = ELASTIC_RADIUS,
                 rho: float = ELASTIC_RHO, warm=None, slots: int = ELASTIC_SLOTS) -> LdpStep:
    """The elastic QP at x: min Σ w (x' − x̄)² + ρ Σ_v e_v² s.t. c(g + J(x' − x)) + e ≥ 0 (e only on
    the violated rows v, g_v < 0; c = row_scale, so ρ prices the scaled violation), lo ≤ x' ≤ hi,
    |x' − x| ≤ radius, for x within [lo, hi]. Always feasible there (x' = x, e = −c g_v); its
    multipliers are the relaxed QP's. Solved as `ldp_step` with relax 1/ρ on the violated rows
    (eliminating e: in the NNLS dual each such column gains the term u_v²/ρ), its active set within
    n + 1 + `slots` places (ok false beyond)."""
    g, x = jnp.asarray(g), jnp.asarray(x)
    m, n = g.shape[0], x.shape[0]
    ok_rows = jnp.ones(m, bool) if row_ok is None else jnp.asarray(row_ok, bool)
    relax = jnp.where(relaxed_rows(g, ok_rows), 1.0 / rho, 0.0)
    lo_t, hi_t = jnp.maximum(lo, x - radius), jnp.minimum(hi, x + radius)
    K = n + 1 + slots
    warm = (jnp.zeros(K, int), jnp.zeros(K, bool)) if warm is None else warm
    s = ldp_step(g, J, x, w, xbar, lo_t, hi_t, row_scale, ok_rows, warm, relax)
    return dataclasses.replace(s, x=jnp.clip(s.x, lo_t, hi_t))


# --------------------------------------------------------------------------- the steps


@pytree_dataclass
class LdpStart:
    """Outcome of `steps`: the last iterate and its QP multipliers where `started` (else x the
    given point: no consistent least-distance step was reached, or, after elastic steps, none
    settled)."""

    x: jnp.ndarray
    mult_g: jnp.ndarray
    mult_lo: jnp.ndarray
    mult_hi: jnp.ndarray
    started: jnp.ndarray
    steps: jnp.ndarray
    """Least-distance steps taken."""
    elastic: jnp.ndarray
    """Elastic steps taken before them."""
    failed: jnp.ndarray
    """An elastic QP could not be solved (its active set beyond its capacity): the steps stopped."""
    stalled: jnp.ndarray
    """The elastic steps stalled (their violation fell by less than LdpConfig.stall_fraction over
    stall_window steps): they stopped, no start."""


def _small(move, x, tol):
    """A step's move (max-norm) at most tol·(1 + max|x|)."""
    return move <= tol * (1.0 + jnp.max(jnp.abs(x)))


def _jt(J, idx, valid, mult):
    """Jᵀ mult (n,) for multipliers mult (m,) that are 0 outside the active slots idx where valid
    (a QP's: slots ≥ m are bounds), from those rows alone."""
    if not J.shape[0]:
        return jnp.zeros(J.shape[1], J.dtype)
    on = valid & (idx < J.shape[0])
    j = jnp.where(on, idx, 0)
    return jnp.where(on, mult[j], 0.0) @ J[j]


def _bfgs(st, J, w):
    """The QP's metric M ≈ ∇²L/2 at x = st["x"]: st["metric"] updated by Powell's damped BFGS with
    the step s = x − x_prev and y = 2w∘s − (J − J_prev)ᵀμ (μ: the multipliers of the QP at x_prev,
    whose solution x is), where that QP kept the active set of the one before it (`stable`: the
    curvature then is the active rows'); else unchanged. Also whether a model is in use (modeled)."""
    M, sv = st["metric"], st["x"] - st["x_prev"]
    yv = 2.0 * w * sv - (_jt(J, st["idx"], st["valid"], st["mult_g"]) - st["jtmu_prev"])
    B = 2.0 * M
    Bs = B @ sv
    sBs, sy = sv @ Bs, sv @ yv
    theta = jnp.where(sy >= 0.2 * sBs, 1.0, 0.8 * sBs / jnp.where(sBs > sy, sBs - sy, 1.0))
    r = theta * yv + (1.0 - theta) * Bs
    sr = sv @ r
    use = st["stable"] & (sBs > 0.0) & (sr > 0.0)
    B = B - jnp.outer(Bs, Bs) / jnp.where(use, sBs, 1.0) + jnp.outer(r, r) / jnp.where(use, sr, 1.0)
    M_new = 0.25 * (B + B.T)
    use = use & jnp.all(jnp.isfinite(M_new))
    return jnp.where(use, M_new, M), st["modeled"] | use


def steps(linearize, x0, w, xbar, lo, hi, row_scale=None, row_ok=None, cfg: LdpConfig = LdpConfig(),
          live=True) -> LdpStart:
    """Least-distance QP steps from x0 until a step moves x by less than tol·(1 + max|x|) or
    `max_steps` were taken; `linearize(x)` -> (g (m,), J (m, n)), traceable. A step that moves more
    than `growth` times as far as the one before it is not taken (and the steps stop), unless the QP
    has a quasi-Newton model (`_bfgs`). While the
    linearization is inconsistent and no least-distance step was taken, up to `max_elastic`
    `elastic_step`s are taken instead (0 turns them off), their radius a trust region's
    (RADIUS_GROWTH), until a least-distance step stays within the radius or they stall
    (STALL_WINDOW); the least-distance steps
    after them give a start only where they settle. live
    false: no step (a padding lane). Pure (one lax.while_loop; jit and vmap apply)."""
    x0 = jnp.asarray(x0, jnp.float64)
    n = x0.shape[0]
    known = row_scale if row_scale is not None else row_ok  # the row count without tracing linearize
    m = jnp.shape(known)[0] if known is not None else jax.eval_shape(linearize, x0)[0].shape[0]
    K, Ke = n + 1, n + 1 + cfg.elastic_slots
    zero = jnp.zeros((), int)
    init = dict(x=x0, mult_g=jnp.zeros(m), mult_lo=jnp.zeros(n), mult_hi=jnp.zeros(n), idx=jnp.zeros(K, int),
                valid=jnp.zeros(K, bool), eidx=jnp.zeros(Ke, int), evalid=jnp.zeros(Ke, bool), moved=jnp.inf,
                steps=zero, elastic=zero, best=False, done=~jnp.asarray(live, bool), failed=False,
                radius=jnp.asarray(cfg.radius, jnp.float64), phi=jnp.inf, predicted=0.0,
                vhist=jnp.full(max(cfg.stall_window, 1), jnp.inf), v_first=jnp.inf, stalled=False)
    c = jnp.ones(m) if row_scale is None else jnp.asarray(row_scale)
    cap = max(cfg.max_radius, cfg.radius)
    counts = jnp.ones(m, bool) if row_ok is None else jnp.asarray(row_ok, bool)

    def violation(v, rows):  # ρ Σ min(0, v)² over the rows (v: scaled values)
        return cfg.rho * jnp.sum(jnp.where(rows, jnp.minimum(v, 0.0), 0.0) ** 2)

    def elastic_objective(x_new, v, rows, viol=None):  # Σ w (x' − x̄)² + ρ Σ min(0, v)² (viol: that sum, known)
        return jnp.sum(w * (x_new - xbar) ** 2) + (violation(v, rows) if viol is None else viol)
    if cfg.quasi_newton:  # the model's state (`_bfgs`)
        init.update(metric=jnp.diag(jnp.asarray(w, jnp.float64)), x_prev=x0, jtmu_prev=jnp.zeros(n), stable=False,
                    modeled=False)

    def body(st):
        x = st["x"]
        g, J = linearize(x)
        # the radius as a trust region's: the last elastic step's actual against predicted reduction
        v = violation(c * g, counts)  # the point's violation: φ's second term and the stall test's
        phi = elastic_objective(x, c * g, counts, v)
        ratio = (st["phi"] - phi) / jnp.where(st["predicted"] > 0.0, st["predicted"], 1.0)
        after = (st["elastic"] > 0) & ~st["best"] & (st["predicted"] > 1e-10 * st["phi"])  # (not roundoff's)
        radius = jnp.where(after & (ratio > 0.75), jnp.minimum(cfg.radius_growth * st["radius"], cap),
                           jnp.where(after & (ratio < 0.25), jnp.maximum(st["radius"] / cfg.radius_growth, cfg.radius),
                                     st["radius"]))
        metric, modeled = _bfgs(st, J, w) if cfg.quasi_newton else (None, jnp.asarray(False))
        s = ldp_step(g, J, x, w, xbar, lo, hi, row_scale, row_ok, (st["idx"], st["valid"] & st["best"]), metric=metric)
        move = jnp.where(s.ok, jnp.max(jnp.abs(s.x - x)), jnp.inf)
        want_elastic = ~st["best"] & (~s.ok | ((st["elastic"] > 0) & (move > radius)))
        ne, W = st["elastic"], max(cfg.stall_window, 1)  # the stall test: v against v stall_window steps ago
        stalled = (want_elastic & (cfg.stall_window > 0) & (ne >= max(cfg.stall_window, cfg.stall_from))
                   & (ne < cfg.max_elastic)
                   & (v > (1.0 - cfg.stall_fraction) * st["vhist"][ne % W]) & (v > cfg.stall_floor * st["v_first"]))
        do_elastic = want_elastic & (ne < cfg.max_elastic) & ~stalled

        def elastic(_):  # the step, and the reduction of φ its QP predicts (its relaxed rows: those violated at x)
            e = elastic_step(g, J, x, w, xbar, lo, hi, row_scale, row_ok, radius, cfg.rho,
                             (st["eidx"], st["evalid"] & (st["elastic"] > 0)), cfg.elastic_slots)
            return e, phi - elastic_objective(e.x, c * (g + J @ (e.x - x)), relaxed_rows(g, counts))

        def none(_):
            return LdpStep(x=x, mult_g=jnp.zeros(m), mult_lo=jnp.zeros(n), mult_hi=jnp.zeros(n), ok=jnp.asarray(True),
                           idx=st["eidx"], valid=st["evalid"], warm=jnp.asarray(False)), jnp.zeros_like(phi)

        e, predicted = jax.lax.cond(do_elastic, elastic, none, None)
        # the growth rule guards Gauss–Newton steps; a quasi-Newton step may be longer than the one
        # before it where the model extrapolates a slow approach
        grew = st["best"] & (move > cfg.growth * st["moved"]) & ~modeled
        take = ~want_elastic & ~grew
        x_take = jnp.clip(s.x, lo, hi)
        steps_n = st["steps"] + take
        new = dict(st)
        new["x"] = jnp.where(take, x_take, jnp.where(do_elastic & e.ok, e.x, x))
        for k in ("mult_g", "mult_lo", "mult_hi"):
            new[k] = jnp.where(take, getattr(s, k), st[k])
        new["idx"], new["valid"] = jnp.where(take, s.idx, st["idx"]), jnp.where(take, s.valid, st["valid"])
        new["eidx"], new["evalid"] = e.idx, e.valid
        new["moved"] = jnp.where(take, move, st["moved"])
        new["steps"], new["elastic"] = steps_n, st["elastic"] + (do_elastic & e.ok)
        new["best"] = st["best"] | take
        if cfg.quasi_newton:  # for the next update: this step's x, Jᵀμ, and whether it kept its active set
            new["metric"] = metric
            new["x_prev"] = jnp.where(take, x, st["x_prev"])
            new["jtmu_prev"] = jnp.where(take, _jt(J, s.idx, s.valid, s.mult_g), st["jtmu_prev"])
            new["stable"] = take & s.warm & st["best"]
            new["modeled"] = modeled
        new["failed"] = do_elastic & ~e.ok
        new["vhist"] = jnp.where(do_elastic, st["vhist"].at[ne % W].set(v), st["vhist"])
        new["v_first"] = jnp.where(do_elastic & (ne == 0), v, st["v_first"])
        new["stalled"] = stalled
        new["radius"], new["phi"] = radius, phi
        new["predicted"] = jnp.where(do_elastic & e.ok, predicted, 0.0)
        new["done"] = ((want_elastic & ~do_elastic) | new["failed"] | grew
                       | (take & (_small(move, x_take, cfg.tol) | (steps_n >= cfg.max_steps))))
        return new

    st = jax.lax.while_loop(lambda st: ~st["done"], body, init)
    # after elastic steps only a settled point is a start (not one left mid-way)
    started = st["best"] & ~((st["elastic"] > 0) & ~_small(st["moved"], st["x"], cfg.settled))
    return LdpStart(x=jnp.where(started, st["x"], x0), mult_g=st["mult_g"], mult_lo=st["mult_lo"],
                    mult_hi=st["mult_hi"], started=started, steps=st["steps"], elastic=st["elastic"],
                    failed=st["failed"], stalled=st["stalled"])


def program_steps(p, x0, row_scale, cfg: LdpConfig = LdpConfig(), live=True) -> LdpStart:
    """`steps` on a program with a distance objective (`nlp.Program.distance`): its masked rows
    linearized by `nlp.first_order`, scaled by row_scale (m,) > 0, from x0 (clipped to the bounds)."""
    lo, hi = p.lower, p.upper
    return steps(lambda x: nlp.first_order(p, x)[2:], jnp.clip(x0, lo, hi), p.distance.w, p.distance.x_bar,
                 lo, hi, row_scale, p.row_mask, cfg, live)


def _lanes(programs, x0s, row_scales, live, cfg: LdpConfig, vectorized: bool) -> LdpStart:
    fn = lambda a: program_steps(*a[:3], cfg, a[3])  # noqa: E731
    if vectorized:
        return jax.vmap(fn)((programs, x0s, row_scales, live))
    return jax.lax.map(fn, (programs, x0s, row_scales, live))


@functools.cache
def _lanes_program(cfg: LdpConfig, vectorized: bool) -> Exported:
    """The compiled steps of stacked lanes for cfg (exported.Exported: loaded by later processes)."""
    return Exported("least-distance", functools.partial(_lanes, cfg=cfg, vectorized=vectorized),
                    f"{cfg!r}|vectorized={vectorized}")


def program_steps_lanes(programs, x0s, row_scales, live=None, cfg: LdpConfig = LdpConfig(),
                        vectorized=None) -> LdpStart:
    """`program_steps` of stacked programs of one layout (numpy stacks, host) in one compiled call:
    lanes one after another (each lane's loop runs its own trip count and its elastic QPs only
    where taken) or vectorized (one vmapped loop); None: `nlp.default_vector_lanes`' choice. live
    (B,) bool: the lanes that step (None: all; a padding lane takes none). Returns the stacked
    LdpStarts (numpy)."""
    if vectorized is None:
        vectorized = nlp.default_vector_lanes() != 1
    live = onp.ones(len(x0s), bool) if live is None else onp.asarray(live, bool)
    out = _lanes_program(cfg, bool(vectorized))(programs, x0s, row_scales, live)
    return jax.tree_util.tree_map(onp.asarray, out)
