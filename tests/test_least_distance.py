"""Least-distance QP steps: the QP's KKT conditions, infeasibility, convergence on a curved row,
and IPOPT started from their primal–dual point."""

import jax
import jax.numpy as jnp
import numpy as onp
import pytest

from jaxplan import ipopt, least_distance, nlp, strategies
from jaxplan.least_distance import MAX_ELASTIC, STALL_FROM, LdpConfig
from jaxplan.nlp import Group, program

ldp_step = jax.jit(least_distance.ldp_step)
elastic_step = jax.jit(least_distance.elastic_step, static_argnames=("radius", "rho", "slots"))


def sequential_ldp(linearize, x, w, xbar, lo, hi, row_scale=None, **cfg):
    """`least_distance.steps` with a host-side linearize(x) -> (g, J) (numpy; called in order through
    an io_callback, so a test may count and script its calls)."""
    x = onp.asarray(x, float)
    g0, J0 = linearize(x.copy())
    calls = iter([(g0, J0)])  # the shape probe's answer serves the first call

    def host(z):
        out = next(calls, None)
        g, J = out if out is not None else linearize(onp.asarray(z).copy())
        return onp.asarray(g, float), onp.asarray(J, float)

    shapes = (jax.ShapeDtypeStruct(onp.shape(g0), jnp.float64), jax.ShapeDtypeStruct(onp.shape(J0), jnp.float64))
    lin = lambda z: jax.experimental.io_callback(host, shapes, z, ordered=True)  # noqa: E731
    out = least_distance.steps(lin, x, jnp.asarray(w, float), jnp.asarray(xbar, float), jnp.asarray(lo, float),
                               jnp.asarray(hi, float), None if row_scale is None else jnp.asarray(row_scale, float),
                               None, LdpConfig(**cfg))
    return jax.tree_util.tree_map(onp.asarray, out)


def _guess(active, n):
    """An active-set guess (idx, valid) of capacity n + 1 from row indices."""
    idx, valid = onp.zeros(n + 1, int), onp.zeros(n + 1, bool)
    idx[:len(active)], valid[:len(active)] = active, True
    return idx, valid


def _active(s):
    return onp.sort(onp.asarray(s.idx)[onp.asarray(s.valid)])


@pytest.mark.parametrize("with_metric", [False, True])
@pytest.mark.parametrize("seed", range(6))
def test_ldp_step_satisfies_the_kkt_conditions_of_its_qp(seed, with_metric):
    """The QP min ∇f·d + dᵀ M d (f = Σ w (x − x̄)², d = x' − x) on the linearized rows and bounds:
    M = diag(w) without a metric (the objective itself), else a random SPD metric; with M = diag(w)
    passed as a metric the step is the one without."""
    rng = onp.random.default_rng(seed)
    n, m = 5, 12
    J = rng.normal(size=(m, n))
    x = rng.normal(size=n)
    x_f = rng.uniform(-1.0, 1.0, n)  # a feasible point: rows g + J(x' − x) >= 0 hold at x' = x_f
    g = onp.abs(rng.normal(size=m)) - J @ (x_f - x)
    assert g.min() < 0  # some rows are violated at x
    w = rng.uniform(0.5, 3.0, n)
    xbar = rng.normal(size=n)
    lo, hi = -2.0 * onp.ones(n), 2.0 * onp.ones(n)
    if seed % 2:  # some variables without a lower or an upper bound
        lo[0], hi[1] = -onp.inf, onp.inf
    c = rng.uniform(0.1, 10.0, m)
    R = rng.normal(size=(n, n))
    M = R @ R.T + 0.5 * onp.eye(n) if with_metric else onp.diag(w)
    s = jax.tree_util.tree_map(onp.asarray, ldp_step(g, J, x, w, xbar, lo, hi, row_scale=c,
                                                     metric=M if with_metric else None))
    assert s.ok
    rows = g + J @ (s.x - x)
    assert rows.min() >= -1e-9 and onp.all(s.x >= lo - 1e-12) and onp.all(s.x <= hi + 1e-12)
    assert s.mult_g.min() >= 0 and s.mult_lo.min() >= 0 and s.mult_hi.min() >= 0
    # stationarity of ∇f(x)·d + dᵀMd − μᵀ(g + J d) − μ_loᵀ(x' − lo) − μ_hiᵀ(hi − x') (M = diag w: Σw(x' − x̄)²)
    grad = 2.0 * w * (x - xbar) + 2.0 * M @ (s.x - x) - J.T @ s.mult_g - s.mult_lo + s.mult_hi
    assert onp.abs(grad).max() < 1e-8
    assert onp.abs(s.mult_g * rows).max() < 1e-8  # complementarity
    fl, fh = onp.isfinite(lo), onp.isfinite(hi)
    assert onp.all(s.mult_lo[~fl] == 0) and onp.all(s.mult_hi[~fh] == 0)
    assert onp.abs(s.mult_lo[fl] * (s.x - lo)[fl]).max() < 1e-8
    assert onp.abs(s.mult_hi[fh] * (hi - s.x)[fh]).max() < 1e-8
    if not with_metric:
        diag = ldp_step(g, J, x, w, xbar, lo, hi, row_scale=c, metric=M)
        assert onp.abs(diag.x - s.x).max() < 1e-10 and onp.abs(diag.mult_g - s.mult_g).max() < 1e-8


