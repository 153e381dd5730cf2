"""A primal–dual start for least-distance programs, min Σ w (x − x̄)² s.t. g(x) ≥ 0, lo ≤ x ≤ hi.

Sequential linearization (Gauss–Newton SQP): at x_k solve the least-distance QP
  min Σ w (x − x̄)²  s.t.  g(x_k) + J(x_k)(x − x_k) ≥ 0,  lo ≤ x ≤ hi
exactly, by Lawson & Hanson's LDP reduction to non-negative least squares (scipy.optimize.nnls),
which also gives the QP's multipliers; from the second step on, first on the previous step's active
set (an equality-constrained QP, taken where its multipliers are ≥ 0 and every other row holds: then
it is the QP's solution; else NNLS). Near a solution whose rows are nearly linear (P#b: θ_b close
to θ_0) a few steps land next to the optimum with its active set and multipliers, from which an
interior-point solver needs few iterations. Where the first linearization is inconsistent (no x
meets the linearized rows and bounds, e.g. rows violated where x has little effect on them),
elastic steps come first: the same QP with every violated row relaxed by an elastic e ≥ 0 priced
ρ Σ e² and the step kept within a box of half-width Δ (a trust region), so it is always feasible
and mostly reduces the violation; the least-distance steps begin at the first point where the
linearized QP is consistent and its step stays within Δ (a longer one leaps across the rows'
curvature: an elastic step is taken instead), and their point is a start only where they settle.
Host side (numpy); knows nothing about robots.
"""

import dataclasses

import numpy as onp
from scipy.linalg import solve_triangular
from scipy.optimize import nnls


@dataclasses.dataclass
class LdpStep:
    """Solution of one linearized least-distance QP."""

    x: onp.ndarray
    mult_g: onp.ndarray
    """(m,) ≥ 0: multipliers of the rows g + J dx ≥ 0 for the objective Σ w (x − x̄)²."""
    mult_lo: onp.ndarray
    mult_hi: onp.ndarray
    active: onp.ndarray | None = None
    """Indices of the rows with a positive multiplier among [rows, finite lower bounds, finite upper
    bounds] (the warm start of the next step)."""
    warm: bool = False
    """Solved on the given active set (no NNLS)."""


def _on_active_set(G, h, active):
    """min ‖y‖² s.t. G y ≥ h by the equality-constrained problem of the rows `active` (G_a y = h_a,
    by the QR factors of G_aᵀ): (y, u ≥ 0 the multipliers of ½‖y‖² on those rows) where it is the
    solution (G_a of full rank, u ≥ 0, every row holding to 1e-12 of its size), else None."""
    if not 0 < len(active) <= G.shape[1]:
        return None
    Q, R = onp.linalg.qr(G[active].T)  # G_aᵀ = Q R, y = Q R⁻ᵀ h_a, u = R⁻¹ R⁻ᵀ h_a
    d = onp.abs(onp.diag(R))
    if d.min() <= 1e-10 * d.max():
        return None
    v = solve_triangular(R, h[active], trans="T")
    y, u = Q @ v, solve_triangular(R, v)
    tol = 1e-12 * (1.0 + onp.abs(h) + onp.abs(G) @ onp.abs(y))
    if not (onp.isfinite(u).all() and u.min() >= 0.0 and onp.all(G @ y >= h - tol)):
        return None
    return y, u


