"""Human-likeness metrics of hand movements, as pure JAX functions (jit / vmap / grad friendly).

Definitions follow anchors.md §9 and hump-reference.md §7. Conventions:
* times ``t`` (N,) in s, strictly increasing (non-uniform allowed unless a docstring says otherwise);
* positions ``p`` (N, 3) in mm, speeds (N,) in mm/s;
* derivatives use 5-point finite-difference stencils on the (possibly non-uniform) grid, centred
  inside and one-sided at the ends, as HUMP's 5-point rule (velocity O(h⁴), jerk O(h²));
  integrals are trapezoidal.
* Metrics that need uniform sampling (SPARC, cross-correlation lag) first resample the speed onto a
  uniform grid with the same number of samples spanning [t0, tN-1] by linear interpolation.
* Norms are "safe": the gradient of |v| at v = 0 is taken as 0, so grads stay finite at rest.
No Python branching on array values; only shapes and static options steer Python control flow.
"""

import math

import jax.numpy as jnp

__all__ = [
    "chord_length",
    "cross_correlation_lag",
    "derivative",
    "dimensionless_jerk",
    "integrate",
    "jerk_squared_integral",
    "linearity_index",
    "log_dimensionless_jerk",
    "mean_absolute_relative_phase",
    "movement_metrics",
    "movement_units",
    "normalized_jerk",
    "offset_asynchrony",
    "onset_asynchrony",
    "onset_offset",
    "path_length",
    "path_length_ratio",
    "peak_speed",
    "peak_speed_lag",
    "phase_angle",
    "relative_phase",
    "safe_norm",
    "sparc",
    "speed_from_positions",
    "speed_from_velocity",
    "synchrony_metrics",
    "time_of_peak_speed",
    "time_to_peak_ratio",
]


# ----------------------------------------------------------------------------------------------
# basic numerics
# ----------------------------------------------------------------------------------------------

def safe_norm(x, axis=-1):
    """Euclidean norm along ``axis`` whose gradient at 0 is 0 (not NaN)."""
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _stencil_weights(t, order):
    """Finite-difference weights (N, 5) and indices (N, 5) of 5-point stencils for d^order/dt^order.

    Centred stencils inside, shifted (one-sided) ones at the ends; the weights solve the Taylor
    (Vandermonde) system on the actual, possibly non-uniform, times, in closed form: w_j = l_j^(k)(0)
    of the Lagrange basis polynomials l_j(x) = Π_{m≠j} (x − d_m)/(d_j − d_m) (elementwise; a batched
    LU of the 5×5 systems deadlocked jaxlib's CPU LAPACK kernels under vmap). Accuracy O(h^(5-order)).
    """
    n = t.shape[0]
    start = jnp.clip(jnp.arange(n) - 2, 0, n - 5)
    idx = start[:, None] + jnp.arange(5)[None, :]
    h = (t[-1] - t[0]) / (n - 1)
    d = (t[idx] - t[:, None]) / h  # (N, 5), scaled for conditioning
    w = []
    for j in range(5):
        others = [m for m in range(5) if m != j]
        c = jnp.zeros((n, 5), d.dtype).at[:, 0].set(1.0)  # ascending coefficients of Π_{m≠j} (x − d_m)
        for m in others:
            c = jnp.concatenate([jnp.zeros((n, 1), d.dtype), c[:, :-1]], axis=1) - d[:, m:m + 1] * c
        denom = jnp.prod(jnp.stack([d[:, j] - d[:, m] for m in others], axis=1), axis=1)
        w.append(math.factorial(order) * c[:, order] / denom)
    return jnp.stack(w, axis=1) / h ** order, idx


def derivative(t, x, order=1):
    """d^order x / dt^order (order 1..3) on the grid t (N,), x (N, ...); 5-point stencils, N >= 5.

    Like HUMP's 5-point rule (hump-reference §7): centred inside, one-sided at the ends, valid on
    non-uniform grids. Accuracy O(h^(5-order)) for smooth x.
    """
    t = jnp.asarray(t)
    x = jnp.asarray(x)
    w, idx = _stencil_weights(t, order)
    return jnp.einsum("ij,ij...->i...", w, x[idx])


def integrate(t, y):
    """Trapezoidal ∫ y dt over the grid t (N,), y (N,)."""
    return jnp.sum(0.5 * (y[1:] + y[:-1]) * jnp.diff(t))


