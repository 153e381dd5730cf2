"""The pure-JAX interior-point method (jaxplan.ipm): known optima, multipliers, lanes of a batch,
statuses instead of exceptions, and agreement with IPOPT on the planner's problems (Task 1's first
movement; all 17 problems in benchmarks/ipm_agreement.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as onp
import pytest

from jaxplan import ipm, nlp
from jaxplan.ipopt import IpoptSolver
from jaxplan.nlp import Group, program


def _hs071():
    """HS071 with its equality Σx² = 40 as Σx² ≤ 40 (the equality's multiplier has that sign, so the
    optimum is the same; the planner's programs have inequality rows only)."""
    def fn(x, data):
        f = x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2]
        return f, (jnp.stack([x[0] * x[1] * x[2] * x[3] - 25.0]), jnp.stack([40.0 - jnp.sum(x**2)]))

    return program(4, [Group((0, 1, 2, 3), fn, ("product", "sphere"))], jnp.zeros(0), onp.ones(4), 5 * onp.ones(4))


def test_both_multiplier_starts_reach_the_hs071_optimum_and_a_bad_one_is_refused():
    for method in ("constant", "mu-based"):
        sol = ipm.solve_jit(_hs071(), jnp.array([1.0, 5.0, 5.0, 1.0]), ipm.IpmConfig(bound_mult_init_method=method))
        assert int(sol.status) == 0 and abs(float(sol.f) - 17.0140173) < 1e-6, method
    try:
        ipm.IpmConfig(bound_mult_init_method="centred")
    except ValueError as e:
        assert "bound_mult_init_method" in str(e) and "'constant' or 'mu-based'" in str(e)
    else:
        raise AssertionError("an unknown bound_mult_init_method was accepted")


def test_hs071_optimum_as_ipopt():
    sol = ipm.solve_jit(_hs071(), jnp.array([1.0, 5.0, 5.0, 1.0]))
    ip, _ = IpoptSolver().solve(_hs071(), onp.array([1.0, 5.0, 5.0, 1.0]))
    for x, f in ((onp.asarray(sol.x), float(sol.f)), (ip.x, ip.f)):
        assert onp.allclose(x, [1.0, 4.74299963, 3.82114998, 1.37940829], atol=1e-6)
        assert abs(f - 17.0140173) < 1e-6
    assert int(sol.status) == 0 and float(sol.max_violation) < 1e-8
    assert onp.allclose(sol.mult_g, ip.mult_g, rtol=1e-5, atol=1e-8)


def test_least_squares_row_multipliers_minimize_the_dual_infeasibility():
    """IPOPT's start estimate y = argmin ‖q − J̃ᵀy‖² + ‖y − z‖² (n × n form) against numpy's
    least squares of the stacked system; a largest |y| above the cap gives y = 0."""
    rng = onp.random.default_rng(0)
    Jt, q, z = rng.normal(size=(9, 4)), rng.normal(size=4), rng.uniform(0.5, 2.0, 9)
    y = onp.asarray(ipm._least_squares_multipliers(jnp.asarray(q), jnp.asarray(Jt), jnp.asarray(z), 1e3))
    ref = onp.linalg.lstsq(onp.vstack([Jt.T, onp.eye(9)]), onp.concatenate([q, z]), rcond=None)[0]
    assert onp.allclose(y, ref, atol=1e-12)
    big = ipm._least_squares_multipliers(jnp.asarray(1e6 * q), jnp.asarray(Jt), jnp.asarray(z), 1e3)
    assert onp.all(onp.asarray(big) == 0.0)


def test_a_start_at_the_optimum_begins_near_its_multipliers():
    """From HS071's optimum (a primal start, every slack and bound multiplier 1 as IPOPT's constant
    start), the least-squares row multipliers are within 25 % of the optimal ones (measured: 6 % and
    21 %; the constant start's 1 is 81 % and 519 % off), and the method stops within a few iterations."""
    p = _hs071()
    x_star = jnp.array([1.0, 4.74299963, 3.82114998, 1.37940829])
    cfg = ipm.IpmConfig(mu_init=1e-8, bound_push=1e-8, bound_frac=1e-8)
    st = ipm.init_state(ipm.relaxed(p, cfg.bound_relax_factor), ipm.make_start(p, x_star, cfg), cfg)
    assert onp.all(onp.asarray(st.z) == 1.0) and onp.all(onp.asarray(st.zl) == 1.0)
    ip, _ = IpoptSolver().solve(p, onp.asarray(x_star))
    assert onp.allclose(onp.asarray(st.y) * onp.asarray(p.row_scale), ip.mult_g, rtol=0.25)
    sol = ipm.solve_jit(p, x_star, cfg)
    assert int(sol.status) == 0 and int(sol.iterations) <= 5 and abs(float(sol.f) - 17.0140173) < 1e-6


