"""The pure-JAX interior-point method (jaxplan.ipm): known optima, multipliers, lanes of a batch,
statuses instead of exceptions, and agreement with IPOPT on the planner's problems (Task 1's first
movement; all 17 problems in benchmarks/ipm_agreement.py)."""

import jax
import jax.numpy as jnp
import numpy as onp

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


def test_hs071_optimum_as_ipopt():
    sol = ipm.solve_jit(_hs071(), jnp.array([1.0, 5.0, 5.0, 1.0]))
    ip, _ = IpoptSolver().solve(_hs071(), onp.array([1.0, 5.0, 5.0, 1.0]))
    for x, f in ((onp.asarray(sol.x), float(sol.f)), (ip.x, ip.f)):
        assert onp.allclose(x, [1.0, 4.74299963, 3.82114998, 1.37940829], atol=1e-6)
        assert abs(f - 17.0140173) < 1e-6
    assert int(sol.status) == 0 and float(sol.max_violation) < 1e-8
    assert onp.allclose(sol.mult_g, ip.mult_g, rtol=1e-5, atol=1e-8)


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


def test_non_finite_values_are_a_status():
    def fn(x, data):
        return jnp.sum(jnp.log(x - 2.0)), (x + 10.0,)  # log of a negative number at x0 = 1

    p = program(1, [Group((0,), fn, ("c",))], jnp.zeros(0), [-5.0], [5.0])
    sol = ipm.solve_jit(p, jnp.array([1.0]))
    assert int(sol.status) == -13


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