def _uniform(t, y):
    """Resample y(t) onto N uniform times over [t0, tN-1]; returns (t_u, y_u, dt)."""
    n = t.shape[0]
    tu = jnp.linspace(t[0], t[-1], n)
    return tu, jnp.interp(tu, t, y), (t[-1] - t[0]) / (n - 1)


def _parabolic_vertex(x0, x1, x2, y0, y1, y2):
    """Abscissa and ordinate of the parabola's vertex through three points (falls back to x1)."""
    d0, d2 = x0 - x1, x2 - x1
    a0, a2 = y0 - y1, y2 - y1
    # y - y1 = b (x - x1) + c (x - x1)²
    den = d0 * d2 * (d0 - d2)
    c = (a0 * d2 - a2 * d0) / jnp.where(den == 0, 1.0, den)
    b = (a2 * d0 ** 2 - a0 * d2 ** 2) / jnp.where(den == 0, 1.0, den)
    ok = (den != 0) & (c < 0)
    dx = jnp.where(ok, -b / (2 * jnp.where(ok, c, -1.0)), 0.0)
    dx = jnp.clip(dx, jnp.minimum(d0, d2), jnp.maximum(d0, d2))
    return x1 + dx, y1 + b * dx + c * dx ** 2


def _refined_peak(t, s):
    """(time, value) of the maximum of s, refined by a parabola through the 3 samples around it."""
    n = s.shape[0]
    i = jnp.clip(jnp.argmax(s), 1, n - 2)
    tp, sp = _parabolic_vertex(t[i - 1], t[i], t[i + 1], s[i - 1], s[i], s[i + 1])
    at_end = (jnp.argmax(s) == 0) | (jnp.argmax(s) == n - 1)
    j = jnp.argmax(s)
    return jnp.where(at_end, t[j], tp), jnp.where(at_end, s[j], jnp.maximum(sp, s[j]))


# ----------------------------------------------------------------------------------------------
# speed
# ----------------------------------------------------------------------------------------------

def speed_from_velocity(v):
    """Tangential speed |v| (N,) from velocities v (N, 3) [mm/s]; any sampling."""
    return safe_norm(jnp.asarray(v), axis=-1)


def speed_from_positions(t, p):
    """Tangential speed (N,) [mm/s] from positions p (N, 3) [mm] at times t (N,) [s].

    5-point finite differences (one-sided at the ends); needs N >= 5, dense enough sampling
    that the velocity is resolved (e.g. ≥ 50 samples per movement).
    """
    return speed_from_velocity(derivative(t, p))


def peak_speed(t, speed):
    """Peak speed [mm/s] (parabolic refinement around the largest sample)."""
    return _refined_peak(t, speed)[1]


def time_of_peak_speed(t, speed):
    """Time of peak speed [s] (parabolic refinement around the largest sample)."""
    return _refined_peak(t, speed)[0]


def time_to_peak_ratio(t, speed):
    """k = (t_peak − t0) / (tN−1 − t0), dimensionless in [0, 1] (Nagasaki 1989; ≈ 0.5 for min jerk)."""
    return (time_of_peak_speed(t, speed) - t[0]) / (t[-1] - t[0])


# ----------------------------------------------------------------------------------------------
# path geometry
# ----------------------------------------------------------------------------------------------

def path_length(p):
    """Length of the polyline p (N, 3) [mm]; any sampling (dense enough to follow the curve)."""
    return jnp.sum(safe_norm(jnp.diff(p, axis=0), axis=-1))


def chord_length(p):
    """Straight-line distance between the first and last points [mm]."""
    return safe_norm(p[-1] - p[0])


def path_length_ratio(p):
    """Path length / straight-line distance, dimensionless, ≥ 1 (1 = straight); anchors §9.4."""
    return path_length(p) / chord_length(p)


def linearity_index(p):
    """Largest perpendicular deviation from the start–end chord / chord length; 0 = straight.

    Dimensionless; anchors §9.4 (Morasso 1981, Atkeson & Hollerbach 1985). Any sampling.
    """
    c = p[-1] - p[0]
    L = chord_length(p)
    u = c / L
    r = p - p[0]
    perp = r - (r @ u)[:, None] * u[None, :]
    return jnp.max(safe_norm(perp, axis=-1)) / L


# ----------------------------------------------------------------------------------------------
# jerk-based smoothness
# ----------------------------------------------------------------------------------------------

