"""Derivatives of solutions with respect to the parameters of their programs: the implicit function
theorem at the KKT point.

At a solution x* of min f(x; θ) s.t. g(x; θ) ≥ 0, lower(θ) ≤ x ≤ upper(θ), with multipliers λ ≥ 0
(solution.py's convention, L = f − λᵀg − z_lᵀ(x − lower) − z_uᵀ(upper − x)), the strongly active
rows A (scaled multiplier λ_i / c_i > mult_tol and c_i g_i ≤ gap_tol, c the row scale) and bounds B
stay equalities near θ, and the derivative solves

    [ H      −J̃_Aᵀ ] [ dx   ]     [ ∂θ(∇f − Jᵀλ)·dθ ]
    [ J̃_A     0    ] [ dλ̃_A ] = − [ C_A ∂θ g_A·dθ  ],     dx_B = ∂θ bound_B·dθ,

with H = ∇²f − Σ λ_i ∇²g_i and J̃ = C J; the rows of the bound variables are replaced by the last
equation. The system has a static shape (2n): the active rows occupy n slots (those of the largest
scaled multipliers; unused slots are identities), so the derivative jits and vmaps.

Degenerate points, the documented choice: a row or bound that is not strongly active but near
zero (within WEAK_GAP) or holds a multiplier > mult_tol (both small: an interior-point method
leaves a weakly active pair so) counts as inactive, so the derivative is the one-sided derivative
of the branch on which it stays inactive, with a `DegenerateWarning` that names it; more strongly
active rows and bounds than variables (LICQ fails) give the least-squares (minimum-norm) solution
of the system, with a warning. A solve that does not succeed raises `SolveFailed`: never a silent NaN.

Two ways in: `differentiable(pose, solver, start)` solves at any θ (a host solve, then the tangent);
`at_solution(repose, θ, program, linearization(program, solution))` differentiates at a solution
already in hand, with no solve: pure JAX, so it jits and vmaps over stacked programs.
"""

import dataclasses
import functools
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as onp

from . import nlp
from ._pytree import pytree_dataclass
from .solution import STATUS_OK, Solution, status_name

MULT_TOL = 1e-6
GAP_TOL = 1e-6
WEAK_GAP = 1e-3
"""A row (scaled, c·g) or bound (rad) this close to zero that is not strongly active is weakly
active: an interior-point solution leaves such a degenerate pair with both the gap and the
multiplier small (e.g. x − lower = 3e-5 rad with z = 4e-7)."""


class DegenerateWarning(UserWarning):
    """The active set is degenerate at a solution (weakly active rows or bounds, or LICQ fails)."""


class SolveFailed(RuntimeError):
    """The forward solve of a differentiated program did not succeed."""


@dataclasses.dataclass(frozen=True)
class ActiveSet:
    """Host-side active set of a solution: the strongly active rows in n slots and the bounds."""

    slots: onp.ndarray
    """(n,) int: row indices, largest scaled multiplier first."""
    slot_on: onp.ndarray
    """(n,) bool: slots holding a strongly active row."""
    lower: onp.ndarray
    """(n,) bool: strongly active lower bounds."""
    upper: onp.ndarray
    """(n,) bool."""
    weak_rows: onp.ndarray
    """Indices of rows not strictly complementary (weakly active; treated as inactive)."""
    weak_bounds: onp.ndarray
    """Indices of variables whose bound is not strictly complementary (treated as free)."""
    rows: onp.ndarray
    """(m,) bool: the strongly active rows (the others' multipliers are 0 on the differentiated branch)."""

    @property
    def strong_rows(self) -> int:
        """Number of strongly active rows (more than n less the active bounds: LICQ fails)."""
        return int(self.rows.sum())


def active_set(p: nlp.Program, x, g, mult_g, mult_lower, mult_upper, mult_tol=MULT_TOL,
               gap_tol=GAP_TOL) -> ActiveSet:
    """The active set of a solution (host): rows by scaled values c·g and multipliers λ/c."""
    n = p.layout.n
    mask, c = onp.asarray(p.row_mask, bool), onp.asarray(p.row_scale, float)
    cg, lam = c * onp.asarray(g, float), onp.asarray(mult_g, float) / c
    at, held = mask & (cg <= gap_tol), mask & (lam > mult_tol)
    strong = at & held
    weak = mask & ~strong & ((cg <= WEAK_GAP) | held)
    order = onp.argsort(-onp.where(strong, lam, -onp.inf), kind="stable")[:n]
    order = onp.concatenate([order, onp.zeros(n - len(order), int)])  # fewer rows than slots
    on = strong[order] & (onp.arange(n) < min(n, len(strong)))
    x = onp.asarray(x, float)
    lo_gap, up_gap = x - onp.asarray(p.lower, float), onp.asarray(p.upper, float) - x
    zl, zu = onp.asarray(mult_lower, float), onp.asarray(mult_upper, float)
    at_lo, at_up = lo_gap <= gap_tol, up_gap <= gap_tol
    lower = at_lo & (zl > mult_tol)
    upper = at_up & (zu > mult_tol) & ~lower
    near = (lo_gap <= WEAK_GAP) | (up_gap <= WEAK_GAP) | (zl > mult_tol) | (zu > mult_tol)
    weak_b = onp.nonzero(near & ~lower & ~upper)[0]
    return ActiveSet(slots=order.astype(onp.int32), slot_on=on, lower=lower, upper=upper,
                     weak_rows=onp.nonzero(weak)[0], weak_bounds=weak_b, rows=strong)


