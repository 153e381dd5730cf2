"""Human-likeness metrics (jaxplan.metrics) against the analytic oracles of anchors.md §9."""

import math

import jax
import jax.numpy as jnp
import pytest

from jaxplan import metrics as M

T, D, N = 1.0, 300.0, 201  # s, mm, samples (dt = 5 ms)
SQRT360 = math.sqrt(360.0)  # Teulings normalized jerk of minimum jerk, anchors §9
DLJ_MJ = 720.0 / 1.875 ** 2  # = 204.8, Hogan–Sternad DLJ of minimum jerk
LDLJ_MJ = -math.log(DLJ_MJ)  # ≈ −5.3220


def minjerk(t, T=T, D=D, t0=0.0):
    tau = jnp.clip((t - t0) / T, 0.0, 1.0)
    return D * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)


def minjerk_speed(t, T=T, D=D, t0=0.0):
    tau = jnp.clip((t - t0) / T, 0.0, 1.0)
    return 30.0 * D / T * tau ** 2 * (1 - tau) ** 2


def straight(t, direction=(1.0, 2.0, -2.0)):
    u = jnp.asarray(direction) / jnp.linalg.norm(jnp.asarray(direction))
    return jnp.asarray([100.0, -50.0, 20.0]) + minjerk(t)[:, None] * u[None, :]


def bumped(t, h):
    """Minimum-jerk path in x plus a sin² bump of height h toward a via point in y."""
    tau = t / T
    x = minjerk(t)
    return jnp.stack([x, h * jnp.sin(jnp.pi * tau) ** 2, jnp.zeros_like(x)], -1)


def via_point(t):
    """Two minimum-jerk strokes, stopping at a via point (a bounce movement)."""
    tau = t / T
    s = jnp.where(tau < 0.5, 2 * tau, 2 * tau - 1)
    s5 = (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)[:, None]
    via, end = jnp.array([D / 2, 100.0, 0.0]), jnp.array([D, 0.0, 0.0])
    return jnp.where((tau < 0.5)[:, None], s5 * via, via + s5 * (end - via))


@pytest.fixture(scope="module")
def t():
    return jnp.linspace(0.0, T, N)


@pytest.fixture(scope="module")
def mj(t):
    return {k: float(v) for k, v in jax.jit(M.movement_metrics)(t, straight(t)).items()}


def test_derivative_nonuniform_exact_on_quartic():
    t = jnp.sort(jax.random.uniform(jax.random.PRNGKey(0), (40,)))
    x = 3 * t ** 4 - t ** 3 + 2 * t
    assert jnp.allclose(M.derivative(t, x, 1), 12 * t ** 3 - 3 * t ** 2 + 2, atol=1e-8)
    assert jnp.allclose(M.derivative(t, x, 3), 72 * t - 6, atol=1e-5)


def test_minjerk_speed_profile(t, mj):
    s = M.speed_from_positions(t, straight(t))
    assert jnp.allclose(s, minjerk_speed(t), rtol=0, atol=1e-3 * D / T)
    assert mj["peak_speed"] == pytest.approx(1.875 * D / T, rel=1e-6)
    assert mj["time_to_peak_ratio"] == pytest.approx(0.5, abs=1e-6)
    assert mj["mean_speed"] / mj["peak_speed"] == pytest.approx(0.533, abs=1e-3)
    assert mj["movement_units"] == 1


def test_minjerk_speed_from_velocity(t):
    v = jnp.stack([minjerk_speed(t), 0 * t, 0 * t], -1)
    s = M.speed_from_velocity(v)
    assert M.time_to_peak_ratio(t, s) == pytest.approx(0.5, abs=1e-9)
    assert M.peak_speed(t, s) == pytest.approx(1.875 * D / T, rel=1e-9)


def test_minjerk_jerk_oracles(t, mj):
    assert float(M.jerk_squared_integral(t, straight(t))) == pytest.approx(720 * D ** 2 / T ** 5, rel=1e-3)
    assert mj["normalized_jerk"] == pytest.approx(SQRT360, rel=1e-3)
    assert float(M.normalized_jerk(t, straight(t), length="path")) == pytest.approx(SQRT360, rel=1e-3)
    assert mj["dimensionless_jerk"] == pytest.approx(DLJ_MJ, rel=1e-3)
    assert mj["log_dimensionless_jerk"] == pytest.approx(LDLJ_MJ, abs=1e-3)