def _shifted_fn(x, lo):
    return jnp.sum((x - 1.0) ** 2), (x - lo,)


def _shifted(lower):
    """min Σ (x − 1)² s.t. x − lower ≥ 0, −5 ≤ x ≤ 5, one variable; `lower` is the data."""
    return program(1, [Group((0,), _shifted_fn, ("c",))], jnp.asarray([lower]), [-5.0], [5.0])


def test_active_row_and_its_multiplier():
    sol = ipm.solve_jit(_shifted(2.0), jnp.array([0.0]))
    assert int(sol.status) == 0 and abs(float(sol.x[0]) - 2.0) < 1e-7
    assert abs(float(sol.mult_g[0]) - 2.0) < 1e-6  # ∇f = λ∇g: 2(x − 1) = λ
    ip, _ = IpoptSolver().solve(_shifted(2.0), onp.array([0.0]))
    assert abs(float(sol.mult_g[0]) - ip.mult_g[0]) < 1e-6  # one multiplier convention


def test_a_solutions_f_and_g_are_those_at_its_x_however_the_lane_ended():
    """`solution` takes f and g from the state where its last evaluation was at x (a lane that
    stopped at a test, or at a start that passed the first one) and evaluates them where not (the
    iteration limit: x moved after its evaluation): both equal nlp.values at the Solution's x (a
    start that passes the first test: the test below)."""
    p = _hs071()
    cases = {"optimal": ipm.IpmConfig(), "iteration limit": ipm.IpmConfig(max_iter=3)}
    for name, cfg in cases.items():
        sol = ipm.solve_jit(p, jnp.array([1.0, 5.0, 5.0, 1.0]), cfg)
        st = jax.jit(lambda x: ipm.solve_state(p, ipm.make_start(p, x, cfg), cfg))(jnp.array([1.0, 5.0, 5.0, 1.0]))
        assert bool(st.at_x) == (name == "optimal"), name
        f, g = nlp.values(p, sol.x)
        onp.testing.assert_allclose(float(sol.f), float(f), rtol=1e-14, err_msg=name)
        onp.testing.assert_allclose(onp.asarray(sol.g), onp.asarray(g), rtol=1e-14, atol=1e-12, err_msg=name)


def test_lanes_of_a_batch_equal_single_solves_and_fail_alone():
    lowers = [-1.0, 0.5, 2.0, 3.0, 7.0]  # 7: infeasible within x ≤ 5
    programs = [_shifted(v) for v in lowers]
    batch = nlp.stack(programs)
    x0 = jnp.zeros((len(lowers), 1))
    cfg = ipm.IpmConfig(max_iter=60)
    sols = jax.jit(jax.vmap(lambda p, x: ipm.solve(p, x, cfg)))(batch, x0)
    for i, p in enumerate(programs):
        one = ipm.solve_jit(p, x0[i], cfg)
        assert int(sols.status[i]) == int(one.status)
        assert onp.allclose(sols.x[i], one.x, atol=1e-9)
    assert [int(s) for s in sols.status[:4]] == [0, 0, 0, 0]
    assert onp.allclose(sols.x[:4, 0], [1.0, 1.0, 2.0, 3.0], atol=1e-7)
    assert int(sols.status[4]) not in (0, 1) and float(sols.max_violation[4]) > 1.0  # a status, no exception


def test_compacted_lanes_with_short_segments_equal_single_solves():
    """solve_lanes advances the running lanes 2, 4, 8, … iterations per call (segment_limit) and
    drops the stopped ones: each lane's result is its single solve's, whatever the segments."""
    assert [ipm.segment_limit(it, 40) for it in (0, 2, 4, 8, 32, 64, 104)] == [2, 4, 8, 16, 64, 104, 144]
    assert ipm.segment_limit(0, 1) == 1
    lowers = [-1.0, 0.5, 2.0, 3.0, 7.0]
    programs = [_shifted(v) for v in lowers]
    cfg = ipm.IpmConfig(max_iter=60)
    starts = [ipm.make_start(p, jnp.zeros(1), cfg) for p in programs]
    for segment, width in ((1, None), (3, None), (40, None), (3, 2), (40, 1)):
        sols = ipm.solve_lanes(programs, starts, cfg, segment, width)
        for i, p in enumerate(programs):
            one = ipm.solve_jit(p, jnp.zeros(1), cfg)
            assert int(sols.status[i]) == int(one.status) and int(sols.iterations[i]) == int(one.iterations)
            assert onp.allclose(sols.x[i], one.x, atol=1e-9)


