import jax
import jax.numpy as jnp
import numpy as onp
import pytest
import trimesh
from helpers import central_jacobian, check_jacobians, relative_error

from jaxplan import geometry as G
from jaxplan.meshes import box_mesh, sphere_box_distance

RNG = onp.random.default_rng(7)


def test_rpy_matches_reference_axes(task2):
    # reference §6.3: listed x- and z-axes
    expect = {"BlueColumn": ((0, 0, -1), (1, 0, 0)), "GreenColumn": ((0, 1, 0), (0, 0, -1)),
              "Base": ((0, 0, 1), (0, 1, 0)), "RedColumn": ((0, 0, -1), (0.707, 0.707, 0))}
    for name, (x, z) in expect.items():
        R = task2.object(name).rotation
        assert onp.allclose(R[:, 0], x, atol=2e-3) and onp.allclose(R[:, 2], z, atol=2e-3), name
        assert onp.allclose(R.T @ R, onp.eye(3), atol=1e-12)
    R = task2.targets["MagentaColumn_targetRight"].rotation
    assert onp.allclose(R[:, 2], (-0.541, -0.738, -0.403), atol=1e-3)


def _ellipsoid(box, kind):
    return G.make_boxes(box.position, box.rotation, box.size, kind)


def _random_points_in_ellipsoid(ell, n):
    d = RNG.normal(size=(n, 3))
    d /= onp.linalg.norm(d, axis=1, keepdims=True)
    local = d * RNG.random((n, 1)) ** (1 / 3) * onp.asarray(ell.half_size * ell.scale)
    return onp.asarray(ell.center) + local @ onp.asarray(ell.rotation).T


@pytest.mark.parametrize("name", ["MagentaColumn", "Base", "Nut1", "RedColumn"])
def test_inscribed_ellipsoid_is_inside_the_box(task2, name):
    box = task2.object(name)
    ell = _ellipsoid(box, "inscribed")
    pts = _random_points_in_ellipsoid(ell, 3000)
    clear = onp.array([G.sphere_ellipsoid_clearance(jnp.append(p, 0.0), ell) for p in pts[:50]])
    assert onp.all(clear <= 1e-12)
    mesh = box_mesh(box)
    # every point inside the inscribed ellipsoid is inside the box (trimesh: signed distance >= 0)
    assert onp.all(trimesh.proximity.signed_distance(mesh, pts) >= -1e-9)


def test_inscribed_ellipsoid_leaves_corners_unprotected(task2):
    """A sphere that satisfies the inscribed clearance can still overlap the box near a corner."""
    box = task2.object("MagentaColumn")
    ell = _ellipsoid(box, "inscribed")
    h, r = box.size / 2, 5.0
    corner = onp.sign([1, 1, 1]) * h
    # along the corner direction, just outside the inflated inscribed ellipsoid
    u = corner / onp.linalg.norm(corner)
    s = 1.0 / onp.sqrt(onp.sum((u / (h + r)) ** 2)) + 1e-6
    p = box.position + box.rotation @ (u * s)
    sphere = onp.append(p, r)
    assert float(G.sphere_ellipsoid_clearance(jnp.asarray(sphere), ell)) >= 0
    assert sphere_box_distance(sphere[None], box)[0] < -r  # deep inside the box, not just touching


@pytest.mark.parametrize("name", ["MagentaColumn", "Base", "Table", "Wheel1"])
@pytest.mark.parametrize("eps", [0.0, 5.0])
def test_enclosing_clearance_guarantees_true_distance(task2, name, eps):
    """Every sphere satisfying the `enclosing` clearance is at least its radius from the box mesh."""
    box = task2.object(name)
    ell = _ellipsoid(box, "enclosing")
    n = 4000
    radii = RNG.uniform(1.0, 60.0, size=n)
    d = RNG.normal(size=(n, 3))
    d /= onp.linalg.norm(d, axis=1, keepdims=True)
    # sample near the clearance boundary: scale each direction to the boundary times [1, 1.05]
    semi = onp.asarray(ell.scale * (ell.half_size[None] + radii[:, None] + eps))
    s = 1.0 / onp.sqrt(onp.sum((d / semi) ** 2, axis=1)) * RNG.uniform(1.0, 1.05, size=n)
    centres = box.position + (d * s[:, None]) @ box.rotation.T
    spheres = onp.column_stack([centres, radii])
    clear = onp.asarray(jax.jit(jax.vmap(lambda x: G.sphere_ellipsoid_clearance(x, ell, eps)))(jnp.asarray(spheres)))
    ok = clear >= 0
    assert ok.sum() > 0.95 * n
    dist = sphere_box_distance(spheres[ok], box)
    assert dist.min() >= eps - 1e-6, dist.min()