def ldp_step(g, J, x, w, xbar, lo, hi, row_scale=None, active=None):
    """The linearized least-distance QP at x (see the module docstring); None when infeasible.

    g (m,), J (m, n) dense, x, w > 0, xbar, lo, hi (n,); row_scale (m,) > 0 rescales the rows for
    conditioning (the solution and the returned multipliers are those of the unscaled rows);
    active: a guess of the active rows (LdpStep.active of the step before), tried first.
    """
    g, J = onp.asarray(g, float), onp.asarray(J, float)
    lo, hi = onp.asarray(lo, float), onp.asarray(hi, float)
    m, n = J.shape
    c = onp.ones(m) if row_scale is None else onp.asarray(row_scale, float)
    eye = onp.eye(n)
    has_lo, has_hi = onp.isfinite(lo), onp.isfinite(hi)
    # rows A x' >= b: c(g + J(x' − x)) >= 0, x' >= lo, −x' >= −hi (finite bounds only)
    A = onp.vstack([c[:, None] * J, eye[has_lo], -eye[has_hi]])
    b = onp.concatenate([c * (J @ x - g), lo[has_lo], -hi[has_hi]])
    if A.shape[0] == 0:  # nothing constrains x: the minimum is x̄ (nnls aborts on an empty matrix)
        return LdpStep(x=onp.asarray(xbar, float).copy(), mult_g=onp.zeros(m), mult_lo=onp.zeros(n),
                       mult_hi=onp.zeros(n))
    s = 1.0 / onp.sqrt(w)  # x' = x̄ + s·y: min ‖y‖² s.t. G y >= h
    G = A * s[None, :]
    h = b - A @ xbar
    active = None if active is None else onp.asarray(active, int)
    found = None if active is None else _on_active_set(G, h, active)
    if found is not None:
        y, ua = found
        mu = onp.zeros(A.shape[0])
        mu[active] = 2.0 * ua  # for Σ w (x − x̄)² = ‖y‖² (the multipliers above are for ½‖y‖²)
    else:
        E = onp.vstack([G.T, h[None, :]])
        f = onp.zeros(n + 1)
        f[n] = 1.0
        u, _ = nnls(E, f, maxiter=50 * (m + 2 * n))
        r = E @ u - f
        if not onp.isfinite(r).all() or -r[n] < 1e-12:
            return None  # the linearized rows are inconsistent
        y = -r[:n] / r[n]
        mu = 2.0 * u / (-r[n])  # for Σ w (x − x̄)² = ‖y‖² (LDP's own multipliers are for ½‖y‖²)
    mult_lo, mult_hi = onp.zeros(n), onp.zeros(n)
    k = m + int(has_lo.sum())
    mult_lo[has_lo], mult_hi[has_hi] = mu[m:k], mu[k:]
    return LdpStep(x=xbar + s * y, mult_g=c * mu[:m], mult_lo=mult_lo, mult_hi=mult_hi,
                   active=onp.nonzero(mu > 0.0)[0], warm=found is not None)


MAX_ELASTIC = 20
ELASTIC_RADIUS = 0.02
ELASTIC_RHO = 1e4
SETTLED = 1e-6
"""Elastic steps: at most MAX_ELASTIC, each within ±ELASTIC_RADIUS of the point (x's units: 0.02
rad for joint angles), ELASTIC_RHO the price of the squared scaled violation; the least-distance
steps after them give a start where their last move is under SETTLED·(1 + max|x|). Chosen on Task
2's P2b (first sample set: 12 elastic steps to IPOPT's minimum) and the perturbed cases of
benchmarks/throughput.py (README, "The planner")."""


def elastic_step(g, J, x, w, xbar, lo, hi, row_scale=None, radius: float = ELASTIC_RADIUS,
                 rho: float = ELASTIC_RHO) -> LdpStep:
    """The elastic QP at x: min Σ w (x' − x̄)² + ρ Σ_v e_v² s.t. c(g + J(x' − x)) + e ≥ 0 (e only on
    the violated rows v, g_v < 0; c = row_scale, so ρ prices the scaled violation), lo ≤ x' ≤ hi,
    |x' − x| ≤ radius, for x within [lo, hi]. Always feasible there (x' = x, e = −c g_v); its
    multipliers are the relaxed QP's."""
    g, J = onp.asarray(g, float), onp.asarray(J, float)
    m, n = J.shape
    c = onp.ones(m) if row_scale is None else onp.asarray(row_scale, float)
    v = onp.nonzero(g < 0.0)[0]
    E = onp.zeros((m, len(v)))
    E[v, onp.arange(len(v))] = 1.0 / c[v]  # e enters the unscaled row as e / c
    lo_t = onp.concatenate([onp.maximum(lo, x - radius), onp.full(len(v), -onp.inf)])
    hi_t = onp.concatenate([onp.minimum(hi, x + radius), onp.full(len(v), onp.inf)])
    s = ldp_step(g, onp.hstack([J, E]), onp.concatenate([x, onp.zeros(len(v))]),
                 onp.concatenate([w, onp.full(len(v), rho)]), onp.concatenate([xbar, onp.zeros(len(v))]),
                 lo_t, hi_t, c)
    return LdpStep(x=onp.clip(s.x[:n], lo_t[:n], hi_t[:n]), mult_g=s.mult_g, mult_lo=s.mult_lo[:n],
                   mult_hi=s.mult_hi[:n])


@dataclasses.dataclass
class LdpStart:
    """Outcome of `sequential_ldp`: the last iterate and its QP multipliers; step None (and x the
    given point): no start, no consistent least-distance step was reached (or, after elastic steps,
    none settled)."""

    x: onp.ndarray
    step: LdpStep | None
    steps: int
    """Least-distance steps taken."""
    elastic: int = 0
    """Elastic steps taken before them (then `step` is None unless the least-distance steps settled:
    their last move under SETTLED·(1 + max|x|))."""