def test_lanes_one_after_another_run_to_their_end_in_one_call_and_padding_lanes_take_no_iteration(monkeypatch):
    """With vector width 1 (the CPU default), solve_lanes solves every lane (init, iterations to
    max_iter, Solution) in one compiled call (solve_batch: lax.map, each lane unbatched), and the lanes
    that pad the batch to its bucket are given no iteration; the results are the single solves'."""
    programs = [_shifted(v) for v in (-1.0, 0.5, 2.0)]  # 3 lanes, padded to 4
    cfg = ipm.IpmConfig(max_iter=60)
    starts = [ipm.make_start(p, jnp.zeros(1), cfg) for p in programs]
    calls, other = [], []
    whole = ipm.solve_batch

    def spy(P, S, limits, cfg_):
        out = whole(P, S, limits, cfg_)
        calls.append((onp.array(limits), onp.array(out.iterations)))
        return out

    monkeypatch.setattr(ipm, "solve_batch", spy)
    for name in ("init_batch", "advance_batch", "finish_batch"):
        monkeypatch.setattr(ipm, name, lambda *a, name=name: other.append(name))
    sols = ipm.solve_lanes(programs, starts, cfg, 2, 1)
    assert len(calls) == 1 and not other
    limits, its = calls[0]
    assert limits.tolist() == [60, 60, 60, 0] and int(its[3]) == 0
    for i, p in enumerate(programs):
        one = ipm.solve_jit(p, jnp.zeros(1), cfg)
        assert int(sols.status[i]) == int(one.status) == 0 and int(sols.iterations[i]) == int(one.iterations)
        assert onp.allclose(sols.x[i], one.x, atol=1e-9)


def test_bad_ipm_solver_options_are_refused():
    import pytest

    for kwargs, msg in (({"max_lanes": 0}, "max_lanes = 0"), ({"segment": 2.5}, "segment = 2.5"),
                        ({"max_lanes": True}, "max_lanes = True"), ({"vector_lanes": 0}, "vector_lanes = 0"),
                        ({"vector_lanes": "all"}, "vector_lanes = 'all'")):
        with pytest.raises(ValueError, match=msg + ": expected an integer >= 1"):
            ipm.IpmSolver(**kwargs)
    with pytest.raises(ValueError, match="segment = 0: expected an integer >= 1"):  # before any work
        ipm.solve_lanes([_shifted(1.0)], [None], ipm.IpmConfig(), 0)
    with pytest.raises(ValueError, match="width = 0: expected an integer >= 1"):
        ipm.solve_lanes([_shifted(1.0)], [None], ipm.IpmConfig(), 40, 0)
    cpu = jax.default_backend() == "cpu"
    assert ipm.IpmSolver().vector_lanes == (1 if cpu else None)
    assert ipm.IpmSolver(vector_lanes=None).vector_lanes is None


def test_non_finite_values_are_a_status():
    def fn(x, data):
        return jnp.sum(jnp.log(x - 2.0)), (x + 10.0,)  # log of a negative number at x0 = 1

    p = program(1, [Group((0,), fn, ("c",))], jnp.zeros(0), [-5.0], [5.0])
    sol = ipm.solve_jit(p, jnp.array([1.0]))
    assert int(sol.status) == -13


def _discs_fn(x, c):
    """min (x₀ − 5)² + x₁² outside two unit discs centred at c[0] and c[1] (c (2, 2) is the data)."""
    f = (x[0] - 5.0) ** 2 + x[1] ** 2
    return f, (jnp.sum((x - c[0]) ** 2) - 1.0, jnp.sum((x - c[1]) ** 2) - 1.0)


def _discs(centres):
    return program(2, [Group((0, 1), _discs_fn, ("a", "b"))], jnp.asarray(centres, jnp.float64), [-10.0, -10.0],
                   [10.0, 10.0])


