import jax.numpy as jnp
import numpy as onp
import pytest
from hypothesis import given, settings, strategies as st
from helpers import check_jacobians, random_postures

from jaxplan import kinematics as K
from jaxplan.robot import arm_slice, hand_slice

# reference §1.4: FK oracle at the home posture (mm) and hand axes (columns of R_W,H)
ORACLE = {
    0: dict(shoulder=(0, 390.0, 1500.0), elbow=(281.2, 471.5, 1242.3), wrist=(-1.7, 568.1, 1017.6),
            hand=(-221.9, 395.1, 1016.2), R=[[0, -0.62, -0.79], [-0.01, 0.79, -0.62], [1, 0.01, -0.01]]),
    1: dict(shoulder=(0, -390.0, 1500.0), elbow=(281.2, -471.5, 1242.3), wrist=(0.1, -568.8, 1015.7),
            hand=(-220.6, -396.4, 1012.8), R=[[0.01, -0.62, -0.79], [-0.01, -0.79, 0.62], [-1, 0, -0.01]]),
}


@pytest.mark.parametrize("side", [0, 1])
def test_fk_home_matches_reference(robot, side):
    pts = K.posture_points(robot, robot.q_home)[side]
    for name in ("shoulder", "elbow", "wrist", "hand"):
        got = onp.asarray(getattr(pts, name))
        # the oracle is printed to 0.1 mm: allow its rounding (0.05) plus 0.1 mm
        assert onp.abs(got - ORACLE[side][name]).max() <= 0.1 + 0.05, (name, got)
    # axes are printed to 0.01: allow that rounding plus 0.01
    assert onp.abs(onp.asarray(pts.R_hand) - onp.array(ORACLE[side]["R"])).max() <= 0.015


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_hand_rotation_orthonormal(seed):
    import jaxplan

    robot = jaxplan.load_robot("aros")
    q = random_postures(robot, 1, seed)[0]
    for pts in K.posture_points(robot, q):
        R = onp.asarray(pts.R_hand)
        assert onp.allclose(R.T @ R, onp.eye(3), atol=1e-12)
        assert onp.isclose(onp.linalg.det(R), 1.0, atol=1e-12)


def test_points_batched_any_shape(robot):
    q = random_postures(robot, 6, 1).reshape(2, 3, 22)
    right, left = K.points_batched(robot, q)
    assert right.hand.shape == (2, 3, 3) and left.R_hand.shape == (2, 3, 3, 3)
    one = K.posture_points(robot, q[1, 2])[1]
    assert onp.allclose(left.wrist[1, 2], one.wrist)
    with pytest.raises(ValueError, match=r"\(\.\.\., 22\)"):
        K.points_batched(robot, q[..., :21])


def test_grasp_closure_column(robot):
    # reference §1.7, 90 mm column (r_obj = 45): intended k = 4/3 and HUMP's as-run k = 1
    th, d = K.grasp_closure(robot.hand, 45.0, "precision")
    assert abs(onp.rad2deg(th) - 58.31) <= 0.01 and abs(d - 93.26) <= 0.01
    th, d = K.grasp_closure(robot.hand, 45.0, "full")
    assert abs(onp.rad2deg(th) - 53.42) <= 0.01 and d == 45.0
    th, d = K.grasp_closure(robot.hand, 45.0, "precision", k=1.0)
    assert abs(onp.rad2deg(th) - 65.42) <= 0.01 and abs(d - 104.70) <= 0.01
    th, _ = K.grasp_closure(robot.hand, 45.0, "full", k=1.0)
    assert abs(onp.rad2deg(th) - 60.50) <= 0.01
    with pytest.raises(ValueError, match="grip"):
        K.grasp_closure(robot.hand, 45.0, "pinch")


def test_grasp_closure_agrees_with_finger_chain(robot):
    """With k = 4/3 the fingertips of the chain close on the object: spacing = d_obj, height = dHO."""
    th, d_ho = K.grasp_closure(robot.hand, 45.0, "precision")
    q_hand = jnp.array([0.0, th, th, th])
    tips = onp.asarray(K.finger_points(robot.hand, jnp.eye(4), q_hand))[:, 3]
    # F1 and F2 on +y_H, thumb on -y_H; the grip closes along y_H at height dHO along z_H
    assert onp.allclose(tips[:, 2], d_ho, atol=1e-9)
    assert abs((tips[0, 1] - tips[2, 1]) - 90.0) < 1e-9