MAX_STEPS = 20
GROWTH = 2.0
"""The steps stop after MAX_STEPS, or when a step would move x more than GROWTH times as far as the
step before it (the linearization is not contracting; that step is not taken). Until 2026-12-17
they stopped at any growth and after 10: Task 2's P1b moves 7.8e-3 and then 1.3e-2 rad before it
converges quadratically, and two of its refinements stopped one step in, 9–11 IPM iterations (about
0.2 s each) from the optimum; its P2b refined once (the arms' rows nearly tangent) converges in 19.
On 96 P1b solves of 16 perturbed Task 2 cases (`benchmarks/throughput.py`'s first 16): IPM
iterations 438 → 306 (0 iterations on 79 against 63), steps 570 → 754, every status 0, the same
optima (within 1.7e-6 relative) except two (0.02054 → 0.01140, 0.006706 → 0.007929)."""


def _small(move: float, x, tol: float) -> bool:
    """A step's move (max-norm) at most tol·(1 + max|x|)."""
    return move <= tol * (1.0 + float(onp.max(onp.abs(x))))


def sequential_ldp(linearize, x, w, xbar, lo, hi, row_scale=None, max_steps: int = MAX_STEPS,
                   tol: float = 1e-9, max_elastic: int = MAX_ELASTIC, radius: float = ELASTIC_RADIUS,
                   rho: float = ELASTIC_RHO) -> LdpStart:
    """Least-distance QP steps from x until a step moves x by less than tol·(1 + max|x|) or
    `max_steps` were taken. `linearize(x)` -> (g (m,), J (m, n) dense). A step that moves more
    than GROWTH times as far as the one before it is not taken (and the steps stop). While the
    linearization is inconsistent and no least-distance step was taken, up to `max_elastic`
    `elastic_step`s (radius Δ, ρ) are taken instead (0 turns them off), until a least-distance step
    stays within Δ; the least-distance steps after them give a start only where they settle
    (LdpStart.elastic)."""
    return sequential_ldp_many(lambda lanes, xs: [linearize(xs[0])], [x], [w], [xbar], [lo], [hi], [row_scale],
                               max_steps, tol, max_elastic, radius, rho)[0]


def sequential_ldp_many(linearize, xs, ws, xbars, los, his, row_scales=None, max_steps: int = MAX_STEPS,
                        tol: float = 1e-9, max_elastic: int = MAX_ELASTIC, radius: float = ELASTIC_RADIUS,
                        rho: float = ELASTIC_RHO) -> list:
    """`sequential_ldp` of several programs, the lanes that still step linearized together:
    `linearize(lanes, points)` -> [(g, J), ...] of those lane indices at those points (a batched
    evaluation). The other arguments are per lane; returns [LdpStart, ...] in order."""
    L = len(xs)
    row_scales = [None] * L if row_scales is None else row_scales
    x = [onp.asarray(v, float) for v in xs]
    best, moved, steps, elastic = [None] * L, [onp.inf] * L, [0] * L, [0] * L
    active = list(range(L))
    while active:
        going = []
        for i, (g, J) in zip(active, linearize(active, [x[i] for i in active])):
            s = ldp_step(g, J, x[i], ws[i], xbars[i], los[i], his[i], row_scales[i],
                         None if best[i] is None else best[i].active)
            move = onp.inf if s is None else float(onp.max(onp.abs(s.x - x[i])))
            # inconsistent, or (after elastic steps) a step beyond the trust region: an elastic step
            if best[i] is None and (s is None or (elastic[i] and move > radius)):
                if elastic[i] < max_elastic:
                    e = elastic_step(g, J, x[i], ws[i], xbars[i], los[i], his[i], row_scales[i], radius, rho)
                    x[i], elastic[i] = e.x, elastic[i] + 1  # e.x is within the bounds
                    going.append(i)
                continue
            if best[i] is not None and move > GROWTH * moved[i]:
                continue
            x[i], best[i], moved[i], steps[i] = onp.clip(s.x, los[i], his[i]), s, move, steps[i] + 1
            if not _small(move, x[i], tol) and steps[i] < max_steps:
                going.append(i)
        active = going
    for i in range(L):  # after elastic steps only a settled point is a start (not one left mid-way)
        if elastic[i] and best[i] is not None and not _small(moved[i], x[i], SETTLED):
            best[i] = None
    return [LdpStart(x=x[i] if best[i] is not None else onp.asarray(xs[i], float), step=best[i], steps=steps[i],
                     elastic=elastic[i]) for i in range(L)]