@pytest.mark.parametrize("seed", range(3))
def test_the_ldp_matrix_is_the_dense_one_it_never_forms(seed):
    """LdpMatrix's columns, Eᵀv and Jᵀμ from the active rows equal the dense E = [(A S)ᵀ; (b − A x_c)ᵀ]
    (rows off `free` and infinite bounds zero), and its bound is at least max|E|."""
    rng = onp.random.default_rng(seed)
    n, m = 4, 9
    J, scale = rng.normal(size=(m, n)), rng.uniform(0.1, 10.0, m)
    S, center = rng.normal(size=(n, n)), rng.normal(size=n)
    free = onp.concatenate([rng.uniform(size=m) < 0.7, [True, False, True, True], [False, True, True, True]])
    b = onp.where(free, rng.normal(size=m + 2 * n), 0.0)
    A = onp.where(free[:, None], onp.concatenate([scale[:, None] * J, onp.eye(n), -onp.eye(n)]), 0.0)
    E = onp.concatenate([(A @ S).T, (b - A @ center)[None, :]])
    L = least_distance.LdpMatrix(J=jnp.asarray(J), scale=jnp.asarray(scale), free=jnp.asarray(free),
                                 b=jnp.asarray(b), S=jnp.asarray(S), center=jnp.asarray(center))
    idx = onp.array([0, m - 1, m, m + n - 1, m + n, m + 2 * n - 1, 3])
    assert L.shape == E.shape
    assert onp.abs(onp.asarray(L.cols(jnp.asarray(idx))) - E[:, idx]).max() < 1e-12
    v = rng.normal(size=n + 1)
    assert onp.abs(onp.asarray(L.rmatvec(jnp.asarray(v))) - E.T @ v).max() < 1e-12
    assert float(L.bound()) >= onp.abs(E).max()
    valid = onp.array([True, True, True, False, True, True, True])
    mult = onp.zeros(m)
    mult[[0, m - 1, 3]] = rng.uniform(size=3)
    assert onp.abs(onp.asarray(least_distance._jt(J, idx, valid, mult)) - J.T @ mult).max() < 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_ldp_step_on_the_previous_active_set_is_the_qps_solution(seed):
    """A step started on the active set of the step before (a nearby QP) gives the NNLS solution and
    multipliers; a wrong guess (too many rows, a row that must not be active) falls back to NNLS."""
    rng = onp.random.default_rng(seed)
    n, m = 6, 40
    J, x, x_f = rng.normal(size=(m, n)), rng.normal(size=n), rng.uniform(-1.0, 1.0, n)
    g = onp.abs(rng.normal(size=m)) - J @ (x_f - x)
    w, xbar, c = rng.uniform(0.5, 3.0, n), rng.normal(size=n), rng.uniform(0.1, 10.0, m)
    lo, hi = -2.0 * onp.ones(n), 2.0 * onp.ones(n)
    first = ldp_step(g, J, x, w, xbar, lo, hi, c)
    assert first.ok and not first.warm and len(_active(first)) > 0
    g2, J2 = g + 1e-4 * rng.normal(size=m), J + 1e-4 * rng.normal(size=(m, n))
    cold = ldp_step(g2, J2, x, w, xbar, lo, hi, c)
    assert onp.array_equal(_active(cold), _active(first))
    inactive = onp.setdiff1d(onp.arange(m), _active(cold))[:1]
    for guess, warm in ((_active(first), True), (onp.arange(n + 1), False),
                        (onp.union1d(_active(first), inactive), False)):
        s = ldp_step(g2, J2, x, w, xbar, lo, hi, c, warm=_guess(guess, n))
        assert bool(s.warm) == warm and s.ok
        assert onp.abs(s.x - cold.x).max() < 1e-10
        for a, b in ((s.mult_g, cold.mult_g), (s.mult_lo, cold.mult_lo), (s.mult_hi, cold.mult_hi)):
            assert onp.abs(a - b).max() < 1e-9 * max(1.0, onp.abs(b).max())