WARM = ipm.IpmConfig(mu_init=1e-3, bound_push=1e-6, bound_frac=1e-6)


def test_restoration_leaves_an_infeasible_start():
    """Started inside both discs, the Newton step is too long to pass the filter at any step length
    above IPOPT's α_min (without a restoration phase the method stalled here at iteration 0); the
    restoration phase finds a feasible point and the method ends at IPOPT's optimum (5, 0)."""
    p, x0 = _discs([[1.0, 0.0], [1.2, 0.1]]), jnp.array([1.1, 0.05])
    st = jax.jit(lambda p, x: ipm.solve_state(p, ipm.make_start(p, x, WARM), WARM))(p, x0)
    sol = ipm.solution(p, st)
    assert int(sol.status) == 0 and int(st.resto_iter) > 0 and not bool(st.resto)
    ip, _ = IpoptSolver().solve(p, onp.asarray(x0))
    assert ip.status == 0 and onp.allclose(sol.x, ip.x, atol=1e-6) and onp.allclose(sol.x, [5.0, 0.0], atol=1e-6)


def test_infeasible_rows_are_status_2():
    """Inside the unit disc and outside the disc of radius 2: restoration converges to a point of
    local infeasibility, status 2, as IPOPT's."""
    def fn(x, data):
        return jnp.sum(x ** 2), (1.0 - jnp.sum(x ** 2), jnp.sum(x ** 2) - 4.0)

    p = program(2, [Group((0, 1), fn, ("in", "out"))], jnp.zeros(0), [-10.0, -10.0], [10.0, 10.0])
    sol = ipm.solve_jit(p, jnp.array([0.5, 0.5]), WARM)
    ip, _ = IpoptSolver().solve(p, onp.array([0.5, 0.5]))
    assert int(sol.status) == 2 == ip.status and float(sol.max_violation) > 1.0


def test_lanes_in_and_out_of_restoration_equal_single_solves():
    """Lanes of one batch that need restoration and lanes that do not: each equals its own solve."""
    cases = [([[1.0, 0.0], [1.2, 0.1]], [1.1, 0.05]), ([[1.0, 0.0], [1.2, 0.1]], [3.0, 1.0]),
             ([[4.0, 0.0], [4.5, -0.2]], [4.2, 0.0]), ([[-1.0, 0.0], [-1.0, 1.0]], [0.5, 0.5])]
    programs = [_discs(c) for c, _ in cases]
    x0 = jnp.asarray([x for _, x in cases])
    run = jax.jit(jax.vmap(lambda p, x: ipm.solve_state(p, ipm.make_start(p, x, WARM), WARM)))
    states = run(nlp.stack(programs), x0)
    assert int(states.resto_iter[0]) > 0 and int(states.resto_iter[1]) == 0
    for i, p in enumerate(programs):
        one = ipm.solve_state(p, ipm.make_start(p, x0[i], WARM), WARM)
        assert int(states.status[i]) == int(one.status) == 0
        assert int(states.resto_iter[i]) == int(one.resto_iter)
        assert onp.allclose(states.x[i], one.x, atol=1e-9)


