"""Derivatives of solutions (jaxplan.sensitivity) and of whole movements (jaxplan.differentiate),
against closed forms and central finite differences of full re-solves."""


import jax
import jax.numpy as jnp
import numpy as onp
import pytest

from jaxplan import problems as P
from jaxplan import sensitivity as S
from jaxplan.differentiate import differentiable, sensitivities
from jaxplan.ipopt import IpoptSolver
from jaxplan.nlp import Group, program


def _disc_fn(x, th):
    """min ‖x − a‖² s.t. r − ‖x‖² ≥ 0, θ = (a_1, a_2, r): outside the disc x* = a √r / ‖a‖."""
    return jnp.sum((x - th[:2]) ** 2), (jnp.stack([th[2] - jnp.sum(x**2)]),)


DISC = Group((0, 1), _disc_fn, ("disc",))


def _disc(lower=(-5.0, -5.0)):
    return lambda th: program(2, [DISC], th, jnp.asarray(lower), jnp.full(2, 5.0))


def _exact(th):
    return th[:2] / jnp.linalg.norm(th[:2]) * jnp.sqrt(th[2])


def test_active_row_closed_form_in_every_mode():
    f = S.differentiable(_disc(), IpoptSolver(), onp.zeros(2))
    th = jnp.array([2.0, 1.0, 1.5])
    want = jax.jacfwd(_exact)(th)
    assert onp.allclose(f(th), _exact(th), atol=1e-8)
    for jac in (jax.jacfwd(f)(th), jax.jacrev(f)(th), jax.jit(jax.jacfwd(f))(th)):
        assert onp.allclose(jac, want, atol=1e-7)
    g = jax.jit(jax.grad(lambda t: jnp.sum(f(t) ** 3)))(th)
    assert onp.allclose(g, jax.grad(lambda t: jnp.sum(_exact(t) ** 3))(th), atol=1e-6)
    lanes = jnp.stack([th, th * 1.2, th * 0.8])
    assert onp.allclose(jax.vmap(jax.jacfwd(f))(lanes), jax.vmap(jax.jacfwd(_exact))(lanes), atol=1e-6)


def test_derivative_at_a_known_solution_without_a_solve_in_every_mode():
    """sensitivity.at_solution: the value is the given solution, the tangent the implicit function
    theorem's; jit, jacrev and vmap over stacked programs and linearizations of distinct lanes."""
    pose = _disc()
    repose = lambda prog, th: pose(th)  # noqa: E731  (the disc's program is a function of θ alone)
    ths = [jnp.array([2.0, 1.0, 1.5]), jnp.array([-1.0, 3.0, 2.0]), jnp.array([0.5, -2.0, 0.7])]
    progs, lins = [], []
    for th in ths:
        sol, _ = IpoptSolver().solve(pose(th), onp.zeros(2))
        progs.append(pose(th))
        lins.append(S.linearization(progs[-1], sol))
    f = lambda th, prog, lin: S.at_solution(repose, th, prog, lin)  # noqa: E731
    for th, prog, lin in zip(ths, progs, lins):
        want = jax.jacfwd(_exact)(th)
        assert onp.allclose(f(th, prog, lin), _exact(th), atol=1e-8)
        for jac in (jax.jacfwd(f), jax.jacrev(f), jax.jit(jax.jacfwd(f))):
            assert onp.allclose(jac(th, prog, lin), want, atol=1e-7)
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)  # noqa: E731
    lanes = jax.jit(jax.vmap(jax.jacfwd(f)))(jnp.stack(ths), stack(progs), stack(lins))
    assert onp.allclose(lanes, jax.vmap(jax.jacfwd(_exact))(jnp.stack(ths)), atol=1e-7)


def test_active_bound_and_inactive_row():
    # x_2 ≥ 0.8 active: x_1 = √(r − 0.64) on the circle, dx_2 = 0
    f = S.differentiable(_disc((-5.0, 0.8)), IpoptSolver(), onp.zeros(2))
    th = jnp.array([2.0, 0.0, 1.0])
    assert onp.allclose(jax.jacfwd(f)(th), [[0.0, 0.0, 1 / (2 * 0.6)], [0.0, 0.0, 0.0]], atol=1e-7)
    # a inside the disc: the row is inactive and x* = a
    inner = jnp.array([0.3, 0.2, 1.0])
    assert onp.allclose(jax.jacfwd(f)(jnp.array([0.3, 0.9, 1.0])), [[1, 0, 0], [0, 1, 0]], atol=1e-7)
    assert onp.allclose(jax.jacfwd(S.differentiable(_disc(), IpoptSolver(), onp.zeros(2)))(inner),
                        [[1, 0, 0], [0, 1, 0]], atol=1e-7)