def test_ldp_step_reports_inconsistent_rows():
    # x >= 1 and x <= 0
    J = onp.array([[1.0], [-1.0]])
    assert not ldp_step(onp.array([-1.0, 0.0]), J, onp.zeros(1), onp.ones(1), onp.zeros(1),
                        onp.array([-5.0]), onp.array([5.0])).ok


def _circle_fn(x, xb):
    return jnp.sum((x - xb) ** 2), (jnp.atleast_1d(jnp.dot(x, x) - 1.0),)


def _two_circles_fn(x, xb):
    c = jnp.array([0.0, 1.2])
    return jnp.sum((x - xb) ** 2), (jnp.stack([jnp.dot(x, x) - 1.0, jnp.dot(x - c, x - c) - 0.25]),)


def _outside_circle(xbar, fn=_circle_fn, bound=3.0):
    """min Σ (x − x̄)² s.t. ‖x‖² − 1 >= 0, |x| ≤ bound, x̄ inside the circle: solution x̄/‖x̄‖ (one
    layout for every x̄). fn=_two_circles_fn: also outside a circle of radius 0.5 at (0, 1.2)
    (another layout); bound < 1/√2: infeasible."""
    return program(2, [Group((0, 1), fn, ("c",))], jnp.asarray(xbar), -bound * onp.ones(2), bound * onp.ones(2),
                   distance=(onp.ones(2), xbar))


def test_sequential_ldp_converges_on_a_curved_row_and_ipopt_starts_there():
    xbar = onp.array([0.5, 0.2])
    p, lo, hi = _outside_circle(xbar), -3.0 * onp.ones(2), 3.0 * onp.ones(2)

    def linearize(z):
        return onp.array([z @ z - 1.0]), 2.0 * z[None, :]

    start = sequential_ldp(linearize, xbar, onp.ones(2), xbar, lo, hi)
    exact = xbar / onp.linalg.norm(xbar)
    assert start.started and 1 < start.steps < 10 and onp.abs(start.x - exact).max() < 1e-5
    assert abs(start.mult_g[0] - (1.0 - onp.linalg.norm(xbar))) < 1e-4  # 2(x − x̄) = μ·2x
    solver, ones = ipopt.IpoptSolver(), onp.ones(1)
    plain, _ = strategies.screened(solver, p, xbar, None, ones)
    fast, stats = strategies.screened(solver, p, xbar, None, ones, least_distance=True)
    assert plain.status == 0 and fast.status == 0 and stats.ldp_steps == start.steps
    assert onp.abs(fast.x - exact).max() < 1e-7 and onp.abs(plain.x - exact).max() < 1e-7
    assert fast.iterations <= 2 < plain.iterations
    assert stats.options["warm_start_init_point"] == "yes"
    assert abs(fast.mult_g[0] - start.mult_g[0]) < 1e-6  # one multiplier convention (λ ≥ 0)


