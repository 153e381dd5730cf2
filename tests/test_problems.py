"""Derivatives handed to IPOPT, on every problem of both tasks, against central finite differences."""

import dataclasses
import zlib

import jax.numpy as jnp
import numpy as onp
import pytest
from helpers import central_jacobian, relative_error

from jaxplan import ipopt, nlp
from jaxplan import problems as P
from jaxplan.tasks import TaskPlanner

_PLANNERS = {}


def built(task):
    """{name: strategies.Posed} of a task's problems as the planner poses them (a dry run)."""
    if task not in _PLANNERS:
        pl = TaskPlanner(task, dry=True)
        pl.plan()
        _PLANNERS[task] = pl
    return {b.name: b for b in _PLANNERS[task].posed}


CASES = [("task1", n) for n in ("P1a1", "P1a2", "P1b", "P2a1", "P2a2", "P2b", "P3a1", "P3b")] + [
    ("task2", n) for n in ("P1a1", "P1a2", "P1b", "P2a1", "P2a2", "P2a3", "P2b", "P3a1", "P3b")]


def _dense(st, p, x):
    """The dense Jacobian rebuilt from the sparse values IPOPT receives."""
    J = onp.zeros((p.m, p.n))
    J[st.jac_rows, st.jac_cols] = st.jac_values(nlp.first(p, x)[3])
    return J


@pytest.mark.parametrize("task,name", CASES)
def test_derivatives_match_finite_differences(task, name):
    b = built(task)[name]
    p, x0 = b.program, b.x0
    lo, hi = onp.asarray(p.lower), onp.asarray(p.upper)
    st = nlp.analyze(p)
    rng = onp.random.default_rng(zlib.crc32(name.encode()) % 1000)  # not hash(): salted per process
    # a point between the initial guess and a random point inside the bounds
    x = onp.clip(x0 + 0.3 * (lo + (hi - lo) * rng.random(p.n) - x0), lo, hi)
    f, grad, g, Jd = nlp.first(p, x)
    gfd = central_jacobian(lambda z: onp.asarray(nlp.values(p, z)[0])[None], x)[0]
    assert relative_error(grad, gfd) <= 1e-6
    J = _dense(st, p, x)
    Jfd = central_jacobian(lambda z: onp.asarray(nlp.values(p, z)[1]), x)
    for fam, ranges in p.layout.family_slices.items():
        rows = onp.concatenate([onp.arange(a, b) for a, b in ranges])
        if rows.size:
            err = relative_error(J[rows], Jfd[rows])
            assert err <= 1e-6, f"{task} {name} {fam}: relative error {err:.3g}"
    # the dense Jacobian (least-distance steps, a dense solver) is the same matrix
    assert onp.abs(onp.asarray(Jd) - J).max() <= 1e-12 * max(1.0, onp.abs(J).max())
    # structure coverage: nothing outside the declared sparsity
    outside = onp.ones_like(J, bool)
    outside[st.jac_rows, st.jac_cols] = False
    assert onp.abs(Jfd[outside]).max(initial=0.0) <= 1e-7 * max(1.0, onp.abs(Jfd).max())
    # Hessian of the Lagrangian σ∇²f + Σλ∇²g against differences of its gradient
    lam = rng.uniform(0.0, 1.0, p.m)
    sigma = 0.7
    H = onp.asarray(nlp.hessian(p, x, lam, sigma))
    pattern = onp.zeros(H.shape, bool)
    pattern[st.hess_rows, st.hess_cols] = pattern[st.hess_cols, st.hess_rows] = True
    assert not H[~pattern].any(), "the sparse lower triangle misses entries"

    def grad_lagrangian(z):
        _, gz, _, _ = nlp.first(p, z)
        return sigma * onp.asarray(gz) + lam @ _dense(st, p, z)

    Hfd = central_jacobian(grad_lagrangian, x)
    assert relative_error(H, Hfd) <= 1e-6, relative_error(H, Hfd)
    assert onp.allclose(H, H.T)


def _evaluate_all(p, x):
    nlp.first(p, x), nlp.values(p, x), nlp.hessian(p, x, onp.zeros(p.m))


