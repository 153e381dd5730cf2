"""Shared test helpers: central finite differences and seeded random postures."""

import jax
import numpy as onp


def central_jacobian(f, x, h=1e-6):
    """Central-difference Jacobian of f: (n,) -> (...,) at x, shape (..., n)."""
    x = onp.asarray(x, dtype=onp.float64)
    cols = []
    for i in range(x.size):
        step = h * max(1.0, abs(x[i]))
        e = onp.zeros_like(x)
        e[i] = step
        cols.append((onp.asarray(f(x + e)) - onp.asarray(f(x - e))) / (2 * step))
    return onp.stack(cols, axis=-1)


def relative_error(a, b):
    a, b = onp.asarray(a), onp.asarray(b)
    return float(onp.linalg.norm(a - b) / max(onp.linalg.norm(b), 1.0))


def check_jacobians(f, x, tol=1e-6, h=1e-6, blocks=(slice(None),)):
    """Assert jacfwd and jacrev of f at x equal central differences (relative error <= tol, in each
    block of f's rows on its own). f and its Jacobians are compiled (jit): op by op, the 2n
    evaluations and the Jacobians dispatched and compiled each primitive alone."""
    f = jax.jit(f)
    fd = central_jacobian(f, x, h)
    for name, jac in (("jacfwd", jax.jit(jax.jacfwd(f))), ("jacrev", jax.jit(jax.jacrev(f)))):
        J = onp.asarray(jac(x))
        for i in blocks:
            err = relative_error(J[i], fd[i])
            assert err <= tol, f"{name}: relative error {err:.3g} > {tol} (block {i})"


def random_postures(robot, n, seed=0):
    """n postures uniformly within the joint limits, (n, 22)."""
    rng = onp.random.default_rng(seed)
    lo, hi = onp.asarray(robot.q_min), onp.asarray(robot.q_max)
    return lo + (hi - lo) * rng.random((n, 22))