def test_finger_layout_intended(robot):
    """Knuckles at ±Aw along x_H, +A1 along y_H (F1, F2) and -A1 (thumb) — reference §1.7."""
    pts = onp.asarray(K.finger_points(robot.hand, jnp.eye(4), jnp.zeros(4)))
    assert onp.allclose(pts[:, 0], [[-25, 0, 0], [25, 0, 0], [0, 0, 0]], atol=1e-12)
    assert onp.allclose(pts[:, 1, :2], [[-25, 50], [25, 50], [0, -50]], atol=1e-12)


def test_sphere_model_layout(robot):
    q = random_postures(robot, 1, 3)[0]
    sph = onp.asarray(K.posture_spheres(robot, q))
    assert sph.shape == (2, 15, 4)
    pts = K.posture_points(robot, q)[0]
    assert onp.allclose(sph[0, 1, :3], pts.elbow) and onp.allclose(sph[0, 3, :3], pts.wrist)
    assert onp.allclose(sph[0, 0, :3], 0.5 * (onp.asarray(pts.shoulder) + pts.elbow))
    r = onp.asarray(robot.radii.arm[0])
    assert onp.allclose(sph[0, :6, 3], [(r[0] + r[1]) / 2, r[1], (r[1] + r[2]) / 2, r[2],
                                         r[2] + 0.45 * (r[3] - r[2]), r[2] + 0.75 * (r[3] - r[2])])


def test_object_spheres_column():
    offsets, radius = K.object_sphere_layout([90, 90, 340])
    assert radius == 45.0
    assert onp.allclose(sorted(offsets[:, 2]), [-90, 0, 90]) and onp.allclose(offsets[:, :2], 0)
    with pytest.raises(ValueError, match="size"):
        K.object_sphere_layout([90, 0, 340])