def test_enclosing_ellipsoid_contains_box(task2):
    box = task2.object("MagentaColumn")
    ell = _ellipsoid(box, "enclosing")
    for v in box_mesh(box).vertices:
        assert float(G.sphere_ellipsoid_clearance(jnp.append(jnp.asarray(v), 0.0), ell)) <= 1e-9


def test_collision_model_rejected():
    with pytest.raises(ValueError, match="collision: expected one of .*'box'.*got 'bigger'"):
        G.make_boxes(onp.zeros(3), onp.eye(3), onp.ones(3), "bigger")


def _random_box(rng):
    """A box with random centre, rotation (from random RPY) and sizes 5–500 mm, as (scene Box, Boxes)."""
    from jaxplan.scene import Box

    b = Box("b", rng.uniform(-500, 500, 3), rng.uniform(-onp.pi, onp.pi, 3), rng.uniform(5.0, 500.0, 3))
    return b, G.make_boxes(b.position, b.rotation, b.size)


def test_exact_box_distance_equals_trimesh_on_10000_pairs():
    """sphere_box_clearance + ε is trimesh's true sphere-to-box distance (inside: minus the depth)."""
    rng = onp.random.default_rng(11)
    f = jax.jit(jax.vmap(G.sphere_box_clearance, in_axes=(0, None, None)))
    worst, inside = 0.0, 0
    for _ in range(20):  # 20 boxes x 500 spheres, centres inside, near and far from each box
        b, box = _random_box(rng)
        local = rng.normal(size=(500, 3)) * b.size * rng.choice([0.3, 0.6, 1.5], size=(500, 1))
        centres = b.position + local @ b.rotation.T
        spheres = onp.column_stack([centres, rng.uniform(0.0, 60.0, 500)])
        eps = float(rng.uniform(0.0, 10.0))
        ours = onp.asarray(f(jnp.asarray(spheres), box, eps)) + eps
        true = sphere_box_distance(spheres, b)
        worst = max(worst, float(onp.abs(ours - true).max()))
        inside += int((true + spheres[:, 3] < 0).sum())
    assert worst <= 1e-6, worst
    assert inside > 1000  # the inside branch is exercised too


def test_exact_box_clearance_derivatives():
    """Outside: jacfwd/jacrev equal central differences (faces, edges, corners), the gradient in p is
    a unit vector, and the Hessian (C¹, piecewise smooth) matches differences of the gradient away from
    region boundaries. Inside: the gradient is the nearest face's outward normal. Never NaN."""
    b, box = _random_box(onp.random.default_rng(3))
    R, h = b.rotation, b.size / 2
    for local in ([h[0] + 20.0, 0.1 * h[1], -0.2 * h[2]],       # face region
                  [h[0] + 15.0, h[1] + 25.0, 0.3 * h[2]],       # edge region
                  [-h[0] - 10.0, h[1] + 7.0, -h[2] - 12.0]):    # corner region
        x = onp.append(b.position + R @ onp.asarray(local), 12.0)
        clear = lambda s: G.sphere_box_clearance(s, box, 5.0)[None]  # noqa: E731
        check_jacobians(clear, x)
        g = jax.grad(lambda s: G.sphere_box_clearance(s, box, 5.0))(jnp.asarray(x))
        assert abs(float(jnp.linalg.norm(g[:3])) - 1.0) < 1e-12 and float(g[3]) == -1.0
        hess = jax.hessian(lambda s: G.sphere_box_clearance(s, box, 5.0))(jnp.asarray(x))
        fd = central_jacobian(lambda s: jax.grad(lambda z: G.sphere_box_clearance(z, box, 5.0))(s), x, 1e-5)
        assert relative_error(hess, fd) < 1e-6
    local = onp.array([0.1, -0.2, 0.65]) * h
    k = int(onp.argmax(onp.abs(local) - h))  # the nearest face
    g = onp.asarray(jax.grad(lambda s: G.sphere_box_clearance(s, box))(
        jnp.asarray(onp.append(b.position + R @ local, 5.0))))
    assert onp.allclose(g[:3], onp.sign(local[k]) * R[:, k], atol=1e-12)
    # on the box surface and at its centre (ties of max): finite
    for p in (b.position, b.position + R @ onp.array([h[0], 0.0, 0.0])):
        g = jax.grad(lambda s: G.sphere_box_clearance(s, box))(jnp.append(jnp.asarray(p), 1.0))
        assert bool(jnp.all(jnp.isfinite(g)))