def _warn_degenerate(p: nlp.Program, act: ActiveSet):
    lay = p.layout
    if act.weak_rows.size or act.weak_bounds.size:
        fams = sorted({name for name, ranges in lay.families for a, b in ranges for r in act.weak_rows
                       if a <= r < b})
        warnings.warn(f"weakly active at the solution (not strictly complementary; treated as inactive: the "
                      f"derivative of the branch where they stay inactive): {act.weak_rows.size} rows "
                      f"{fams}, bounds of variables {act.weak_bounds.tolist()}", DegenerateWarning, stacklevel=3)
    free = lay.n - int(act.lower.sum() + act.upper.sum())
    if act.strong_rows > free:
        warnings.warn(f"{act.strong_rows} strongly active rows on {free} free variables (LICQ fails): the "
                      f"least-squares derivative", DegenerateWarning, stacklevel=3)


def kkt_matrix(H, J_slots, slot_on, bound_on):
    """The (2n, 2n) matrix of the derivative system (module docstring); J_slots (n, n) the scaled
    rows of the slots, slot_on and bound_on (n,) bool."""
    n = H.shape[0]
    eye = jnp.eye(2 * n, dtype=H.dtype)
    Js = jnp.where(slot_on[:, None], J_slots, 0.0)
    top = jnp.where(bound_on[:, None], eye[:n], jnp.concatenate([H, -Js.T], axis=1))
    bottom = jnp.where(slot_on[:, None], jnp.concatenate([Js, jnp.zeros((n, n), H.dtype)], axis=1), eye[n:])
    return jnp.concatenate([top, bottom], axis=0)


def _residuals(p: nlp.Program, x, lam):
    """What the derivative system differentiates in θ: (∇f − Jᵀλ, g, lower, upper) at fixed x, λ."""
    def lagr(z):
        f, g = nlp.objective_and_rows(p, z)
        return f - jnp.dot(lam, g), g

    grad, g = jax.grad(lagr, has_aux=True)(x)
    return grad, g, p.lower, p.upper


def tangent(pose: Callable, theta, dtheta, x, mult_g, act_arrays):
    """dx* (n,) for a parameter tangent dtheta at the solution x, mult_g of pose(theta) (module
    docstring); act_arrays = (slots, slot_on, lower, upper) of `active_set`, as arrays."""
    slots, slot_on, lower, upper = act_arrays
    p = pose(theta)
    n = p.layout.n
    (_, d_res) = jax.jvp(lambda th: _residuals(pose(th), x, mult_g), (theta,), (dtheta,))
    d_grad, d_g, d_lo, d_up = d_res
    c = p.row_scale[slots]
    H = nlp.lagrangian_hessian(p, x, -mult_g, 1.0)
    J = nlp.first_order(p, x)[3]
    M = kkt_matrix(H, c[:, None] * J[slots], slot_on, lower | upper)
    top = jnp.where(lower, d_lo, jnp.where(upper, d_up, -d_grad))
    bottom = jnp.where(slot_on, -c * d_g[slots], 0.0)
    sol = jnp.linalg.lstsq(M, jnp.concatenate([top, bottom]), rcond=None)[0]
    return sol[:n]


@pytree_dataclass
class Linearization:
    """What the derivative at a solution needs, as arrays (stackable over lanes for jax.vmap): x,
    the multipliers of the differentiated branch and the active set of `active_set`."""

    x: jnp.ndarray
    """(n,)"""
    mult_g: jnp.ndarray
    """(m,) λ of the strongly active rows, 0 elsewhere (the branch on which the others stay inactive)."""
    slots: jnp.ndarray
    """(n,) int32"""
    slot_on: jnp.ndarray
    """(n,) bool"""
    lower: jnp.ndarray
    """(n,) bool"""
    upper: jnp.ndarray
    """(n,) bool"""