def jerk_squared_integral(t, p):
    """∫ |d³p/dt³|² dt [mm²/s⁵] by three nested finite differences and the trapezoid rule.

    Direct 5-point third-derivative stencils (O(h²)); needs dense sampling (≥ ~200 samples per
    movement for < 1 % on a minimum-jerk profile).
    """
    j = derivative(t, p, order=3)
    return integrate(t, jnp.sum(j * j, axis=-1))


def normalized_jerk(t, p, length="chord"):
    """Teulings normalized jerk sqrt(½ ∫|jerk|² dt · D⁵ / L²), dimensionless.

    D = duration [s]; L [mm] = straight-line distance first→last point (``length="chord"``,
    as HUMP's ``njs`` and the anchors.md oracle) or the path length (``length="path"``, Teulings).
    Minimum-jerk point-to-point: √360 ≈ 18.97. Sources: Teulings et al. 1997; hump-reference §7.
    """
    if length == "chord":
        L = chord_length(p)
    elif length == "path":
        L = path_length(p)
    else:
        raise ValueError(f"length must be 'chord' or 'path', not {length!r}")
    D = t[-1] - t[0]
    return jnp.sqrt(0.5 * jerk_squared_integral(t, p) * D ** 5 / L ** 2)


def dimensionless_jerk(t, p):
    """Hogan & Sternad 2009 DLJ = (T³ / v_peak²) · ∫|jerk|² dt, dimensionless (min jerk: 204.8)."""
    T = t[-1] - t[0]
    vp = peak_speed(t, speed_from_positions(t, p))
    return T ** 3 / vp ** 2 * jerk_squared_integral(t, p)


def log_dimensionless_jerk(t, p):
    """LDLJ = −ln(DLJ) (Hogan & Sternad 2009; min jerk: −ln 204.8 ≈ −5.322); higher = smoother."""
    return -jnp.log(dimensionless_jerk(t, p))


# ----------------------------------------------------------------------------------------------
# spectral arc length
# ----------------------------------------------------------------------------------------------

def sparc(t, speed, padlevel=4, fc=10.0, amp_th=0.05):
    """Spectral arc length (Balasubramanian et al. 2012, 2015), dimensionless, ≤ 0; higher = smoother.

    The speed is resampled uniformly (N samples over [t0, tN−1]) and zero padded to
    nfft = 2^(ceil(log2 N) + padlevel); the normalized magnitude spectrum is kept up to ``fc`` [Hz]
    and then trimmed to the band between the first and last bins with amplitude ≥ ``amp_th``;
    SPARC = −Σ sqrt((Δf / (f_last − f_first))² + ΔM²). Healthy reaching ≈ −1.4 … −1.6.
    Needs fs = 1/Δt > 2·fc and a speed that starts and ends near rest.
    """
    n = t.shape[0]
    nfft = 2 ** (math.ceil(math.log2(n)) + padlevel)  # static: from the shape only
    _, s, dt = _uniform(t, speed)
    fs = 1.0 / dt
    F = jnp.fft.fft(s, nfft)
    M = safe_norm(jnp.stack([F.real, F.imag], axis=-1), axis=-1)
    M = M / jnp.max(M)
    f = jnp.arange(nfft) * fs / nfft
    idx = jnp.arange(nfft)
    band = f <= fc
    above = band & (M >= amp_th)
    first = jnp.argmax(above)
    last = nfft - 1 - jnp.argmax(above[::-1])
    keep = (idx >= first) & (idx <= last)
    seg = keep[1:] & keep[:-1]
    width = f[last] - f[first]
    width = jnp.where(width > 0, width, 1.0)
    df = jnp.diff(f) / width
    dM = jnp.diff(M)
    arc = safe_norm(jnp.stack([df, dM], axis=-1), axis=-1)
    return -jnp.sum(jnp.where(seg, arc, 0.0))


# ----------------------------------------------------------------------------------------------
# movement units
# ----------------------------------------------------------------------------------------------