def test_weakly_active_row_warns_and_takes_the_inactive_branch():
    f = S.differentiable(_disc(), IpoptSolver(), onp.zeros(2))
    th = jnp.array([0.6, 0.8, 1.0])  # the unconstrained minimum lies on the circle: λ = 0, g = 0
    with pytest.warns(S.DegenerateWarning, match="weakly active"):
        J = jax.jacfwd(f)(th)
    assert onp.all(onp.isfinite(J)) and onp.allclose(J, [[1, 0, 0], [0, 1, 0]], atol=1e-6)


def test_failed_solve_raises_never_nan():
    f = S.differentiable(_disc((1.0, 1.0)), IpoptSolver(options={"max_iter": 50}), onp.ones(2))
    with pytest.raises(Exception, match="status"):  # r = 1 and x ≥ 1: infeasible
        jax.block_until_ready(f(jnp.array([2.0, 2.0, 1.0])))


def test_repose_refuses_unknown_parameters(task2):
    from jaxplan.tasks import TaskPlanner

    pl = TaskPlanner(task2, movements=1, dry=True)
    pl.plan()
    with pytest.raises(ValueError, match="T_approach"):
        P.repose(pl.posed[0].program, T_approach=0.5)
    with pytest.raises(ValueError, match="beta"):
        P.repose(pl.posed[-1].program, beta=1.0)


# --------------------------------------------------------------------------- the planner's problems


@pytest.fixture(scope="module")
def movement2(task2):
    """Task 2 planned to its second movement, differentiable in the parameters of movement 2."""
    return differentiable(task2, params=("t_b", "T", "gamma", "zeta_obs"), movement=2, samples=201)


def _fd(f, theta, name, h):
    up, down = dict(theta), dict(theta)
    up[name], down[name] = theta[name] + h, theta[name] - h
    return jax.tree_util.tree_map(lambda a, b: (onp.asarray(a) - onp.asarray(b)) / (2 * h), f(up), f(down))


def _rel(a, b):
    a, b = onp.asarray(a, float), onp.asarray(b, float)
    return float(onp.abs(a - b).max() / max(onp.abs(b).max(), 1e-300))


def _check_problems(mv, steps, problems, jac=None):
    """dx*/dp of `problems` (default: by jacfwd through the chain's re-solves; or `jac`, {problem:
    {parameter: dx*/dp}}) against central differences of re-solves."""
    theta = {k: jnp.asarray(v) for k, v in mv.nominal.items()}
    xs = lambda th: mv(th)["x"]  # noqa: E731
    jac = jax.jacfwd(xs)(theta) if jac is None else jac
    for name, h in steps.items():
        fd = _fd(xs, theta, name, h)
        for prob in problems:
            d = onp.asarray(jac[prob][name])
            if onp.abs(fd[prob]).max() > 1e-8:
                assert _rel(d, fd[prob]) <= 1e-4, (prob, name, _rel(d, fd[prob]))
            else:
                assert onp.abs(d).max() <= 1e-6, (prob, name)
    return jac


def test_final_posture_derivatives_against_re_solves(movement2):
    """P1a1 -> P1a2 (θ_ref chained), hand rows active: d/dβ, and ζ_obs (rows inactive: 0)."""
    jac = _check_problems(movement2.for_movement(1, ("beta", "zeta_obs")), {"beta": 1e-3, "zeta_obs": 1e-3},
                          ("P1a1", "P1a2"))
    assert onp.abs(onp.asarray(jac["P1a2"]["beta"])).max() > 1e-4


def _selected(o):
    """What the movement tests differentiate (one function: one compilation of the Jacobian)."""
    return {"tpr": o["right"]["time_to_peak_ratio"], "ldlj": o["left"]["log_dimensionless_jerk"],
            "lag": o["sync"]["peak_speed_lag"], "tp_r": o["right"]["time_to_peak_ratio"] * o["t"][-1], "x": o["x"]}