def test_carried_object_follows_hand(task2):
    """At the grasp pose the carried spheres sit on the object; they then move rigidly with the hand."""
    tgt, obj = task2.targets["MagentaColumn_targetRight"], task2.object("MagentaColumn")
    d_ho = 93.26
    p_ho, R_ho = K.object_in_hand(jnp.asarray(tgt.position), jnp.asarray(tgt.rotation),
                                  jnp.asarray(obj.position), jnp.asarray(obj.rotation), d_ho)
    T = onp.eye(4)
    T[:3, :3], T[:3, 3] = tgt.rotation, tgt.position - d_ho * tgt.rotation[:, 2]
    offsets, radius = K.object_sphere_layout(obj.size)
    sph = onp.asarray(K.carried_object_spheres(jnp.asarray(T), p_ho, R_ho, offsets, radius))
    expect = obj.position + offsets @ obj.rotation.T
    assert onp.allclose(sorted(map(tuple, sph[:, :3])), sorted(map(tuple, expect)), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_point_and_sphere_jacobians(robot, seed):
    q = random_postures(robot, 1, 10 + seed)[0]
    for side in (0, 1):
        qa, qh = q[arm_slice(side)], q[hand_slice(side)]
        radii = K.side_radii(robot.radii, side)
        names = ("shoulder", "elbow", "wrist", "hand", "R_hand")  # R_hand (3, 3), the others (3,)
        check_jacobians(lambda x: jnp.concatenate([getattr(K.arm_points(robot, side, x), n).ravel() for n in names]),
                        qa, blocks=[slice(3 * i, 3 * i + 3) for i in range(4)] + [slice(12, 21)])
        check_jacobians(lambda x: K.arm_spheres(robot, side, x[:7], x[7:], radii)[:, :3],
                        onp.concatenate([qa, qh]))
        T = onp.asarray(K.hand_transform(K.arm_points(robot, side, qa)))
        check_jacobians(lambda x: K.finger_points(robot.hand, jnp.asarray(T), x), qh)
    check_jacobians(lambda r: K.grasp_closure(robot.hand, r[0], "precision")[1][None], onp.array([45.0]))


@pytest.mark.parametrize("fingers", [True, False])
def test_chain_elements_rule_equals_forward_mode(robot, fingers):
    """The twist JVP rule of `chain_elements` gives the derivatives of the 4×4 products (`_elements`
    differentiated by JAX itself): Jacobian both ways, the Hessian of a weighted sum (the rule's own
    derivative), and the derivative in a DH length (the constants' path), at a random posture of
    each arm; for the arm-hand chain (q (11,)) and the arm's alone (q (7,): the arm-hand's first
    rows). Op by op, but for the three whose eager dispatch took 4–5× their compilation (jit)."""
    import jax

    q = random_postures(robot, 1, 30)[0]
    for side in (0, 1):
        x = jnp.asarray(onp.concatenate([q[arm_slice(side)], q[hand_slice(side)]]))
        dh, T0 = robot.dh[side], robot.T_world_base[side]
        full = K.chain_elements(robot.point_frames, x, dh, T0, robot.hand)
        x = x if fingers else x[:7]
        rule = lambda z: K.chain_elements(robot.point_frames, z, dh, T0, robot.hand)  # noqa: E731
        plain = lambda z: K._elements(robot.point_frames, z, dh, T0, robot.hand)  # noqa: E731
        assert onp.array_equal(rule(x), plain(x))
        assert rule(x).shape == ((K.NUM_ELEMENTS if fingers else K._FINGER), 3)
        assert onp.array_equal(rule(x), full[:rule(x).shape[0]])
        w = jnp.asarray(onp.random.default_rng(0).normal(size=rule(x).shape))
        J = onp.asarray(jax.jit(jax.jacfwd(plain))(x))
        scale = onp.abs(J).max()
        for jac in (jax.jacfwd, jax.jacrev):
            assert onp.abs(onp.asarray(jac(rule)(x)) - J).max() <= 1e-12 * scale
        H = onp.asarray(jax.jit(jax.hessian(lambda z: jnp.sum(w * plain(z))))(x))
        H_rule = onp.asarray(jax.hessian(lambda z: jnp.sum(w * rule(z)))(x))
        assert onp.abs(H_rule - H).max() <= 1e-11 * onp.abs(H).max()
        d_dh = lambda f: jax.jacfwd(lambda a: f(a, x))(dh[3, 1])  # noqa: E731
        via_rule = d_dh(lambda a, z: K.chain_elements(robot.point_frames, z, dh.at[3, 1].set(a), T0, robot.hand))
        via_plain = d_dh(lambda a, z: K._elements(robot.point_frames, z, dh.at[3, 1].set(a), T0, robot.hand))
        assert onp.abs(onp.asarray(via_rule) - onp.asarray(via_plain)).max() <= 1e-12
        rev = jax.jacrev(lambda a: K.chain_elements(robot.point_frames, x, dh.at[3, 1].set(a), T0, robot.hand))
        assert onp.abs(onp.asarray(jax.jit(rev)(dh[3, 1])) - onp.asarray(via_plain)).max() <= 1e-12
        for frames in ((1, 2, 4, 6), (0, 3, 5, 7)):  # other point frames: the tables follow them
            got = jax.jacrev(lambda z: K.chain_elements(frames, z, dh, T0, robot.hand))(x)
            want = jax.jacfwd(lambda z: K._elements(frames, z, dh, T0, robot.hand))(x)
            assert onp.abs(onp.asarray(got) - onp.asarray(want)).max() <= 1e-12 * onp.abs(onp.asarray(want)).max()
        mixed = jax.jacfwd(jax.jacfwd(lambda a, z: jnp.sum(w * K.chain_elements(
            robot.point_frames, z, dh.at[3, 1].set(a), T0, robot.hand)), 1), 0)(dh[3, 1], x)
        mixed_plain = jax.jacfwd(jax.jacfwd(lambda a, z: jnp.sum(w * K._elements(
            robot.point_frames, z, dh.at[3, 1].set(a), T0, robot.hand)), 1), 0)(dh[3, 1], x)
        assert onp.abs(onp.asarray(mixed) - onp.asarray(mixed_plain)).max() <= 1e-11 * onp.abs(mixed_plain).max()