@pytest.mark.parametrize("task,name", [(t, n) for t, n in CASES if n.endswith("b")])
def test_bounce_first_is_forward_mode(task, name):
    """P#b's first-order rule by arm (`Group.first`, each arm's geometry along its own variables)
    gives forward mode's f, ∇f, g and J through the group's function, every family (hands free or
    holding objects, arm–arm rows on)."""
    import jax

    b = built(task)[name]
    p, x0 = b.program, b.x0
    lo, hi = onp.asarray(p.lower), onp.asarray(p.upper)
    x = jnp.asarray(onp.clip(x0 + 0.3 * (lo + (hi - lo) * onp.random.default_rng(3).random(p.n) - x0), lo, hi))
    (grp,) = p.layout.groups
    assert grp.first is not None
    f, df, g, J = (onp.asarray(v) for v in jax.jit(grp.first)(x, p.data))  # compiled: op by op 3× slower
    fn = lambda z: nlp._group_rows(grp, z, p.data)  # noqa: E731
    jvps = jax.jit(jax.vmap(lambda t: jax.jvp(fn, (x,), (t,)), out_axes=((None, None), -1)))
    (f0, g0), (df0, J0) = jvps(jnp.eye(p.n))
    assert f == pytest.approx(float(f0), rel=1e-14) and onp.allclose(df, df0, rtol=1e-13, atol=1e-14)
    assert onp.array_equal(g.shape, onp.asarray(g0).shape) and onp.abs(g - g0).max() <= 1e-12 * onp.abs(g0).max()
    assert onp.abs(J - J0).max() <= 1e-12 * onp.abs(J0).max()


def test_posed_programs_hold_typed_jax_arrays_built_on_the_host():
    """Posing builds on the host (`_pytree.array_module`: numpy where concrete, jax.numpy where
    traced) and converts once (`_pytree.canonical`): every leaf of a posed program is a strongly
    typed jax array (a jit that closes over the program indexes its data by tracers), and the same
    formula traced gives jax values."""
    import jax

    from jaxplan._pytree import array_module, canonical

    for name in ("P1a1", "P1b"):
        leaves = jax.tree_util.tree_leaves(built("task2")[name].program)
        assert leaves and all(isinstance(a, jax.Array) and not a.weak_type for a in leaves)
    assert array_module(onp.zeros(2), None, 1.0) is onp
    theta = onp.arange(22.0)
    assert isinstance(P.x_from_theta(theta, True), onp.ndarray)
    traced = jax.jit(lambda t: P.x_from_theta(t, True))(theta)
    assert isinstance(traced, jax.Array) and onp.array_equal(traced, P.x_from_theta(theta, True))
    th = jnp.asarray(theta)  # concrete, closed over inside a trace (its own ops would be staged there)
    assert onp.array_equal(jax.jit(lambda: P.x_from_theta(th, True))(), traced)
    c = canonical({"a": 0.5, "b": onp.ones(3, onp.int32), "c": jnp.asarray(2.0)})
    assert all(isinstance(v, jax.Array) and not v.weak_type for v in c.values())
    assert c["a"].dtype == jnp.float64 and c["b"].dtype == jnp.int32
    seen = []

    def f(x):
        seen.append(canonical((x, 1.0))[0] is x)  # a tracer stays as it is
        return x

    jax.jit(f)(1.0)
    assert seen == [True]


def test_no_retrace_when_values_change():
    """New numbers (targets, obstacle poses, tolerances, margins, T, t_b) reuse the compiled code."""
    b = built("task2")
    pa = b["P1a2"].program
    d = pa.data
    x0 = b["P1a2"].x0
    _evaluate_all(pa, x0)
    before = dict(nlp.TRACES)
    obstacles = dataclasses.replace(d.arms.obstacles, center=d.arms.obstacles.center + 7.0)
    d2 = dataclasses.replace(d, goal_pos=d.goal_pos + 3.0, beta=d.beta * 2, delta=d.delta * 3,
                             zeta_obs=d.zeta_obs + 1.0, zeta_tar=d.zeta_tar * 0.5, gamma=d.gamma + 2,
                             arms=dataclasses.replace(d.arms, obstacles=obstacles))
    pa2 = P.final_program(d2, pa.lower, pa.upper)
    assert pa2.layout == pa.layout
    sol, _ = ipopt.IpoptSolver(options={"max_iter": 5}).solve(pa2, x0)
    assert sol.iterations > 0
    pb = b["P1b"].program
    db, xb = pb.data, b["P1b"].x0
    _evaluate_all(pb, xb)
    bd = dataclasses.replace(db.boundary, T=db.boundary.T * 1.5, t_b=jnp.asarray(0.4))
    db2 = dataclasses.replace(db, boundary=bd, eps_obs=db.eps_obs + 1, psi=db.psi * 2)
    pb2 = P.bounce_program(db2, pb.lower, pb.upper, len(db.taus), onp.ones(len(db.taus), bool))
    _evaluate_all(pb2, xb)
    assert dict(nlp.TRACES) == before