def test_sequential_ldp_takes_a_step_that_grows_less_than_growth_and_stops_at_one_that_grows_more():
    """Row x ≥ r_k at the k-th linearization (x̄ = 0): the Gauss–Newton steps move 1, 0.5, 0.9 (<
    GROWTH·0.5, taken, though farther than the one before) and then 2.1 (> GROWTH·0.9: not taken,
    the steps stop). Under the quasi-Newton model (from the third step on: the row stays active)
    the rule is off: the 2.1 step is taken and the steps go on to the last target."""
    import itertools

    from jaxplan.least_distance import GROWTH

    assert 0.9 < GROWTH * 0.5 and 2.1 > GROWTH * 0.9
    for qn in (False, True):
        targets = itertools.chain([1.0, 1.5, 2.4, 4.5], itertools.repeat(4.6))

        def linearize(z):
            return onp.array([z[0] - next(targets)]), onp.ones((1, 1))

        start = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), -10 * onp.ones(1),
                               10 * onp.ones(1), quasi_newton=qn)
        last = 4.6 if qn else 2.4
        assert start.steps == (6 if qn else 3) and abs(start.x[0] - last) < 1e-12
        assert abs(start.mult_g[0] - 2 * last) < 1e-9  # 2 w (x − x̄) = μ


def test_least_distance_steps_of_lanes_together_equal_each_alone(monkeypatch):
    """strategies.least_distance_start_many steps the lanes of each layout in one compiled call;
    lanes of other step counts, a lane that takes elastic steps first (the circle's centre), one
    whose rows no point within its bounds meets, and lanes of two layouts (other row counts) each
    end where the one-lane steps end."""
    xbars = [onp.array([0.5, 0.2]), onp.array([0.1, -0.3]), onp.zeros(2), onp.array([0.9, 0.0]),
             onp.array([-0.2, 0.6])]
    programs = [_outside_circle(xb) for xb in xbars[:4]] + [_outside_circle(xbars[4], _two_circles_fn)] * 2
    programs[2] = _outside_circle(xbars[2], bound=1.05)
    programs[3], xbars[3] = _outside_circle(onp.array([0.3, 0.0]), bound=0.5), onp.array([0.3, 0.0])
    programs[5] = strategies.with_mask(programs[5], onp.array([True, False]))  # the second circle left out
    xbars.append(xbars[4])
    x0s = [xb + 1e-3 for xb in xbars]
    x0s[2] = onp.array([0.72, 0.0])  # |x| ≤ 1.05: inconsistent below |x| = 1.05 − √(1.05² − 1) ≈ 0.73
    scales = [onp.ones(p.layout.m) for p in programs[:4]] + [onp.array([3.0, 0.5])] * 2
    calls = []
    real = least_distance.program_steps_lanes

    def spy(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append((args[1].shape[0], onp.asarray(args[3]).tolist(), out.steps.tolist()))
        return out

    monkeypatch.setattr(least_distance, "program_steps_lanes", spy)
    both, _ = strategies.least_distance_start_many(programs, x0s, scales)
    assert sorted(c[0] for c in calls) == [2, 4]  # one compiled call per layout: 4 lanes, and 2 of the other
    calls.clear()
    three, _ = strategies.least_distance_start_many(programs[:3], x0s[:3], scales[:3])
    (B, live, taken), = calls  # 3 lanes padded to 4: the padding lane takes no step
    assert B == 4 and live == [True, True, True, False] and taken[3] == 0
    assert taken[:3] == [st.steps for st, _ in both[:3]]
    assert len(three) == 3
    assert len({st.steps for st, _ in both}) >= 3
    assert both[2][0].elastic > 0 and both[2][1] is not None and abs(onp.linalg.norm(both[2][0].x) - 1.0) < 1e-6
    assert both[3][1] is None and both[3][0].steps == 0 and both[3][0].stalled
    assert STALL_FROM <= both[3][0].elastic < MAX_ELASTIC  # the stall test stopped it
    assert not any(st.failed for st, _ in both)
    assert both[5][1].mult_g[1] == 0.0 and both[4][1].mult_g[1] > 0.0  # the masked row has none
    for p, x0, c, (st, sol) in zip(programs, x0s, scales, both):
        lo, hi = onp.asarray(p.lower), onp.asarray(p.upper)
        rows = onp.nonzero(onp.asarray(p.row_mask))[0]

        def linearize(z, p=p, rows=rows):
            _, _, g, J = nlp.first(p, z)
            return onp.asarray(g)[rows], onp.asarray(J)[rows]

        alone = sequential_ldp(linearize, x0, onp.ones(2), onp.asarray(p.distance.x_bar), lo, hi, c[rows])
        assert (st.steps, st.elastic) == (alone.steps, alone.elastic)
        onp.testing.assert_allclose(st.x, alone.x, atol=1e-12)
        assert bool(st.started) == bool(alone.started) == (sol is not None)
        if alone.started:
            onp.testing.assert_allclose(sol.mult_g[rows], alone.mult_g, atol=1e-12)


def test_elastic_steps_lead_out_of_an_inconsistent_linearization_and_the_solver_starts_there():
    # outside the unit circle within |x| ≤ 1.05, from (0.72, 0): the linearized row
    # |x|² − 1 + 2x·dx ≥ 0 has no step within the bounds (below |x| ≈ 0.73); elastic steps (the
    # first within ELASTIC_RADIUS, none beyond MAX_RADIUS) move out until a least-distance step is
    # within the radius too; with a fixed radius (growth 1) each within ELASTIC_RADIUS, and more of them
    from jaxplan.least_distance import ELASTIC_RADIUS, MAX_RADIUS

    xbar, x0, lo, hi = onp.zeros(2), onp.array([0.72, 0.0]), -1.05 * onp.ones(2), 1.05 * onp.ones(2)
    seen = []

    def linearize(z):
        seen.append(z.copy())
        return onp.array([z @ z - 1.0]), 2.0 * z[None, :]

    assert not ldp_step(*linearize(x0), x0, onp.ones(2), xbar, lo, hi).ok
    seen.clear()
    start = sequential_ldp(linearize, x0, onp.ones(2), xbar, lo, hi)
    moves = onp.abs(onp.diff(onp.array(seen[:start.elastic + 1]), axis=0)).max(axis=1)
    assert start.elastic >= 2 and moves[0] <= ELASTIC_RADIUS + 1e-12 and moves.max() <= MAX_RADIUS + 1e-12
    assert start.steps >= 1 and onp.abs(start.x - [1.0, 0.0]).max() < 1e-6
    seen.clear()
    fixed = sequential_ldp(linearize, x0, onp.ones(2), xbar, lo, hi, radius_growth=1.0)
    moves = onp.abs(onp.diff(onp.array(seen[:fixed.elastic + 1]), axis=0)).max(axis=1)
    assert fixed.elastic > start.elastic and moves.max() <= ELASTIC_RADIUS + 1e-12
    assert onp.abs(fixed.x - start.x).max() < 1e-6
    off = sequential_ldp(linearize, x0, onp.ones(2), xbar, lo, hi, max_elastic=0)
    assert not off.started and off.elastic == 0 and off.steps == 0
    solver = ipopt.IpoptSolver()
    res, stats = strategies.screened(solver, _outside_circle(xbar, bound=1.05), x0, None, onp.ones(1),
                                     warm=solver.warm_options, least_distance=True)
    assert res.status == 0 and abs(onp.linalg.norm(res.x) - 1.0) < 1e-7 and res.iterations <= 2
    assert (stats.elastic_steps, stats.ldp_steps) == (start.elastic, start.steps)
    assert stats.options["warm_start_init_point"] == "yes"


def test_least_distance_steps_after_elastic_ones_give_a_start_only_where_they_settle():
    """1-D: at x = 0 the rows x ≥ 1 and x ≤ −1 are inconsistent (one elastic step); then the row
    x ≥ r_k moves x to 1 (within the radius 2) and would move it by 2.5 > GROWTH·1: the steps stop
    unsettled, no start."""
    from jaxplan.least_distance import GROWTH

    calls, targets = [], iter([1.0, 3.5, 3.6])

    def linearize(z):
        calls.append(z.copy())
        if len(calls) == 1:
            return onp.array([-1.0, -1.0]), onp.array([[1.0], [-1.0]])
        return onp.array([z[0] - next(targets), 100.0]), onp.array([[1.0], [0.0]])  # a second row, never near

    assert 2.5 > GROWTH * 1.0
    start = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), -10 * onp.ones(1), 10 * onp.ones(1),
                           radius=2.0)
    assert start.elastic == 1 and start.steps == 1 and len(calls) == 3
    assert not start.started and start.x[0] == 0.0  # no start: x is the given one