def movement_units(t, speed, rel_threshold=0.1, abs_threshold=5.0, criterion="amplitude"):
    """Number of movement units: speed peaks whose persistence (prominence) exceeds a threshold.

    A local maximum i (> left, ≥ right neighbour) is paired, as in 1-D topological persistence,
    with the lowest speed on each side before the speed rises above s[i] again (or the profile
    ends); its prominence is s[i] − max(left base, right base) [mm/s]. It counts as a unit if the
    prominence exceeds max(rel_threshold · v_peak, abs_threshold) (``criterion="amplitude"``),
    or, with ``criterion="slope"`` (HUMP §7's literal rule: Persistence1D threshold 5 and
    |Δspeed/Δt| of the min/max pair > 10 % of the peak speed), if the prominence exceeds
    abs_threshold and |Δspeed/Δt| to the higher base exceeds rel_threshold · v_peak [1/s · mm/s].
    Integer count (no gradient); O(N²) memory; any sampling. Approximates HUMP's Persistence1D.
    """
    s = jnp.asarray(speed)
    n = s.shape[0]
    idx = jnp.arange(n)
    vpk = jnp.max(s)
    lm = jnp.concatenate([jnp.array([-jnp.inf]), s[:-1]])
    rm = jnp.concatenate([s[1:], jnp.array([-jnp.inf])])
    is_max = (s > lm) & (s >= rm) & (idx > 0) & (idx < n - 1)
    # higher[i, k]: s[k] > s[i], ties broken by index (the earlier of two equal samples is higher)
    higher = (s[None, :] > s[:, None]) | ((s[None, :] == s[:, None]) & (idx[None, :] < idx[:, None]))
    before, after = idx[None, :] < idx[:, None], idx[None, :] > idx[:, None]
    lb = jnp.max(jnp.where(higher & before, idx[None, :], -1), axis=1)  # last higher on the left
    rb = jnp.min(jnp.where(higher & after, idx[None, :], n), axis=1)  # first higher on the right
    lwin = (idx[None, :] > lb[:, None]) & ~after
    rwin = (idx[None, :] < rb[:, None]) & ~before
    lmin_i = jnp.argmin(jnp.where(lwin, s[None, :], jnp.inf), axis=1)
    rmin_i = jnp.argmin(jnp.where(rwin, s[None, :], jnp.inf), axis=1)
    left_higher = s[lmin_i] >= s[rmin_i]
    base_i = jnp.where(left_higher, lmin_i, rmin_i)
    prom = s - s[base_i]
    if criterion == "amplitude":
        ok = prom > jnp.maximum(rel_threshold * vpk, abs_threshold)
    elif criterion == "slope":
        dtb = jnp.maximum(jnp.abs(t - t[base_i]), 1e-12)
        ok = (prom > abs_threshold) & (prom / dtb > rel_threshold * vpk)
    else:
        raise ValueError(f"criterion must be 'amplitude' or 'slope', not {criterion!r}")
    return jnp.sum(is_max & ok)


# ----------------------------------------------------------------------------------------------
# bimanual synchrony
# ----------------------------------------------------------------------------------------------

def onset_offset(t, speed, rel_threshold=0.05):
    """(onset, offset) times [s]: first up-crossing / last down-crossing of rel_threshold · v_peak.

    The crossing is linearly interpolated between samples (sub-sample accuracy). Any sampling.
    """
    s = jnp.asarray(speed)
    n = s.shape[0]
    thr = rel_threshold * jnp.max(s)
    above = s >= thr
    i = jnp.clip(jnp.argmax(above), 1, n - 1)  # first sample above
    j = jnp.clip(n - 1 - jnp.argmax(above[::-1]), 0, n - 2)  # last sample above

    def cross(a, b):
        ds = s[b] - s[a]
        w = jnp.clip((thr - s[a]) / jnp.where(ds == 0, 1.0, ds), 0.0, 1.0)
        return t[a] + w * (t[b] - t[a])

    onset = jnp.where(above[0], t[0], cross(i - 1, i))
    offset = jnp.where(above[-1], t[-1], cross(j, j + 1))
    return onset, offset


def onset_asynchrony(t, speed_a, speed_b, rel_threshold=0.05):
    """onset_b − onset_a [s] (positive: hand b starts later); Kelso et al. 1979."""
    return onset_offset(t, speed_b, rel_threshold)[0] - onset_offset(t, speed_a, rel_threshold)[0]


def offset_asynchrony(t, speed_a, speed_b, rel_threshold=0.05):
    """offset_b − offset_a [s] (positive: hand b stops later)."""
    return onset_offset(t, speed_b, rel_threshold)[1] - onset_offset(t, speed_a, rel_threshold)[1]


def peak_speed_lag(t, speed_a, speed_b):
    """t_peak_b − t_peak_a [s] (parabolic sub-sample refinement); Kelso et al. 1979."""
    return time_of_peak_speed(t, speed_b) - time_of_peak_speed(t, speed_a)


