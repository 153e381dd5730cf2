"""Programs are values: new numbers (even the reach filter's choice) compile nothing new, and
programs of one layout stack into a batch whose vmapped evaluators equal the single results."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as onp
import pytest

from jaxplan import nlp
from jaxplan import problems as P
from jaxplan.scene import load_scene, rigid_move
from jaxplan.tasks import TaskPlanner

_POSED = {}


def posed(scene, key):
    """{name: Posed} of a dry plan of the first movement of `scene`."""
    if key not in _POSED:
        pl = TaskPlanner(scene, dry=True, movements=1)
        pl.plan()
        _POSED[key] = {b.name: b for b in pl.posed}
    return _POSED[key]


def _evaluate(p, x):
    jax.block_until_ready((nlp.values(p, x), nlp.first(p, x), nlp.hessian(p, x, onp.ones(p.m))))


def test_an_obstacle_leaving_an_arms_reach_compiles_nothing_new():
    scene = load_scene("task2")
    a = posed(scene, "task2")
    for b in a.values():
        _evaluate(b.program, b.x0)
    # RedColumn 600 mm further from the robot: out of the right arm's reach (reach filter), not the left's
    moved = rigid_move(scene, ["RedColumn"], (-600.0, 0.0, 0.0))
    before = nlp.compilations()
    b = posed(moved, "task2-moved")
    for name, p in b.items():
        _evaluate(p.program, p.x0)
    assert nlp.compilations() == before
    da, db = a["P1a1"].program.data.arms, b["P1a1"].program.data.arms
    assert not onp.array_equal(onp.asarray(da.obstacle_on), onp.asarray(db.obstacle_on))
    assert a["P1a1"].program.layout == b["P1a1"].program.layout
    # the slot the right arm no longer fills is off the row mask (and its rows are constant)
    assert int(onp.asarray(b["P1a1"].program.row_mask).sum()) == int(onp.asarray(a["P1a1"].program.row_mask).sum()) - 15


def test_sixteen_bounce_programs_stack_and_vmap_equals_single_results():
    base = posed(load_scene("task2"), "task2")["P1b"].program
    d, robot = base.data, base.data.robot
    N = len(d.taus)
    rng = onp.random.default_rng(3)
    programs, xs = [], []
    for i in range(16):
        bd = dataclasses.replace(d.boundary, T=jnp.asarray(rng.uniform(1.0, 2.0)),
                                 t_b=jnp.asarray(rng.uniform(0.3, 0.7)))
        di = dataclasses.replace(d, boundary=bd, eps_obs=jnp.full(N, rng.uniform(3.0, 8.0)),
                                 psi=jnp.full(N, rng.uniform(30.0, 60.0)))
        lo, hi = P.bounce_bounds(di, robot)
        p = P.bounce_program(di, lo, hi, N, onp.ones(N, bool))
        p = dataclasses.replace(p, row_mask=base.row_mask)  # the padded sample and schedule as posed
        programs.append(p)
        lo, hi = onp.asarray(lo), onp.asarray(hi)
        xs.append(lo + (hi - lo) * rng.uniform(0.3, 0.7, p.n))
    assert len({p.layout for p in programs}) == 1
    assert onp.ptp([onp.asarray(p.lower) for p in programs], axis=0).max() > 0  # bounds follow T, t_b
    before = nlp.compilations()
    singles = [jax.block_until_ready(nlp.first(p, x)) for p, x in zip(programs, xs)]
    hess = [nlp.hessian(p, x, onp.linspace(0, 1, p.m)) for p, x in zip(programs, xs)]
    assert nlp.compilations() - before <= 2  # at most one per evaluator, for all 16
    batch, X = nlp.stack(programs), jnp.asarray(onp.stack(xs))
    traces = []  # one trace each for the 16 lanes (counted in Python: a jit's C++ cache size is not
    # always filled, once seen as 0 after a call in a fresh clone's full run)

    def traced(fn):
        return lambda *a: traces.append(fn) or fn(*a)

    first = jax.jit(jax.vmap(traced(nlp.first_order)))
    lagr = jax.jit(jax.vmap(traced(nlp.lagrangian_hessian), in_axes=(0, 0, None, None)))
    f, grad, g, J = first(batch, X)
    H = lagr(batch, X, jnp.linspace(0, 1, batch.m), 1.0)
    assert traces == [nlp.first_order, nlp.lagrangian_hessian]
    for i, (fi, gi, ri, Ji) in enumerate(singles):
        for u, v in ((f[i], fi), (grad[i], gi), (g[i], ri), (J[i], Ji), (H[i], hess[i])):
            u, v = onp.asarray(u), onp.asarray(v)  # batched sums may round in another order
            assert onp.abs(u - v).max() <= 1e-12 * onp.abs(v).max() + 1e-9, onp.abs(u - v).max()
    with pytest.raises(ValueError, match="one layout"):
        nlp.stack([programs[0], posed(load_scene("task2"), "task2")["P1a1"].program])


def _warm_up_fn(x, data):
    return jnp.sum((x - data) ** 2), (x[:1] * x[1:2] - 1.0,)


def test_warm_up_compiles_once_per_shape_and_then_evaluates_nothing(monkeypatch):
    p = nlp.program(2, [nlp.Group((0, 1), _warm_up_fn, ("c",))], jnp.asarray([0.5, 0.5]), -onp.ones(2), onp.ones(2))
    first = nlp.warm_up(p, onp.zeros(2))
    assert first > 0.0  # a new layout: analyzed and its evaluators compiled
    q = dataclasses.replace(p, data=jnp.asarray([0.1, 0.9]))  # other numbers, the same shapes
    monkeypatch.setattr(nlp, "values", lambda *a: pytest.fail("warm_up evaluated a warm program"))
    assert nlp.warm_up(q, onp.ones(2)) == 0.0
