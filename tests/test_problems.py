"""Derivatives handed to IPOPT, on every problem of both tasks, against central finite differences."""

import dataclasses

import jax.numpy as jnp
import numpy as onp
import pytest
from helpers import central_jacobian, relative_error

from jaxplan import ipopt
from jaxplan import problems as P
from jaxplan.tasks import TaskPlanner

_PLANNERS = {}


def built(task):
    if task not in _PLANNERS:
        pl = TaskPlanner(task, dry=True)
        pl.plan()
        _PLANNERS[task] = pl
    return {b[0]: b for b in _PLANNERS[task].built}


CASES = [("task1", n) for n in ("P1a1", "P1a2", "P1b", "P2a1", "P2a2", "P2b", "P3a1", "P3b")] + [
    ("task2", n) for n in ("P1a1", "P1a2", "P1b", "P2a1", "P2a2", "P2a3", "P2b", "P3a1", "P3b")]


@pytest.mark.parametrize("task,name", CASES)
def test_derivatives_match_finite_differences(task, name):
    b = built(task)[name]
    nlp, d, x0, lo, hi = b.nlp, b.data, b.x0, b.lo, b.hi
    rng = onp.random.default_rng(abs(hash(name)) % 1000)
    # a point between the initial guess and a random point inside the bounds
    x = onp.clip(x0 + 0.3 * (lo + (hi - lo) * rng.random(nlp.n) - x0), lo, hi)
    f, grad, g, _ = nlp.first(x, d)
    gfd = central_jacobian(lambda z: onp.asarray(nlp.values(z, d)[0])[None], x)[0]
    assert relative_error(grad, gfd) <= 1e-6
    J = nlp.dense_jacobian(x, d)
    Jfd = central_jacobian(lambda z: onp.asarray(nlp.values(z, d)[1]), x)
    for fam, ranges in nlp.structure.family_slices.items():
        rows = onp.concatenate([onp.arange(a, b) for a, b in ranges])
        if rows.size:
            err = relative_error(J[rows], Jfd[rows])
            assert err <= 1e-6, f"{task} {name} {fam}: relative error {err:.3g}"
    # the dense Jacobian of the least-distance steps is the same matrix
    assert onp.abs(nlp.first_dense(x, d)[3] - J).max() <= 1e-12 * max(1.0, onp.abs(J).max())
    # structure coverage: nothing outside the declared sparsity
    outside = onp.ones_like(J, bool)
    outside[nlp.structure.jac_rows, nlp.structure.jac_cols] = False
    assert onp.abs(Jfd[outside]).max(initial=0.0) <= 1e-7 * max(1.0, onp.abs(Jfd).max())
    # Hessian of the Lagrangian σ∇²f + Σλ∇²g against differences of its gradient
    lam = rng.uniform(0.0, 1.0, nlp.structure.m)
    sigma = 0.7
    H = nlp.dense_hessian(x, lam, sigma, d)

    def grad_lagrangian(z):
        _, gz, _, _ = nlp.first(z, d)
        return sigma * onp.asarray(gz) + lam @ nlp.dense_jacobian(z, d)

    Hfd = central_jacobian(grad_lagrangian, x)
    assert relative_error(H, Hfd) <= 1e-6, relative_error(H, Hfd)
    assert onp.allclose(H, H.T)


def test_no_retrace_when_values_change():
    """New numbers (targets, obstacle poses, tolerances, margins, T, t_b) reuse the compiled code."""
    b = built("task2")
    nlp, d, x0, lo, hi = b["P1a2"][2:7]
    nlp.first(x0, d), nlp.values(x0, d), nlp.hessian(x0, onp.zeros(nlp.structure.m), 1.0, d)
    before = dict(nlp.traces)
    obstacles = dataclasses.replace(d.arms.obstacles, center=d.arms.obstacles.center + 7.0)
    d2 = dataclasses.replace(d, goal_pos=d.goal_pos + 3.0, beta=d.beta * 2, delta=d.delta * 3,
                             zeta_obs=d.zeta_obs + 1.0, zeta_tar=d.zeta_tar * 0.5, gamma=d.gamma + 2,
                             arms=dataclasses.replace(d.arms, obstacles=obstacles))
    assert P.final_nlp(d2, lo, hi) is nlp
    res = ipopt.solve(nlp, d2, x0, lo, hi, options={"max_iter": 5})
    assert res.iterations > 0
    nlp_b, db, xb, lob, hib = b["P1b"][2:7]
    nlp_b.first(xb, db), nlp_b.values(xb, db), nlp_b.hessian(xb, onp.zeros(nlp_b.structure.m), 1.0, db)
    before_b = dict(nlp_b.traces)
    bd = dataclasses.replace(db.boundary, T=db.boundary.T * 1.5, t_b=jnp.asarray(0.4))
    db2 = dataclasses.replace(db, boundary=bd, eps_obs=db.eps_obs + 1, psi=db.psi * 2)
    assert P.bounce_nlp(db2, lob, hib) is nlp_b
    nlp_b.first(xb, db2), nlp_b.values(xb, db2), nlp_b.hessian(xb, onp.zeros(nlp_b.structure.m), 1.0, db2)
    assert nlp.traces == before and nlp_b.traces == before_b


def test_ipopt_adapter_hs071():
    """The adapter (no robot) solves HS071 (Hock–Schittkowski 71) to its known optimum."""
    from jaxplan.nlp import NLP, Group

    def fn(x, data):
        f = x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2]
        c1 = x[0] * x[1] * x[2] * x[3] - 25.0  # >= 0
        c2 = jnp.sum(x**2) - 40.0  # = 0, as two rows
        return f, (jnp.stack([c1]), jnp.stack([c2, -c2]))

    lo, hi = onp.ones(4), 5 * onp.ones(4)
    nlp = NLP(4, [Group((0, 1, 2, 3), fn, ("product", "sphere"))], jnp.zeros(0),
              [lo + (hi - lo) * r for r in (0.2, 0.5, 0.8)])
    res = ipopt.solve(nlp, jnp.zeros(0), onp.array([1.0, 5.0, 5.0, 1.0]), lo, hi)
    assert res.status == 0
    assert onp.allclose(res.x, [1.0, 4.74299963, 3.82114998, 1.37940829], atol=1e-6)
    assert abs(res.objective - 17.0140173) < 1e-6