def test_start_with_resto_begins_in_restoration_only_where_a_row_is_violated():
    """IpmConfig.start_with_resto (IPOPT's option of that name): started inside both discs (both rows
    violated) the initial state is restoration's, with no iteration counted, and the method ends at
    the optimum (5, 0) that it and IPOPT with start_with_resto reach; from (3, 1), where the rows
    hold, the initial state and the whole solve are those without the option. Through IpmSolver the
    option is a lane's value (one compiled loop for lanes with and without it). A non-boolean value is
    refused."""
    p = _discs([[1.0, 0.0], [1.2, 0.1]])
    cfg = dataclasses.replace(WARM, start_with_resto=True)
    solve = jax.jit(lambda x, c: ipm.solve_state(p, ipm.make_start(p, x, c), c), static_argnums=1)
    for x0, violated in (([1.1, 0.05], True), ([3.0, 1.0], False)):
        x0 = jnp.asarray(x0)
        init = ipm.init_state(ipm.relaxed(p, cfg.bound_relax_factor), ipm.make_start(p, x0, cfg), cfg)
        assert bool(init.resto) is violated and int(init.it) == 0
        st, plain = solve(x0, cfg), solve(x0, WARM)
        assert int(st.status) == 0 and onp.allclose(st.x, [5.0, 0.0], atol=1e-6)
        if violated:
            assert int(st.resto_iter) > 0
        else:
            assert int(st.it) == int(plain.it) and onp.array_equal(st.x, plain.x)
    ip, _ = IpoptSolver().solve(p, onp.array([1.1, 0.05]), warm={"start_with_resto": "yes"})
    assert ip.status == 0 and onp.allclose(ip.x, [5.0, 0.0], atol=1e-6)
    solver = ipm.IpmSolver(ipm.IpmConfig())
    x_in = onp.array([1.1, 0.05])
    warm = {"mu_init": 1e-3, "bound_push": 1e-6, "bound_frac": 1e-6}
    (a, _), (b, _) = solver.solve_many([(p, x_in, None, {**warm, "start_with_resto": True}), (p, x_in, None, warm)])
    resto = dataclasses.replace(ipm.IpmConfig(), **warm, start_with_resto=True)
    alone = ipm.solution(p, solve(jnp.asarray(x_in), resto))
    assert int(a.status) == int(b.status) == 0 and int(a.iterations) == int(alone.iterations)
    onp.testing.assert_allclose(a.x, alone.x, atol=1e-9)
    with pytest.raises(ValueError, match="start_with_resto = 'yes': expected True or False"):
        ipm.IpmConfig(start_with_resto="yes")


def test_planner_on_the_ipm_agrees_with_ipopt_on_task1_movement_1():
    """TaskPlanner(solver="ipm"): the same strategies (IK start, screening, known optimum) over the
    JAX solver; the plan is solved and verified, with IPOPT's objectives."""
    from jaxplan.tasks import plan_task

    a = plan_task("task1", movements=1, solver="ipm")
    b = plan_task("task1", movements=1)
    assert a.all_solved and a.verification["passed"], a.verification["failures"]
    assert a.params["solver"] == "IpmSolver"
    for ra, rb in zip(a.problems, b.problems):
        assert ra.name == rb.name and ra.status in (0, 1)
        assert abs(ra.objective - rb.objective) <= 1e-6 * max(1.0, abs(rb.objective)), (ra.name, ra.objective,
                                                                                       rb.objective)
        assert onp.abs(ra.x - rb.x).max() <= 1e-4, ra.name


def test_a_primal_dual_start_at_a_kkt_point_with_an_active_bound_stops_there():
    """min 0.01((x_1 + 1)² + (x_2 − 0.5)²), 0 ≤ x ≤ 1, x_1 + x_2 ≤ 5: the optimum (0, 0.5) has x_1 at its
    lower bound with multiplier 0.02. A primal–dual start there (IpmSolver.primal_dual_options) with
    that bound multiplier passes the first test (0 iterations); without it (the bound's start then
    mult_push·μ/gap) the dual infeasibility 0.02 needs steps to the same point."""
    def fn(x, data):
        return 0.01 * ((x[0] + 1.0) ** 2 + (x[1] - 0.5) ** 2), (jnp.stack([5.0 - x[0] - x[1]]),)

    p = program(2, [Group((0, 1), fn, ("sum",))], jnp.zeros(0), onp.zeros(2), onp.ones(2))
    cfg = ipm.IpmSolver().run_config(ipm.IpmSolver.primal_dual_options)
    x, z = onp.array([0.0, 0.5]), onp.zeros(1)
    with_bound = ipm.solve_from(p, ipm.make_start(p, x, cfg, None, z, onp.array([0.02, 0.0]), onp.zeros(2)), cfg)
    without = ipm.solve_from(p, ipm.make_start(p, x, cfg, None, z), cfg)
    assert int(with_bound.status) == 0 and int(with_bound.iterations) == 0
    assert abs(float(with_bound.mult_lower[0]) - 0.02) < 1e-12
    assert int(without.status) == 0 and int(without.iterations) > 0
    assert onp.abs(onp.asarray(without.x) - x).max() < 1e-6 and abs(float(without.mult_lower[0]) - 0.02) < 1e-6