def test_box_distance_rule_equals_jax_derivatives():
    """The gradient rule of box_signed_distance gives JAX's own derivatives of the formula
    (`_box_signed_distance`): gradient, Hessian, the derivative in the box centre (both modes) and a
    mixed one, outside (face, edge, corner regions), inside, at the centre and on a mid-plane."""
    b, box = _random_box(onp.random.default_rng(5))
    R, h = b.rotation, b.size / 2
    for local in ([h[0] + 20.0, 0.1 * h[1], -0.2 * h[2]], [h[0] + 15.0, h[1] + 25.0, 0.3 * h[2]],
                  [-h[0] - 10.0, h[1] + 7.0, -h[2] - 12.0], [0.1 * h[0], -0.2 * h[1], 0.65 * h[2]],
                  [0.0, 0.0, 0.0], [0.3 * h[0], 0.0, 0.2 * h[2]]):  # centre; a mid-plane (l = 0)
        p = jnp.asarray(b.position + R @ onp.asarray(local))
        for name, fn in (("grad", jax.grad), ("hessian", jax.hessian)):
            got, want = fn(G.box_signed_distance)(p, box), fn(G._box_signed_distance)(p, box)
            assert onp.abs(onp.asarray(got) - onp.asarray(want)).max() <= 1e-12, name
        at = lambda f: lambda c, x: f(x, G.Boxes(c, box.rotation, box.half_size, box.scale))  # noqa: E731
        for fn in (jax.grad, jax.jacfwd, lambda f: jax.jacfwd(jax.grad(f, 1), 0)):
            got, want = fn(at(G.box_signed_distance))(box.center, p), fn(at(G._box_signed_distance))(box.center, p)
            assert onp.abs(onp.asarray(got) - onp.asarray(want)).max() <= 1e-12


def test_exact_box_clearance_has_no_leak_at_corners(task2):
    """The sphere that the inscribed ellipsoid lets into the column's corner violates the box row."""
    box = task2.object("MagentaColumn")
    h, r = box.size / 2, 5.0
    u = h / onp.linalg.norm(h)
    s = 1.0 / onp.sqrt(onp.sum((u / (h + r)) ** 2)) + 1e-6
    sphere = jnp.asarray(onp.append(box.position + box.rotation @ (u * s), r))
    assert float(G.sphere_ellipsoid_clearance(sphere, _ellipsoid(box, "inscribed"))) >= 0
    assert float(G.sphere_box_clearance(sphere, _ellipsoid(box, "box"))) < -r


def test_torso_and_sphere_clearance_signs(robot):
    c, size = robot.torso_center, robot.torso_size
    assert G.torso_clearance(jnp.array([0.0, 0.0, 1000.0]), 10.0, c, size) < 0
    assert G.torso_clearance(jnp.array([0.0, 300.0, 1000.0]), 10.0, c, size) > 0
    assert G.torso_clearance(jnp.array([0.0, 260.0, 1000.0]), 10.0, c, size) < 0  # within r
    a, b = jnp.array([0.0, 0, 0, 10]), jnp.array([25.0, 0, 0, 10])
    assert G.sphere_sphere_clearance(a, b) > 0 and G.sphere_sphere_clearance(a, b, gamma=6.0) < 0


def test_clearance_jacobians(task2, robot):
    ell = _ellipsoid(task2.object("Base"), "inscribed")
    x = onp.array([-500.0, 20.0, 1100.0, 30.0])
    check_jacobians(lambda s: G.sphere_ellipsoid_clearance(s, ell, 5.0)[None], x)
    check_jacobians(lambda s: G.sphere_ellipsoid_clearance(s, ell, s[:3] * 0.01)[None], x)
    check_jacobians(lambda s: G.sphere_sphere_clearance(s[:4], s[4:], 1.0)[None],
                    onp.array([1.0, 2.0, 3.0, 4.0, 30.0, -20.0, 10.0, 5.0]))
    check_jacobians(lambda p: G.torso_clearance(p[:3], p[3], robot.torso_center, robot.torso_size)[None],
                    onp.array([100.0, 300.0, 1000.0, 20.0]))
    check_jacobians(lambda r: G.rpy_matrix(r), onp.array([0.3, -1.1, 2.0]))