def test_bounce_derivatives_against_re_solves(movement2):
    """P2b, arm–arm rows active: d/dt_b, d/dζ_obs, d/dγ (through ψ = γ) at the planner's solutions
    (jacobian() at the nominal parameters: no re-solve; P1a's test covers the re-solving path); T
    does not enter its rows."""
    at = movement2.jacobian(outputs=_selected)[1]["x"]
    _check_problems(movement2, {"t_b": 1e-5, "gamma": 1e-3, "zeta_obs": 1e-3}, ("P2b",), jac=at)
    assert onp.abs(onp.asarray(at["P2b"]["gamma"])).max() > 1e-4
    assert onp.abs(onp.asarray(at["P2b"]["T"])).max() <= 1e-9


def test_weakly_active_bound_of_a_task_problem_warns(movement2):
    """P2a1 leaves a joint 3e-5 rad from its limit with a multiplier of 4e-7: a weakly active bound
    (its derivative is the free branch's, documented), reported."""
    with pytest.warns(S.DegenerateWarning, match="bounds of variables"):
        movement2.jacobian(outputs=_selected)


def test_movement_metric_derivatives_against_re_solves(movement2):
    """The library's derivative (jacobian() at the planner's solutions) against central differences
    of re-solved movements."""
    mv = movement2
    theta = {k: jnp.asarray(v) for k, v in mv.nominal.items()}
    values, jac = mv.jacobian(outputs=_selected)
    f = lambda th: _selected(mv(th))  # noqa: E731
    for out, name, h in (("tpr", "t_b", 1e-5), ("tp_r", "t_b", 1e-5), ("ldlj", "T", 1e-5), ("lag", "gamma", 1e-3),
                         ("lag", "T", 1e-5), ("ldlj", "t_b", 1e-5)):
        fd = float(_fd(f, theta, name, h)[out])
        ad = float(jac[out][name])
        # relative 1e-3; the absolute 1e-5 is the re-solves' noise (x to ~1e-11 over steps of 1e-5)
        assert abs(ad - fd) <= 1e-3 * abs(fd) + 1e-5, (out, name, ad, fd)
    # LDLJ and the time-to-peak ratio are dimensionless in time and P2b's rows do not depend on T
    assert abs(float(jac["ldlj"]["T"])) <= 1e-9 and abs(float(jac["tpr"]["T"])) <= 1e-9
    assert abs(float(jac["lag"]["gamma"])) > 1e-4 and abs(float(jac["tpr"]["t_b"])) > 1e-3
    assert abs(float(jac["tp_r"]["t_b"])) > 1e-3 and abs(float(jac["lag"]["T"])) > 1e-3


def test_known_optimum_bounce_derivative_comes_from_eq1_alone(task1):
    """Task 1's P1b is a known optimum (θ_b = θ_0, no active row): dθ_b/dp = 0, the bounce term
    vanishes, so d/dt_b of every metric is 0 and T only rescales time: d(peak speed)/dT = −v/T.
    Two cases (T = 1.2 and 1.6 s) differentiated together (`sensitivities`: one vmapped call) equal
    the closed form each."""
    mvs = [differentiable(task1, params=("t_b", "T"), movement=1, samples=101, overrides={"T": T})
           for T in (1.2, 1.6)]
    sel = lambda o: {"theta_b": o["theta_b"], "peak": o["right"]["peak_speed"],  # noqa: E731
                     "tpr": o["left"]["time_to_peak_ratio"]}
    both = sensitivities(mvs, sel)
    for mv, (values, jac) in zip(mvs, both):
        assert onp.allclose(values["theta_b"], mv.links[-1].program.data.boundary.theta_0, atol=1e-7)
        for name in ("t_b", "T"):
            assert onp.abs(onp.asarray(jac["theta_b"][name])).max() <= 1e-9
        assert abs(float(jac["peak"]["t_b"])) <= 1e-9 and abs(float(jac["tpr"]["t_b"])) <= 1e-9
        T = mv.nominal["T"]
        assert abs(float(jac["peak"]["T"]) + float(values["peak"]) / T) <= 1e-9 * float(values["peak"])
    assert abs(float(both[0][1]["peak"]["T"]) - float(both[1][1]["peak"]["T"])) > 1.0  # distinct lanes