def test_a_start_that_passes_the_first_test_stops_in_init_state_and_solve_lanes_does_not_iterate_it(monkeypatch):
    """init_state applies iteration 0's stopping test: at the KKT point of the test above (with its
    bound multiplier) the state is optimal at iteration 0 with the error the iteration would find;
    solve_lanes then calls no iteration for it (a batch of it alone), and in a batch with a lane
    that needs steps both lanes end as their solve_from."""
    def fn(x, data):
        return 0.01 * ((x[0] + 1.0) ** 2 + (x[1] - 0.5) ** 2), (jnp.stack([5.0 - x[0] - x[1]]),)

    p = program(2, [Group((0, 1), fn, ("sum",))], jnp.zeros(0), onp.zeros(2), onp.ones(2))
    cfg = ipm.IpmSolver().run_config(ipm.IpmSolver.primal_dual_options)
    x, z = onp.array([0.0, 0.5]), onp.zeros(1)
    at_kkt = ipm.make_start(p, x, cfg, None, z, onp.array([0.02, 0.0]), onp.zeros(2))
    away = ipm.make_start(p, x, cfg, None, z)
    q = ipm.relaxed(p, cfg.bound_relax_factor)
    st, st_away = ipm.init_state(q, at_kkt, cfg), ipm.init_state(q, away, cfg)
    assert int(st.status) == 0 and int(st.it) == 0 and float(st.error) <= cfg.tol
    assert int(st_away.status) == ipm.RUNNING and float(st_away.error) > cfg.tol
    stepped = ipm._iteration(q, dataclasses.replace(st, status=jnp.asarray(ipm.RUNNING)), cfg)
    assert int(stepped.status) == 0 and float(stepped.error) == float(st.error)  # the same test
    calls = []
    advance = ipm.advance_batch
    monkeypatch.setattr(ipm, "advance_batch", lambda *a: calls.append(1) or advance(*a))
    alone = ipm.solve_lanes([p], [at_kkt], cfg)
    assert not calls and int(alone.status[0]) == 0 and int(alone.iterations[0]) == 0
    one = ipm.solve_lanes([p], [at_kkt], cfg, 40, 1)  # in one call: still no iteration
    assert int(one.status[0]) == 0 and int(one.iterations[0]) == 0
    assert bool(st.at_x)  # its Solution's f and g are init_state's, those at its x
    f, g = nlp.values(p, one.x[0])
    onp.testing.assert_allclose([one.f[0], *one.g[0]], [float(f), *onp.asarray(g)], rtol=1e-15)
    both = ipm.solve_lanes([p, p], [at_kkt, away], cfg)
    assert calls
    for k, start in enumerate((at_kkt, away)):
        one = ipm.solve_from(p, start, cfg)
        assert int(both.status[k]) == int(one.status) and int(both.iterations[k]) == int(one.iterations)
        onp.testing.assert_allclose(both.x[k], onp.asarray(one.x), atol=1e-10)


def test_the_running_code_is_no_status():
    """A lane that stops with any status leaves the loop: RUNNING is none of solution.STATUS (it had
    been −2, restoration failed, which then never stopped a lane)."""
    from jaxplan.solution import STATUS

    assert ipm.RUNNING not in STATUS


def _eight_discs_fn(z, centres):
    return jnp.sum((z - 1.0) ** 2), (jnp.sum((z[None, :] - centres) ** 2, axis=1) - 0.25,)


def _eight_discs_subset(z, centres, rows):
    f, (g,) = _eight_discs_fn(z, centres)
    return f, g[rows]