def test_ipopt_adapter_hs071():
    """The adapter (no robot) solves HS071 (Hock–Schittkowski 71) to its known optimum."""
    from jaxplan.nlp import Group, program

    def fn(x, data):
        f = x[0] * x[3] * (x[0] + x[1] + x[2]) + x[2]
        c1 = x[0] * x[1] * x[2] * x[3] - 25.0  # >= 0
        c2 = jnp.sum(x**2) - 40.0  # = 0, as two rows
        return f, (jnp.stack([c1]), jnp.stack([c2, -c2]))

    p = program(4, [Group((0, 1, 2, 3), fn, ("product", "sphere"))], jnp.zeros(0), onp.ones(4), 5 * onp.ones(4))
    sol, stats = ipopt.IpoptSolver().solve(p, onp.array([1.0, 5.0, 5.0, 1.0]))
    assert sol.status == 0 and stats.rows_passed == 3
    assert onp.allclose(sol.x, [1.0, 4.74299963, 3.82114998, 1.37940829], atol=1e-6)
    assert abs(sol.f - 17.0140173) < 1e-6
    assert sol.max_violation < 1e-6 and sol.mult_g.min() >= 0.0


def test_groups_place_their_blocks_at_their_columns():
    """A program of three groups, on contiguous columns (one run, not all), on scattered columns and
    on all of them: f, ∇f, g, J and ∇²L equal one group's on all columns computing the same
    function (each block at its columns, zero elsewhere), and against central differences."""
    from jaxplan.nlp import Group, program

    def part_a(z, data):  # columns 1, 2
        return z[0] ** 2 * z[1], (jnp.stack([z[0] * z[1] - 0.5, jnp.sin(z[1])]),)

    def part_b(z, data):  # columns 3, 0 (scattered, out of order)
        return jnp.exp(0.3 * z[0]) + z[1] ** 3, (jnp.stack([z[0] - z[1] ** 2]),)

    def part_c(z, data):  # every column
        return jnp.sum(z ** 2), (jnp.stack([jnp.prod(z) + 1.0, z[0] + 2.0 * z[3]]),)

    def whole(x, data):
        fa, (ga,) = part_a(x[jnp.asarray([1, 2])], data)
        fb, (gb,) = part_b(x[jnp.asarray([3, 0])], data)
        fc, (gc,) = part_c(x, data)
        return fa + fb + fc, (ga, gb, gc)

    lo, hi = -2.0 * onp.ones(4), 2.0 * onp.ones(4)
    p = program(4, [Group((1, 2), part_a, ("a",)), Group((3, 0), part_b, ("b",)), Group((0, 1, 2, 3), part_c, ("c",))],
                jnp.zeros(0), lo, hi)
    q = program(4, [Group((0, 1, 2, 3), whole, ("a", "b", "c"))], jnp.zeros(0), lo, hi)
    x = onp.array([0.3, -0.7, 1.1, 0.45])
    lam = onp.array([0.5, 1.5, -0.8, 0.9, 1.2])
    for a, b in zip(nlp.first(p, x), nlp.first(q, x)):
        assert onp.allclose(onp.asarray(a), onp.asarray(b), rtol=1e-14, atol=1e-15)
    H = onp.asarray(nlp.hessian(p, x, lam, 0.7))
    assert onp.allclose(H, onp.asarray(nlp.hessian(q, x, lam, 0.7)), rtol=1e-14, atol=1e-15)
    f, grad, g, J = (onp.asarray(v) for v in nlp.first(p, x))
    assert onp.all(J[:2, [0, 3]] == 0) and onp.all(J[2, [1, 2]] == 0)
    assert relative_error(J, central_jacobian(lambda z: onp.asarray(nlp.values(p, z)[1]), x)) <= 1e-6

    def grad_lagrangian(z):
        _, gr, _, Jz = (onp.asarray(v) for v in nlp.first(p, z))
        return 0.7 * gr + Jz.T @ lam

    assert relative_error(H, central_jacobian(grad_lagrangian, x)) <= 1e-6


def test_largest_is_the_set_of_top_k():
    """nlp.largest(v, k): the indices of lax.top_k(|v|, k) (ties to the lower index), in increasing
    order, on vectors with ties, zeros, signs and all-zero ones (vmapped, as the vmapped IPM calls
    it: one compiled program per length and k)."""
    import jax

    rng = onp.random.default_rng(7)
    for m, k in ((1, 1), (7, 3), (40, 40), (173, 12), (299, 150)):
        v = rng.normal(size=(12, m)) * (rng.random((12, m)) < rng.uniform(0.0, 1.0, (12, 1)))
        v[::3] = onp.round(v[::3], 1)
        v[5] = 0.0
        got = onp.asarray(jax.jit(jax.vmap(lambda u: nlp.largest(u, k)))(jnp.asarray(v)))
        want = onp.sort(onp.asarray(jax.lax.top_k(jnp.abs(jnp.asarray(v)), k)[1]), axis=1)
        assert onp.array_equal(got, want), (m, k, onp.flatnonzero((got != want).any(axis=1)))


