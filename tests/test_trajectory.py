import jax
import jax.numpy as jnp
import numpy as onp
import pytest

from jaxplan import trajectory as tr


def boundary(seed=0, n=6, T=1.7, t_b=0.5, theta_b=None):
    rng = onp.random.default_rng(seed)
    v = [jnp.asarray(rng.normal(size=n)) for _ in range(7)]
    if theta_b is not None:
        v[2] = theta_b(v)
    return tr.Boundary(*v, jnp.asarray(T), jnp.asarray(t_b))


@pytest.mark.parametrize("bounce", tr.BOUNCE_KINDS)
@pytest.mark.parametrize("t_b", [0.5, 0.6, 0.7])
def test_boundary_values(bounce, t_b):
    bd = boundary(t_b=t_b)
    pos, vel, acc = tr.evaluate(bd, jnp.array([0.0, bd.T]), bounce)
    assert onp.allclose(pos[0], bd.theta_0, atol=1e-12) and onp.allclose(pos[1], bd.theta_f, atol=1e-12)
    assert onp.allclose(vel[0], bd.omega_0, atol=1e-9) and onp.allclose(vel[1], bd.omega_f, atol=1e-9)
    if bounce == "hump" and t_b == 0.5:
        # HUMP's τ(1−τ) factor also keeps the boundary accelerations (ϑ = 1)
        assert onp.allclose(acc[0], bd.alpha_0, atol=1e-9) and onp.allclose(acc[1], bd.alpha_f, atol=1e-9)


@pytest.mark.parametrize("t_b", [0.5, 0.6])
def test_paper_bounce_acceleration_at_the_ends(t_b):
    """Eq. (1)'s sin² term adds 2π²ϑ²(θb − θ0)/T² at τ = 1 (and 2π²(θb − θ0)/T² at τ = 0 for ϑ = 1)."""
    bd = boundary(t_b=t_b)
    _, _, acc = tr.evaluate(bd, jnp.array([0.0, bd.T]), "paper")
    vt = -onp.log(2) / onp.log(t_b)
    jump = 2 * onp.pi**2 * vt**2 * (bd.theta_b - bd.theta_0) / bd.T**2
    assert onp.allclose(acc[1] - bd.alpha_f, jump, rtol=1e-9)
    # with θb = θ0 the boundary accelerations are exactly α0 and αf
    bd0 = boundary(t_b=t_b, theta_b=lambda v: v[0])
    _, _, acc0 = tr.evaluate(bd0, jnp.array([0.0, bd0.T]), "paper")
    assert onp.allclose(acc0[0], bd0.alpha_0, atol=1e-9) and onp.allclose(acc0[1], bd0.alpha_f, atol=1e-9)


@pytest.mark.parametrize("bounce", tr.BOUNCE_KINDS)
@pytest.mark.parametrize("t_b", [0.3, 0.5, 0.75])
def test_bounce_reached_at_tb(bounce, t_b):
    """The bounce term equals θb − θ0 at τ = t_b."""
    b, _, _ = tr.bounce_profile(jnp.asarray(t_b), jnp.asarray(t_b), bounce)
    assert abs(float(b) - 1.0) < 1e-12
    bd = boundary(t_b=t_b)
    only = tr.Boundary(bd.theta_0, bd.theta_0, bd.theta_b, *(0 * bd.omega_0,) * 4, bd.T, bd.t_b)
    pos = tr.position(only, t_b * bd.T, bounce)
    assert onp.allclose(pos - bd.theta_0, bd.theta_b - bd.theta_0, atol=1e-12)


@pytest.mark.parametrize("bounce", tr.BOUNCE_KINDS)
@pytest.mark.parametrize("t_b", [0.35, 0.5, 0.8])
def test_closed_form_derivatives_equal_autodiff(bounce, t_b):
    bd = boundary(seed=3, t_b=t_b)
    ts = onp.linspace(0.02, 0.98, 13) * float(bd.T)
    f = lambda t: tr.position(bd, t, bounce)  # noqa: E731
    v_ad = jax.vmap(jax.jacfwd(f))(jnp.asarray(ts))
    a_ad = jax.vmap(jax.jacfwd(jax.jacfwd(f)))(jnp.asarray(ts))
    _, vel, acc = tr.evaluate(bd, ts, bounce)
    assert onp.allclose(vel, v_ad, rtol=1e-10, atol=1e-10)
    assert onp.allclose(acc, a_ad, rtol=1e-10, atol=1e-8)


def test_evaluate_shapes_and_bad_input():
    bd = boundary()
    pos, vel, acc = tr.evaluate(bd, onp.zeros((4, 5)))
    assert pos.shape == vel.shape == acc.shape == (4, 5, 6)
    with pytest.raises(ValueError, match="bounce"):
        tr.evaluate(bd, 0.1, "cosine")
    with pytest.raises(ValueError, match="N_t"):
        tr.sample_taus(0)
    assert onp.allclose(tr.sample_taus(4), [0, 0.25, 0.5, 0.75, 1])