def test_the_top_rows_hessian_is_the_exact_one_of_those_rows_and_the_ipm_reaches_the_same_optimum():
    """nlp.lagrangian_hessian(rows=K) on a group with a subset: the exact Hessian (checked against
    finite differences of the exact gradient) of σf + Σ λ_i g_i over the K rows of largest |λ|,
    equal to the full one when only those λ are nonzero; the IPM with IpmConfig(hessian_rows=2)
    ends at the exact-Hessian optimum (min (x − 1)² outside 8 discs of radius 0.5)."""
    rng = onp.random.default_rng(3)
    centres = rng.uniform(-1.0, 2.0, size=(8, 2))
    p = program(2, [Group((0, 1), _eight_discs_fn, ("disc",), subset=_eight_discs_subset)], jnp.asarray(centres),
                -3.0 * onp.ones(2), 3.0 * onp.ones(2))
    x = jnp.asarray([0.3, -0.2])
    lam = jnp.asarray(rng.uniform(0.1, 1.0, 8))
    top = onp.argsort(-onp.abs(onp.asarray(lam)))[:3]
    only = jnp.zeros(8).at[top].set(lam[top])
    H3 = onp.asarray(nlp.lagrangian_hessian(p, x, lam, 0.7, 3))
    onp.testing.assert_allclose(H3, onp.asarray(nlp.lagrangian_hessian(p, x, only, 0.7)), atol=1e-12)
    onp.testing.assert_allclose(onp.asarray(nlp.lagrangian_hessian(p, x, only, 0.7, 3)), H3, atol=1e-12)
    assert onp.abs(H3 - onp.asarray(nlp.lagrangian_hessian(p, x, lam, 0.7))).max() > 1e-3  # the others left out

    def grad(v):  # ∇(σf + Σ λ_i g_i) of the top rows, exact
        _, gf, _, J = nlp.first_order(p, v)
        return 0.7 * gf + J.T @ only

    h = 1e-6
    fd = onp.stack([(onp.asarray(grad(x + h * e)) - onp.asarray(grad(x - h * e))) / (2 * h) for e in jnp.eye(2)])
    onp.testing.assert_allclose(H3, fd, atol=1e-6)
    exact = ipm.solve_jit(p, x, ipm.IpmConfig())
    cheap = ipm.solve_jit(p, x, ipm.IpmConfig(hessian_rows=2))
    assert int(exact.status) == 0 and int(cheap.status) == 0
    onp.testing.assert_allclose(onp.asarray(cheap.x), onp.asarray(exact.x), atol=1e-6)
    try:
        ipm.IpmConfig(hessian_rows=0)
    except ValueError as err:
        assert "hessian_rows" in str(err)
    else:
        raise AssertionError("hessian_rows = 0 accepted")


def test_restoration_takes_the_exact_hessian_where_resto_exact_hessian_is_set():
    """IpmConfig(hessian_rows=2, resto_exact_hessian=True) on the eight discs, started in restoration
    inside two of them: its iterates while in restoration, and the first one after, are the exact
    Hessian's (every row's terms; those of hessian_rows=2 alone differ there), and it ends at the same
    optimum. nlp.top_rows_leave_out says where the top rows leave terms out (a group with a subset
    and more rows than K); a non-boolean value is refused."""
    rng = onp.random.default_rng(3)
    centres = rng.uniform(-1.0, 2.0, size=(8, 2))
    p = program(2, [Group((0, 1), _eight_discs_fn, ("disc",), subset=_eight_discs_subset)], jnp.asarray(centres),
                -3.0 * onp.ones(2), 3.0 * onp.ones(2))
    assert nlp.top_rows_leave_out(p.layout, 2) and not nlp.top_rows_leave_out(p.layout, 8)
    assert not nlp.top_rows_leave_out(p.layout, None)
    x0 = jnp.asarray([0.5, 0.5])
    assert int(onp.sum(onp.sum((onp.asarray(x0) - centres) ** 2, axis=1) < 0.25)) == 2
    step = jax.jit(lambda st, limit, cfg: ipm._run(p, st, limit, cfg), static_argnums=2)

    def iterates(cfg):
        st = ipm.init_state(ipm.relaxed(p, cfg.bound_relax_factor), ipm.make_start(p, x0, cfg), cfg)
        out = [(onp.asarray(st.x), bool(st.resto))]
        while int(st.status) == ipm.RUNNING and int(st.it) < 100:
            st = step(st, int(st.it) + 1, cfg)
            out.append((onp.asarray(st.x), bool(st.resto)))
        return out, int(st.status)

    (exact, s_e), (both, s_b), (top, s_t) = (iterates(ipm.IpmConfig(start_with_resto=True, **k)) for k in (
        {}, {"hessian_rows": 2, "resto_exact_hessian": True}, {"hessian_rows": 2}))
    k = next(i for i, (_, resto) in enumerate(exact) if not resto)  # the first iterate out of restoration
    assert k >= 1 and exact[0][1] and both[0][1]
    for a, b in zip(exact[:k + 1], both[:k + 1]):
        onp.testing.assert_allclose(b[0], a[0], rtol=0, atol=1e-12)
    assert max(onp.abs(a[0] - b[0]).max() for a, b in zip(exact[:k + 1], top[:k + 1])) > 1e-5
    assert s_e == s_b == s_t == 0
    onp.testing.assert_allclose(both[-1][0], exact[-1][0], atol=1e-6)
    with pytest.raises(ValueError, match="resto_exact_hessian = 1: expected True or False"):
        ipm.IpmConfig(resto_exact_hessian=1)