BOUNCE_CASES = [(t, n) for t, n in CASES if n.endswith("b")]


@pytest.mark.parametrize("task,name", BOUNCE_CASES)
def test_restricted_rows_are_the_full_programs(task, name):
    """A P#b restricted to some rows (`nlp.restrict`, `Group.subset`) has the full program's values,
    Jacobian and Lagrangian Hessian on those rows; rows drawn from every family, exempt and masked
    rows included (the latter leave the restricted mask)."""
    b = built(task)[name]
    p = b.program
    lo, hi = onp.asarray(p.lower), onp.asarray(p.upper)
    rng = onp.random.default_rng(zlib.crc32(name.encode()) % 1000)
    x = onp.clip(b.x0 + 0.3 * (lo + (hi - lo) * rng.random(p.n) - b.x0), lo, hi)
    keep = onp.zeros(p.m, bool)
    for fam, ranges in p.layout.family_slices.items():
        for a, c in ranges:
            keep[rng.choice(onp.arange(a, c), size=min(5, c - a), replace=False)] = True
    _, g = nlp.values(p, x)
    exempt = onp.nonzero(onp.asarray(g) == P.EXEMPT_ROW)[0]
    keep[exempt[:3]] = True
    off = onp.nonzero(~onp.asarray(p.row_mask))[0]
    keep[off[:3]] = True
    sub, rows = nlp.restrict(p, keep)
    assert rows is not None and sub.m == max(nlp.RESTRICT_MIN, nlp.lanes_bucket(keep.sum() - len(off[:3])))
    on = onp.asarray(sub.row_mask)
    assert set(rows[on]) == set(onp.nonzero(keep & onp.asarray(p.row_mask))[0])
    f, grad, g, J = (onp.asarray(v) for v in nlp.first(p, x))
    fs, grads, gs, Js = (onp.asarray(v) for v in nlp.first(sub, x))
    assert fs == pytest.approx(f, rel=1e-14) and onp.allclose(grads, grad, rtol=1e-13, atol=0)
    assert onp.abs(gs - g[rows]).max() <= 1e-12 * onp.abs(g[rows]).max()
    assert onp.abs(Js - J[rows]).max() <= 1e-12 * onp.abs(J[rows]).max()
    assert onp.array_equal(onp.asarray(sub.row_scale), onp.asarray(p.row_scale)[rows])
    lam_s = onp.where(on, rng.uniform(0.5, 1.5, sub.m), 0.0)
    lam = onp.zeros(p.m)
    lam[rows[on]] = lam_s[on]
    H, Hs = onp.asarray(nlp.hessian(p, x, lam, 0.7)), onp.asarray(nlp.hessian(sub, x, lam_s, 0.7))
    assert onp.abs(Hs - H).max() <= 1e-10 * onp.abs(H).max()
    # the restricted Jacobian against central differences of the restricted rows
    Jfd = central_jacobian(lambda z: onp.asarray(nlp.values(sub, z)[1]), x)
    assert relative_error(Js[on], Jfd[on]) <= 1e-6