def test_after_elastic_steps_a_least_distance_step_beyond_the_radius_is_an_elastic_step_instead():
    """1-D: inconsistent at the start (one elastic step), then the row x ≥ 1: its least-distance
    step from near 0 would move x by 1 > radius 0.1, so elastic steps of 0.1 (a fixed radius:
    growth 1) go on until it is within 0.1; then least-distance steps end at 1 (settled: a start)."""
    calls = []

    def linearize(z):
        calls.append(z.copy())
        if len(calls) == 1:
            return onp.array([-1.0, -1.0]), onp.array([[1.0], [-1.0]])
        return onp.array([z[0] - 1.0, 100.0]), onp.array([[1.0], [0.0]])  # a second row, never near

    start = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), -10 * onp.ones(1), 10 * onp.ones(1),
                           radius=0.1, radius_growth=1.0)
    moves = onp.abs(onp.diff(onp.array(calls)[:, 0]))
    assert 9 <= start.elastic <= 11 and moves[:start.elastic].max() <= 0.1 + 1e-12
    assert start.started and abs(start.x[0] - 1.0) < 1e-12 and start.steps >= 1
    calls.clear()
    short = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), -10 * onp.ones(1), 10 * onp.ones(1),
                           radius=0.1, radius_growth=1.0, max_elastic=5)
    assert short.elastic == 5 and not short.started and short.steps == 0  # the radius never reached: no start