def test_jerk_metrics_scale_invariant():
    t2 = jnp.linspace(0.0, 2.5, N)
    p = jnp.stack([minjerk(t2, T=2.5, D=40.0), 0 * t2, 0 * t2], -1)
    assert float(M.normalized_jerk(t2, p)) == pytest.approx(SQRT360, rel=1e-3)
    assert float(M.log_dimensionless_jerk(t2, p)) == pytest.approx(LDLJ_MJ, abs=1e-3)


def test_minjerk_sparc_in_healthy_range(mj):
    assert -1.6 < mj["sparc"] < -1.3


def test_straight_path_geometry(t, mj):
    assert mj["path_length_ratio"] == pytest.approx(1.0, abs=1e-12)
    assert mj["linearity_index"] == pytest.approx(0.0, abs=1e-9)
    assert mj["path_length"] == pytest.approx(D, rel=1e-12)


def test_curved_path_geometry(t):
    p = bumped(t, 0.3 * D)
    assert float(M.linearity_index(p)) == pytest.approx(0.3, abs=1e-9)  # sample at τ = 0.5
    assert float(M.path_length_ratio(p)) > 1.1


@pytest.mark.parametrize("path", ["bump", "via"])
def test_bounce_less_smooth_than_minjerk(t, mj, path):
    p = bumped(t, 0.3 * D) if path == "bump" else via_point(t)
    m = {k: float(v) for k, v in jax.jit(M.movement_metrics)(t, p).items()}
    assert m["normalized_jerk"] > mj["normalized_jerk"] + 1.0
    assert m["log_dimensionless_jerk"] < mj["log_dimensionless_jerk"] - 0.3
    assert m["sparc"] < mj["sparc"] - 0.1
    assert m["movement_units"] == (1 if path == "bump" else 2)


def test_synchrony_identical(t):
    s = minjerk_speed(t)
    m = M.synchrony_metrics(t, s, s)
    for k in ("onset_asynchrony", "offset_asynchrony", "peak_speed_lag", "cross_correlation_lag",
              "mean_abs_relative_phase", "max_abs_relative_phase"):
        assert float(m[k]) == pytest.approx(0.0, abs=1e-12), k
    assert float(m["cross_correlation_peak"]) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("d", [0.1, 0.0731])  # on and off the 5 ms grid
def test_synchrony_delayed(d):
    t = jnp.linspace(0.0, 1.6, 321)
    a = minjerk_speed(t, t0=0.2)
    b = minjerk_speed(t, t0=0.2 + d)
    m = jax.jit(M.synchrony_metrics)(t, a, b)
    tol = 1e-3  # s, a fifth of the sampling step
    for k in ("onset_asynchrony", "offset_asynchrony", "peak_speed_lag", "cross_correlation_lag"):
        assert float(m[k]) == pytest.approx(d, abs=tol), k
    assert float(m["mean_abs_relative_phase"]) > 0.05
    swapped = M.synchrony_metrics(t, b, a)
    assert float(swapped["peak_speed_lag"]) == pytest.approx(-d, abs=tol)
    assert float(swapped["cross_correlation_lag"]) == pytest.approx(-d, abs=tol)


def test_movement_units_threshold(t):
    s = minjerk_speed(t) + 0.01 * 562.5 * jnp.sin(40 * jnp.pi * t) ** 2  # 1 % ripple: not a unit
    assert int(M.movement_units(t, s)) == 1
    two = minjerk_speed(t, T=0.5) + minjerk_speed(t, T=0.5, t0=0.5)
    assert int(M.movement_units(t, two)) == 2


def test_jit_vmap_grad():
    t = jnp.linspace(0.0, T, 101)

    def ldlj(h):
        return M.log_dimensionless_jerk(t, bumped(t, h))

    g = jax.jit(jax.grad(ldlj))(30.0)
    assert jnp.isfinite(g) and g < 0  # a bigger detour is less smooth
    fd = (ldlj(30.0 + 1e-3) - ldlj(30.0 - 1e-3)) / 2e-3
    assert float(g) == pytest.approx(float(fd), rel=1e-5)
    assert jnp.isfinite(jax.jit(jax.grad(ldlj))(0.0))  # at the straight path (zero lateral speed)

    def others(h):
        p = bumped(t, h)
        s = M.speed_from_positions(t, p)
        lag, _ = M.cross_correlation_lag(t, minjerk_speed(t), s)
        return M.sparc(t, s) + M.normalized_jerk(t, p) + M.linearity_index(p) + lag

    assert jnp.isfinite(jax.jit(jax.grad(others))(30.0))
    v = jax.jit(jax.vmap(ldlj))(jnp.array([0.0, 30.0, 90.0]))
    assert v.shape == (3,) and bool(jnp.all(jnp.diff(v) < 0))