@pytest.mark.parametrize("task,name", [("task1", "P2b"), ("task2", "P1b")])
def test_bounce_subset_hessian_is_jax_hessian(task, name):
    """P#b's Hessian rule on a subset of rows (`Group.subset_hessian`: each arm's geometry and its
    curvature along the arm's own variables, the rows' curvature through both arms) is jax.hessian
    through `Group.subset` on the K rows of largest |λ| (rows of every family among them; hands free
    and holding objects, arm–arm rows on), and its Lagrangian's gradient differences."""
    import jax

    b = built(task)[name]
    p = b.program
    lo, hi = onp.asarray(p.lower), onp.asarray(p.upper)
    rng = onp.random.default_rng(zlib.crc32(name.encode()) % 1000)
    x = jnp.asarray(onp.clip(b.x0 + 0.3 * (lo + (hi - lo) * rng.random(p.n) - b.x0), lo, hi))
    lam = rng.uniform(0.0, 1.0, p.m)
    for fam, ranges in p.layout.family_slices.items():
        for a, c in ranges:
            lam[rng.choice(onp.arange(a, c), size=min(8, c - a), replace=False)] += 2.0  # among the K largest
    lam = jnp.asarray(onp.where(onp.asarray(p.row_mask), lam, 0.0))
    (grp,) = p.layout.groups
    K, sigma = 128, 0.7
    H = onp.asarray(jax.jit(nlp.lagrangian_hessian, static_argnums=4)(p, x, lam, sigma, K))
    idx = nlp.largest(lam, K)
    assert all(onp.isin(onp.arange(a, c), onp.asarray(idx)).any() for r in p.layout.family_slices.values()
               for a, c in r if c > a)

    def lagrangian(z):
        f, g = grp.subset(z, p.data, idx)
        return sigma * f + jnp.dot(lam[idx], g)

    H0 = onp.asarray(jax.jit(jax.hessian(lagrangian))(x))
    assert onp.abs(H - H0).max() <= 1e-12 * onp.abs(H0).max()
    grad = jax.jit(jax.grad(lagrangian))
    Hfd = central_jacobian(lambda z: onp.asarray(grad(jnp.asarray(z))), onp.asarray(x))
    assert relative_error(H, Hfd) <= 1e-6


def test_restrict_whole_when_nothing_gets_smaller():
    """Programs without a subset (P#a), or whose kept rows would be more than RESTRICT_FRACTION of a
    group's rows, come back whole, on the mask; a quarter or less restricts."""
    pa = built("task2")["P1a1"].program
    keep = onp.zeros(pa.m, bool)
    keep[:5] = True
    q, rows = nlp.restrict(pa, keep)
    assert rows is None and q.layout == pa.layout and onp.array_equal(onp.asarray(q.row_mask), keep)
    pb = built("task2")["P3b"].program
    on = onp.nonzero(onp.asarray(pb.row_mask))[0]
    for keep in (onp.ones(pb.m, bool), onp.isin(onp.arange(pb.m), on[:int(0.26 * pb.m)])):
        q, rows = nlp.restrict(pb, keep)
        assert rows is None and q.layout == pb.layout
        assert onp.array_equal(onp.asarray(q.row_mask), keep & onp.asarray(pb.row_mask))
    size = nlp.lanes_bucket(int(nlp.RESTRICT_FRACTION * pb.m)) // 2  # a power of two within the fraction
    q, rows = nlp.restrict(pb, onp.isin(onp.arange(pb.m), on[:size]))
    assert q.m == size and onp.array_equal(rows[onp.asarray(q.row_mask)], on[:size])
    q, rows = nlp.restrict(pb, onp.zeros(pb.m, bool))
    assert q.m == nlp.RESTRICT_MIN and not onp.asarray(q.row_mask).any()


def test_screened_solve_on_restricted_rows_equals_masked():
    """The planner's P#b solve (known optimum, screening, least-distance start, IPOPT) on the
    restricted program gives the solution of the masked full one: x, f, g and multipliers of
    every row."""
    from jaxplan import strategies

    b = built("task2")["P2b"]  # its θ_b = θ_0 breaks rows: a solver runs
    solver = ipopt.IpoptSolver()
    out = {r: strategies.solve(strategies.SolvePolicy(restrict_rows=r), solver, b) for r in (False, True)}
    a, c = out[False].solution, out[True].solution
    assert a.status == c.status == 0 and out[True].stats.rows_passed == out[False].stats.rows_passed > 0
    assert onp.abs(a.x - c.x).max() <= 1e-9 and c.f == pytest.approx(a.f, rel=1e-9)
    assert len(c.g) == len(c.mult_g) == b.program.m
    assert onp.abs(onp.asarray(a.g) - onp.asarray(c.g)).max() <= 1e-6
    assert onp.allclose(c.mult_g, a.mult_g, rtol=1e-6, atol=1e-9 * onp.abs(a.mult_g).max())


def test_restricted_layouts_of_other_shapes_differ():
    """Two P#b of one variable count but other sample counts, restricted to as many rows, have
    different layouts (a batched solver groups lanes by layout and stacks their data)."""
    progs = [built("task2")[n].program for n in ("P1b", "P3b")]
    assert progs[0].n == progs[1].n and len(progs[0].data.taus) != len(progs[1].data.taus)
    subs = []
    for p in progs:
        keep = onp.zeros(p.m, bool)
        keep[onp.nonzero(onp.asarray(p.row_mask))[0][:20]] = True
        subs.append(nlp.restrict(p, keep)[0])
    assert subs[0].m == subs[1].m == nlp.RESTRICT_MIN and subs[0].layout != subs[1].layout