def test_the_elastic_radius_grows_where_its_model_predicts_well_and_shrinks_where_not():
    """1-D, as above: after the inconsistent start (a step of 0, no prediction to judge) the row
    x ≥ 1 is linear, each step's reduction of the elastic objective the predicted one: the radius
    doubles, 0.1 → 0.2 → 0.4 (max_radius); then the row's value stops changing (a scripted
    linearization): the reduction is none of the predicted, the radius halves back to 0.1 and
    stays there (the stall test off: stall_window 0). With it (stall_window 3, from the first step
    on) the steps stop where the violation has not fallen over 3 of them, no start; by default
    (from elastic step STALL_FROM on) at that step. Without the scripted stall the steps reach x = 1
    in 4 elastic steps instead of 10."""
    calls = []

    def linearize(z, stall=True):
        calls.append(z.copy())
        if len(calls) == 1:
            return onp.array([-1.0, -1.0]), onp.array([[1.0], [-1.0]])
        if len(calls) <= 4 or not stall:
            return onp.array([z[0] - 1.0, 100.0]), onp.array([[1.0], [0.0]])
        return onp.array([-0.9, 100.0]), onp.array([[1.0], [0.0]])  # no progress however far x moves

    box = (-10 * onp.ones(1), 10 * onp.ones(1))
    st = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), *box, radius=0.1, max_radius=0.4,
                        max_elastic=8, stall_window=0)
    onp.testing.assert_allclose(onp.diff(onp.array(calls)[:, 0]), [0, 0.1, 0.2, 0.4, 0.2, 0.1, 0.1, 0.1], atol=1e-10)
    assert st.elastic == 8 and not st.started and not st.stalled
    calls.clear()
    st = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), *box, radius=0.1, max_radius=0.4,
                        max_elastic=8, stall_window=3, stall_from=0)
    assert st.stalled and not st.started and st.elastic == 5  # v = 0.81ρ before step 5, as before step 2
    calls.clear()
    st = sequential_ldp(linearize, onp.zeros(1), onp.ones(1), onp.zeros(1), *box, radius=0.1, max_radius=0.4,
                        max_elastic=8)
    assert st.stalled and not st.started and st.elastic == STALL_FROM == 6
    calls.clear()
    st = sequential_ldp(lambda z: linearize(z, stall=False), onp.zeros(1), onp.ones(1), onp.zeros(1), *box,
                        radius=0.1, max_radius=0.4)
    assert st.elastic == 4 and st.started and abs(st.x[0] - 1.0) < 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_elastic_step_is_the_relaxed_qps_solution_within_its_radius(seed):
    """Random rows, some violated and inconsistent together: the step stays within the radius and
    the bounds, keeps every row that held (g ≥ 0) linearly satisfied, and its value is no more
    than that of staying (x' = x, e = −c g_v) or of any other point of the box with its elastics."""
    rng = onp.random.default_rng(seed)
    n, m = 4, 10
    J, x = rng.normal(size=(m, n)), rng.uniform(-0.5, 0.5, n)
    g = rng.normal(size=m)
    g[:2] = [-1.0, -1.0]
    J[1] = -J[0]  # rows 0 and 1 want opposite moves: inconsistent
    w, xbar, c = rng.uniform(0.5, 2.0, n), rng.normal(size=n), rng.uniform(0.5, 2.0, m)
    lo, hi, radius, rho = -onp.ones(n), onp.ones(n), 0.1, 1e3
    assert not ldp_step(g, J, x, w, xbar, lo, hi, c).ok
    s = jax.tree_util.tree_map(onp.asarray, elastic_step(g, J, x, w, xbar, lo, hi, c, radius=radius, rho=rho))
    assert s.ok
    assert onp.abs(s.x - x).max() <= radius + 1e-12 and onp.all(s.x >= lo - 1e-12) and onp.all(s.x <= hi + 1e-12)
    lin = g + J @ (s.x - x)
    assert lin[g >= 0].min() >= -1e-9

    def value(z):  # the QP's value at z with its best elastics e_v = max(0, −c(g + J dz))_v
        r = c * (g + J @ (z - x))
        return float(onp.sum(w * (z - xbar) ** 2) + rho * onp.sum(onp.minimum(r[g < 0], 0.0) ** 2))

    best = value(s.x)
    assert best <= value(x) + 1e-9
    for _ in range(200):
        z = onp.clip(x + rng.uniform(-radius, radius, n), lo, hi)
        if (g + J @ (z - x))[g >= 0].min() >= 0:
            assert best <= value(z) + 1e-9