def linearization(p: nlp.Program, sol: Solution, mult_tol=MULT_TOL, gap_tol=GAP_TOL) -> Linearization:
    """The Linearization of a successful solution of p (host); raises SolveFailed for a failed one,
    warns DegenerateWarning (module docstring)."""
    if int(sol.status) not in STATUS_OK:
        raise SolveFailed(f"status {int(sol.status)} ({status_name(sol.status)}): no derivative at a failed solve")
    act = active_set(p, sol.x, sol.g, sol.mult_g, sol.mult_lower, sol.mult_upper, mult_tol, gap_tol)
    _warn_degenerate(p, act)
    lam = onp.where(act.rows, onp.asarray(sol.mult_g, float), 0.0)
    return Linearization(onp.asarray(sol.x, float), lam, act.slots, act.slot_on, act.lower, act.upper)


def _act(lin: Linearization):
    return lin.slots, lin.slot_on, lin.lower, lin.upper


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def at_solution(repose: Callable, theta, program: nlp.Program, lin: Linearization):
    """x*(θ) of the program repose(program, θ) at the θ where `lin` linearizes its solution: the value
    is lin.x (no solve: valid at that θ only), the tangent the implicit function theorem's. Pure JAX
    (jit, vmap over stacked programs and linearizations, jacfwd, jacrev); derivatives are taken in θ
    only (program and lin are constants). repose: a hashable function (program, θ) -> Program."""
    return lin.x


@at_solution.defjvp
def _at_solution_jvp(repose, primals, tangents):
    theta, program, lin = primals
    pose = functools.partial(repose, program)
    return lin.x, tangent(pose, theta, tangents[0], lin.x, lin.mult_g, _act(lin))


def differentiable(pose: Callable, solver, start, warm=None, mult_tol=MULT_TOL, gap_tol=GAP_TOL) -> Callable:
    """x*(θ): the solution of the program pose(θ) (a pure function of a parameter pytree θ to an
    nlp.Program of one layout) by `solver` (ipopt.IpoptSolver, ipm.IpmSolver: any with
    `solve(program, x0, start=None, warm=None)`), differentiable in θ by the implicit function
    theorem: jax.jvp, jacfwd, jacrev, grad and vmap apply. With concrete parameters (eagerly, and
    inside jacfwd, jacrev or grad called eagerly) the solve runs directly on the host; traced ones
    (jit, vmap) go through a host callback. `start`: x0 (n,), solved with the `warm` options, or
    a Solution (e.g. the solution at nominal parameters), a primal–dual start that stays on that
    solution's branch. Raises
    SolveFailed when a solve does not succeed; warns DegenerateWarning (module docstring)."""
    primal_dual = isinstance(start, Solution)
    x0 = onp.asarray(start.x if primal_dual else start, float)
    d_solution = jax.jit(functools.partial(tangent, pose))

    def host(theta):
        # a callback runs under jax.default_device(cpu); without it, the solver's compiled evaluators
        # are found in the jit caches of the calling program instead of being compiled again
        with jax.default_device(None):
            p = pose(jax.tree_util.tree_map(jnp.asarray, theta))
            sol, stats = solver.solve(p, x0, start=start if primal_dual else None, warm=warm)
        if int(sol.status) not in STATUS_OK:
            raise SolveFailed(f"solve of the differentiated program: status {int(sol.status)} "
                              f"({status_name(sol.status)}): {stats.message}")
        lin = linearization(p, sol, mult_tol, gap_tol)
        return lin.x, lin.mult_g, *_act(lin)

    def primal(theta):
        if not any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(theta)):
            return tuple(jnp.asarray(a) for a in host(theta))  # concrete (eager, jacfwd, grad): solved here
        shape = jax.eval_shape(pose, theta)
        n, m = shape.layout.n, shape.layout.m
        out = (jax.ShapeDtypeStruct((n,), jnp.float64), jax.ShapeDtypeStruct((m,), jnp.float64),
               jax.ShapeDtypeStruct((n,), jnp.int32), jax.ShapeDtypeStruct((n,), jnp.bool_),
               jax.ShapeDtypeStruct((n,), jnp.bool_), jax.ShapeDtypeStruct((n,), jnp.bool_))
        return jax.pure_callback(host, out, theta, vmap_method="sequential")

    @jax.custom_jvp
    def solve(theta):
        return primal(theta)[0]

    @solve.defjvp
    def solve_jvp(primals, tangents):
        (theta,), (dtheta,) = primals, tangents
        x, lam, *act = primal(theta)
        return x, d_solution(theta, dtheta, x, lam, act)

    return solve