def cross_correlation_lag(t, speed_a, speed_b):
    """Time shift [s] of b relative to a that maximizes the normalized cross-correlation.

    c(k) = Σ_n a[n] b[n+k] / (‖a‖‖b‖) over all lags (zero padded, via FFT) on the uniformly
    resampled speeds (speeds are ≥ 0, so no mean removal); the best lag is refined by a parabola.
    Positive: b lags a. Returns (lag, peak correlation in [0, 1]).
    """
    n = t.shape[0]
    _, a, dt = _uniform(t, speed_a)
    _, b, _ = _uniform(t, speed_b)
    m = 2 ** math.ceil(math.log2(2 * n - 1))
    A = jnp.fft.rfft(a, m)
    B = jnp.fft.rfft(b, m)
    c = jnp.fft.irfft(jnp.conj(A) * B, m)  # c[k] = Σ a[n] b[n+k], k mod m
    c = jnp.concatenate([c[m - (n - 1):], c[:n]])  # lags −(n−1) … (n−1)
    c = c / (safe_norm(a) * safe_norm(b))
    lags = jnp.arange(-(n - 1), n) * 1.0
    k, cmax = _refined_peak(lags, c)
    return k * dt, cmax


def phase_angle(t, speed):
    """Phase-plane angle φ(t) = atan2(v/v_peak, 2·s/S − 1) [rad] in [0, π] of a discrete movement.

    s(t) = ∫ speed dt is the distance travelled, S its total; φ runs from π (start) to 0 (end).
    """
    dist = jnp.concatenate([jnp.zeros(1), jnp.cumsum(0.5 * (speed[1:] + speed[:-1]) * jnp.diff(t))])
    x = 2.0 * dist / dist[-1] - 1.0
    v = speed / jnp.max(speed)
    return jnp.arctan2(v, x)


def relative_phase(t, speed_a, speed_b):
    """Continuous relative phase φ_a(t) − φ_b(t) [rad] (N,), 0 = in phase (Kelso's HKB variable)."""
    return phase_angle(t, speed_a) - phase_angle(t, speed_b)


def mean_absolute_relative_phase(t, speed_a, speed_b):
    """Time average of |φ_a − φ_b| [rad] over the movement (trapezoidal, any sampling)."""
    return integrate(t, jnp.abs(relative_phase(t, speed_a, speed_b))) / (t[-1] - t[0])


# ----------------------------------------------------------------------------------------------
# conveniences
# ----------------------------------------------------------------------------------------------

def movement_metrics(t, p):
    """Single-hand metrics of positions p (N, 3) [mm] at times t (N,) [s], as a dict."""
    s = speed_from_positions(t, p)
    return {
        "duration": t[-1] - t[0],
        "peak_speed": peak_speed(t, s),
        "mean_speed": integrate(t, s) / (t[-1] - t[0]),
        "time_to_peak_ratio": time_to_peak_ratio(t, s),
        "path_length": path_length(p),
        "path_length_ratio": path_length_ratio(p),
        "linearity_index": linearity_index(p),
        "normalized_jerk": normalized_jerk(t, p),
        "dimensionless_jerk": dimensionless_jerk(t, p),
        "log_dimensionless_jerk": log_dimensionless_jerk(t, p),
        "sparc": sparc(t, s),
        "movement_units": movement_units(t, s),
    }


def synchrony_metrics(t, speed_a, speed_b, rel_threshold=0.05):
    """Bimanual synchrony of two speed profiles (N,) on the shared times t (N,), as a dict [s, rad]."""
    on_a, off_a = onset_offset(t, speed_a, rel_threshold)
    on_b, off_b = onset_offset(t, speed_b, rel_threshold)
    xlag, xc = cross_correlation_lag(t, speed_a, speed_b)
    rp = relative_phase(t, speed_a, speed_b)
    return {
        "onset_asynchrony": on_b - on_a,
        "offset_asynchrony": off_b - off_a,
        "peak_speed_lag": peak_speed_lag(t, speed_a, speed_b),
        "cross_correlation_lag": xlag,
        "cross_correlation_peak": xc,
        "mean_abs_relative_phase": integrate(t, jnp.abs(rp)) / (t[-1] - t[0]),
        "max_abs_relative_phase": jnp.max(jnp.abs(rp)),
    }