def test_a_linearization_inconsistent_everywhere_falls_back_to_the_plain_start():
    """|x| ≤ 0.5 keeps every point inside the unit circle: no elastic step finds a consistent
    linearization. The elastic steps reach the bound, where their violation stops falling: with the
    stall test (the default) they stall before MAX_ELASTIC, no start; without it (stall_window 0)
    they run to MAX_ELASTIC to the same end. The solver then starts from x0 with its own options."""

    xbar, x0, lo, hi = onp.zeros(2), onp.array([1e-3, 0.0]), -0.5 * onp.ones(2), 0.5 * onp.ones(2)

    def linearize(z):
        return onp.array([z @ z - 1.0]), 2.0 * z[None, :]

    stalled = sequential_ldp(linearize, x0, onp.ones(2), xbar, lo, hi)
    assert stalled.stalled and not stalled.started and STALL_FROM <= stalled.elastic < MAX_ELASTIC
    full = sequential_ldp(linearize, x0, onp.ones(2), xbar, lo, hi, stall_window=0)
    assert not full.stalled and not full.started and full.elastic == MAX_ELASTIC
    assert onp.array_equal(stalled.x, x0) and onp.array_equal(full.x, x0)
    solver = ipopt.IpoptSolver()
    res, stats = strategies.screened(solver, _outside_circle(xbar, bound=0.5), x0, None,
                                     onp.ones(1), warm=solver.warm_options, least_distance=True)
    assert res.status != 0 and stats.ldp_steps == 0 and stats.elastic_steps == stalled.elastic
    assert stats.elastic_stalled and not stats.elastic_failed
    assert stats.options["mu_init"] == ipopt.WARM_START["mu_init"]
    assert "warm_start_init_point" not in stats.options
    capped = sequential_ldp(linearize, x0, onp.ones(2), xbar, lo, hi, max_elastic=STALL_FROM)
    assert capped.elastic == STALL_FROM and not capped.stalled  # the cap stopped it, not the stall test
    for bad in ({"stall_window": -1}, {"stall_window": 1.5}, {"stall_fraction": 1.0}, {"stall_floor": -1e-3},
                {"stall_from": -1}, {"stall_from": True}):
        with pytest.raises(ValueError, match=f"LdpConfig.{next(iter(bad))} = "):
            LdpConfig(**bad)


