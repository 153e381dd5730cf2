"""The composite trajectory of eq. (1): quintic minimum-jerk and boundary terms plus a bounce term.

θ(t) = θ0 + (θf − θ0)(10τ³ − 15τ⁴ + 6τ⁵) + ω0·T(τ − 6τ³ + 8τ⁴ − 3τ⁵) + ωf·T(−4τ³ + 7τ⁴ − 3τ⁵)
       + ½α0·T²(τ² − 3τ³ + 3τ⁴ − τ⁵) + ½αf·T²(τ³ − 2τ⁴ + τ⁵) + (θb − θ0)·b(τ),   τ = t/T,
with the paper's bounce b(τ) = sin²(π τ^ϑ), ϑ = −ln 2 / ln t_b (default), or HUMP's variant
b(τ)·τ(1−τ)/(t_b(1−t_b)) (`bounce="hump"`, reference §4.2). Angles rad, times s.
Velocities and accelerations are exact closed forms (tested against autodiff).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as onp

from ._pytree import array_module, canonical, pytree_dataclass

BOUNCE_KINDS = ("paper", "hump")
_TINY = 1e-12  # τ is clamped to [_TINY, 1] inside the bounce term's derivatives (τ^ϑ at 0)


@pytree_dataclass
class Boundary:
    """Boundary and bounce data of one movement; arrays (n,) rad, rad/s, rad/s²; T s; t_b in (0, 1)."""

    theta_0: jnp.ndarray
    theta_f: jnp.ndarray
    theta_b: jnp.ndarray
    omega_0: jnp.ndarray
    omega_f: jnp.ndarray
    alpha_0: jnp.ndarray
    alpha_f: jnp.ndarray
    T: jnp.ndarray
    t_b: jnp.ndarray


def static_boundary(theta_0, theta_f, theta_b, T=1.0, t_b=0.5) -> Boundary:
    """A movement that starts and ends at rest (ω and α zero at both ends), as in the paper's tasks."""
    xp = array_module(theta_0, theta_f, theta_b, T, t_b)  # built on the host where concrete, then one transfer
    z = xp.zeros(onp.shape(theta_0))
    return canonical(Boundary(
        xp.asarray(theta_0, dtype=xp.float64), xp.asarray(theta_f, dtype=xp.float64),
        xp.asarray(theta_b, dtype=xp.float64), z, z, z, z,
        xp.asarray(T, dtype=xp.float64), xp.asarray(t_b, dtype=xp.float64),
    ))


def coefficients(bd: Boundary):
    """(5, n) coefficients of the basis of eq. (1): θf − θ0, ω0·T, ωf·T, α0·T², αf·T²."""
    T = bd.T
    return jnp.stack([bd.theta_f - bd.theta_0, bd.omega_0 * T, bd.omega_f * T, bd.alpha_0 * T**2,
                      bd.alpha_f * T**2])


def check_bounce(bounce: str):
    """Refuse an unknown bounce kind (BOUNCE_KINDS), naming it."""
    if bounce not in BOUNCE_KINDS:
        raise ValueError(f"bounce: expected one of {list(BOUNCE_KINDS)}, got {bounce!r}")


def basis(tau):
    """Polynomial basis values and first/second τ-derivatives, each (5,): mj, ω0, ωf, α0, αf."""
    t2, t3, t4, t5 = tau**2, tau**3, tau**4, tau**5
    p = jnp.stack([10 * t3 - 15 * t4 + 6 * t5, tau - 6 * t3 + 8 * t4 - 3 * t5,
                   -4 * t3 + 7 * t4 - 3 * t5, 0.5 * (t2 - 3 * t3 + 3 * t4 - t5),
                   0.5 * (t3 - 2 * t4 + t5)])
    dp = jnp.stack([30 * t2 - 60 * t3 + 30 * t4, 1 - 18 * t2 + 32 * t3 - 15 * t4,
                    -12 * t2 + 28 * t3 - 15 * t4, 0.5 * (2 * tau - 9 * t2 + 12 * t3 - 5 * t4),
                    0.5 * (3 * t2 - 8 * t3 + 5 * t4)])
    ddp = jnp.stack([60 * tau - 180 * t2 + 120 * t3, -36 * tau + 96 * t2 - 60 * t3,
                     -24 * tau + 84 * t2 - 60 * t3, 0.5 * (2 - 18 * tau + 36 * t2 - 20 * t3),
                     0.5 * (6 * tau - 24 * t2 + 20 * t3)])
    return p, dp, ddp


def bounce_profile(tau, t_b, bounce: str = "paper"):
    """b(τ), b'(τ), b''(τ) (τ-derivatives) of the bounce term; τ scalar in [0, 1], t_b in (0, 1)."""
    check_bounce(bounce)
    vt = -jnp.log(2.0) / jnp.log(t_b)
    ts = jnp.clip(tau, _TINY, 1.0)
    u = ts**vt
    du = vt * ts ** (vt - 1.0)
    ddu = vt * (vt - 1.0) * ts ** (vt - 2.0)
    s = jnp.sin(jnp.pi * u) ** 2
    ds = jnp.pi * jnp.sin(2 * jnp.pi * u) * du
    dds = 2 * jnp.pi**2 * jnp.cos(2 * jnp.pi * u) * du**2 + jnp.pi * jnp.sin(2 * jnp.pi * u) * ddu
    s = jnp.where(tau <= 0.0, 0.0, s)
    if bounce == "paper":
        return s, ds, dds
    # QUIRK (reference §4.2): HUMP multiplies by w(τ) = τ(1−τ)/(t_b(1−t_b)).
    c = 1.0 / (t_b * (1.0 - t_b))
    w, dw, ddw = c * tau * (1 - tau), c * (1 - 2 * tau), -2.0 * c
    return w * s, dw * s + w * ds, ddw * s + 2 * dw * ds + w * dds


@functools.partial(jax.jit, static_argnames="bounce")
def evaluate(bd: Boundary, t, bounce: str = "paper"):
    """θ, θ̇, θ̈ of eq. (1) at times t (s), any shape (...); returns three arrays (..., n). Compiled
    once per shape of t (called from the host by the planner and the checks)."""
    t = jnp.asarray(t, dtype=jnp.float64)

    def one(ti):
        tau = ti / bd.T
        p, dp, ddp = basis(tau)
        b, db, ddb = bounce_profile(tau, bd.t_b, bounce)
        T = bd.T
        coef = coefficients(bd)  # (5, n)
        db_ = bd.theta_b - bd.theta_0
        pos = bd.theta_0 + p @ coef + b * db_
        vel = (dp @ coef + db * db_) / T
        acc = (ddp @ coef + ddb * db_) / T**2
        return pos, vel, acc

    flat = t.reshape(-1)
    pos, vel, acc = jax.vmap(one)(flat)
    shape = t.shape + pos.shape[-1:]
    return pos.reshape(shape), vel.reshape(shape), acc.reshape(shape)


def position(bd: Boundary, t, bounce: str = "paper"):
    """θ(t) of eq. (1) at one time t (s), (n,); the function autodiff differentiates."""
    return evaluate(bd, t, bounce)[0]


def sample_taus(num_steps: int):
    """Normalised sample times τ_i = i/N_t, i = 0..N_t, (N_t + 1,)."""
    if int(num_steps) < 1:
        raise ValueError(f"N_t: expected an integer >= 1, got {num_steps!r}")
    return jnp.arange(num_steps + 1, dtype=jnp.float64) / num_steps