def test_an_elastic_qp_beyond_its_capacity_is_reported_and_not_taken():
    """Many violated rows, most active in the elastic QP: within n + 1 + slots places its NNLS has
    no room (ok false; the steps stop, failed, no start at x0), with enough places it is solved."""
    rng = onp.random.default_rng(12)
    n, m = 3, 40
    J, x = rng.normal(size=(m, n)), rng.uniform(-0.2, 0.2, n)
    g = -onp.abs(rng.normal(size=m))  # every row violated
    J[1] = -J[0]  # and two of them inconsistent: elastic steps first
    w, xbar, lo, hi = onp.ones(n), onp.zeros(n), -onp.ones(n), onp.ones(n)
    small = elastic_step(g, J, x, w, xbar, lo, hi, slots=2)
    large = elastic_step(g, J, x, w, xbar, lo, hi, slots=m)
    assert not small.ok and large.ok and int(large.valid.sum()) > n + 1 + 2
    start = sequential_ldp(lambda z: (g + J @ (z - x), J), x, w, xbar, lo, hi, elastic_slots=2)
    assert start.failed and not start.started and start.elastic == 0 and onp.array_equal(start.x, x)
    assert not sequential_ldp(lambda z: (g + J @ (z - x), J), x, w, xbar, lo, hi, elastic_slots=m).failed


def test_vectorized_lanes_equal_lanes_one_after_another():
    """The accelerators' path (one vmapped loop: every lane's loops to the longest trip count, the
    elastic QP computed under select) ends each lane where the CPU's lax.map path ends it: lanes of
    other step counts, one with elastic steps, one with no start, a padding lane."""
    xbars = [onp.array([0.5, 0.2]), onp.array([0.1, -0.3]), onp.zeros(2), onp.array([0.3, 0.0])]
    programs = [_outside_circle(xbars[0]), _outside_circle(xbars[1]), _outside_circle(xbars[2], bound=1.05),
                _outside_circle(xbars[3], bound=0.5), _outside_circle(xbars[0])]
    x0s = onp.stack([xbars[0] + 1e-3, xbars[1] + 1e-3, [0.72, 0.0], xbars[3] + 1e-3, xbars[0] + 1e-3])
    P, c, live = nlp.host_stack(programs), onp.ones((5, 1)), onp.array([True, True, True, True, False])
    one = least_distance.program_steps_lanes(P, x0s, c, live, vectorized=False)
    vec = least_distance.program_steps_lanes(P, x0s, c, live, vectorized=True)
    assert one.started.tolist() == vec.started.tolist() == [True, True, True, False, False]
    assert one.steps.tolist() == vec.steps.tolist() and one.elastic.tolist() == vec.elastic.tolist()
    assert one.elastic[2] > 0 and STALL_FROM <= one.elastic[3] < MAX_ELASTIC and one.steps[4] == one.elastic[4] == 0
    assert one.stalled.tolist() == vec.stalled.tolist() == [False, False, False, True, False]
    onp.testing.assert_allclose(vec.x, one.x, atol=1e-12)
    onp.testing.assert_allclose(vec.mult_g, one.mult_g, atol=1e-10)


def test_quasi_newton_steps_reach_the_gauss_newton_point_in_fewer_steps():
    """Outside the unit sphere with anisotropic weights (x̄ inside): the row's curvature, which the
    objective does not model, makes the Gauss–Newton steps converge linearly; the BFGS model of the
    Lagrangian's curvature reaches the same KKT point (multiplier included) in fewer steps."""
    w, xbar = onp.array([3.0, 1.0, 0.5]), onp.array([0.3, 0.2, 0.1])
    lo, hi = -3.0 * onp.ones(3), 3.0 * onp.ones(3)

    def linearize(z):
        return onp.array([z @ z - 1.0]), 2.0 * z[None, :]

    gn = sequential_ldp(linearize, xbar, w, xbar, lo, hi, quasi_newton=False, max_steps=60)
    qn = sequential_ldp(linearize, xbar, w, xbar, lo, hi, quasi_newton=True, max_steps=60)
    assert gn.started and qn.started
    assert onp.abs(qn.x - gn.x).max() < 1e-7 and abs(qn.mult_g[0] - gn.mult_g[0]) < 1e-6
    assert abs(qn.x @ qn.x - 1.0) < 1e-9
    assert onp.abs(2.0 * w * (qn.x - xbar) - qn.mult_g[0] * 2.0 * qn.x).max() < 1e-6  # KKT
    assert qn.steps < 0.5 * gn.steps  # measured: 11 against 28
