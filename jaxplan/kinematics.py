"""Forward kinematics of the arms and Barrett hands, the sphere model, and the grasp closure.

Pure JAX, float64, jit-able; written for one posture, batch with `jax.vmap` (or `points_batched`).
Units: mm, rad. Frames: reference §1.2–§1.4; finger chain and grasp closure §1.7; spheres §2.1, §2.6.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as onp

from ._jvp import variable_rule
from ._pytree import pytree_dataclass
from .geometry import mm, mv
from .robot import ARM_DOF, BarrettHand, Robot, SphereRadii, arm_slice, hand_slice

NUM_ARM_SPHERES = 15


def rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(R, p):
    """4x4 transform from a rotation (3, 3) and a translation (3,)."""
    return jnp.concatenate(
        [jnp.concatenate([R, p[:, None]], axis=1), jnp.array([[0.0, 0.0, 0.0, 1.0]])], axis=0
    )


def dh_link(alpha, a, d, theta):
    """Modified (Craig) DH link T_{i-1,i} = RotX(alpha) TransX(a) RotZ(theta) TransZ(d), (4, 4)."""
    ca, sa, ct, st = jnp.cos(alpha), jnp.sin(alpha), jnp.cos(theta), jnp.sin(theta)
    return jnp.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _frames(dh, T_world_base, q_arm):
    """World poses of DH frames 0..7 of an arm with DH table dh (7, 4) and base pose, [(4, 4)] × 8."""
    frames = [T_world_base]
    for i in range(ARM_DOF):
        frames.append(mm(frames[-1], dh_link(dh[i, 0], dh[i, 1], dh[i, 2], q_arm[i])))
    return frames


def arm_frames(robot: Robot, side: int, q_arm):
    """World poses of DH frames 0..7 of arm `side` (0 = right, 1 = left), (8, 4, 4); q_arm (7,) rad."""
    return jnp.stack(_frames(robot.dh[side], robot.T_world_base[side], q_arm))


@pytree_dataclass
class ArmPoints:
    """Points (mm) and hand axes of one arm. Batched results add leading axes to every leaf."""

    shoulder: jnp.ndarray
    elbow: jnp.ndarray
    wrist: jnp.ndarray
    hand: jnp.ndarray
    """Palm point = origin of the hand frame H (reference §1.4), (3,)."""
    R_hand: jnp.ndarray
    """Hand axes as columns (x_H, y_H, z_H), (3, 3); z_H is the approach direction."""


def _finger_chain(hand: BarrettHand, T_world_hand, q_s, r, j, q_k):
    """World poses (4, 4, 4) of one finger's frames: base (spread joint), knuckle (flexion joint),
    distal joint, tip (see `finger_points`)."""
    base = homogeneous(rot_z(r * q_s - 0.5 * jnp.pi * j), jnp.stack([r * hand.Aw, 0.0, 0.0]))
    T1 = mm(T_world_hand, base)
    T2 = mm(T1, dh_link(0.5 * jnp.pi, hand.A1, 0.0, q_k + hand.phi2))
    T3 = mm(T2, dh_link(0.0, hand.A2, 0.0, hand.distal_ratio * q_k + hand.phi3))
    T4 = mm(T3, dh_link(-0.5 * jnp.pi, hand.A3, hand.D3, 0.0))
    return jnp.stack([T1, T2, T3, T4])


def _finger_frames(hand: BarrettHand, T_world_hand, q_hand):
    """Frames (3, 4, 4, 4) of the three fingers (`_finger_chain`); q_hand = (spread, F1, F2, F3)."""
    chain = lambda r, j, q_k: _finger_chain(hand, T_world_hand, q_hand[0], r, j, q_k)  # noqa: E731
    return jax.vmap(chain)(hand.r_k, hand.j_k, q_hand[1:])


def finger_points(hand: BarrettHand, T_world_hand, q_hand):
    """Barrett finger chains (reference §1.7) in world coordinates, (3, 4, 3) mm.

    Axis 0: finger k = 1, 2, 3 (F3 = thumb); axis 1: base F_k0, knuckle F_k1, distal joint F_k2, tip.
    q_hand = (spread, F1, F2, F3) rad; the distal joint is coupled at `distal_ratio` of the flexion.
    """
    return _finger_frames(hand, T_world_hand, q_hand)[:, :, :3, 3]


# --------------------------------------------------------------------------- chain elements
# One arm-hand's kinematics as "elements" (rows of E (39, 3)): the arm's joint axes z_j and their
# points o_j (frames 1..7), the shoulder, elbow, wrist and hand points, the hand axes, and per finger
# its base point, flexion axis and knuckle, distal axis and point, and tip. Every joint is revolute
# (16: 7 arm joints; per finger the spread (rate r_k of q_s), the flexion and the coupled distal
# joint (rate distal_ratio of q_k)), so a joint j turning at w_j moves an element e it carries by
# w_j z_j × (e − o_j) (a point) or w_j z_j × e (an axis): the tangent of every element is
# ω_e × e − ν_e with ω_e = Σ_{j∈A(e)} w_j z_j, ν_e = Σ_{j∈A(e)} w_j z_j × o_j (ν only for points).
# `chain_elements` has this as its custom JVP rule, in terms of its own outputs, so every derivative
# order of the forward kinematics is these cross products instead of forward mode through the 4×4
# products (the rule's own derivative calls the rule again). Given the arm's joints alone (q (7,)),
# the chain is the arm's: its first _FINGER elements and 7 joints.

_Z, _O, _POINTS, _AXES, _FINGER = 0, 7, 14, 18, 21
"""Element offsets: arm axes, arm joint points, (shoulder, elbow, wrist, hand), hand axes (x, y, z),
fingers (6 each: base, flexion axis, knuckle, distal axis, distal point, tip)."""
NUM_ELEMENTS = _FINGER + 18


@functools.lru_cache(maxsize=None)
def _element_tables(point_frames, fingers: bool = True):
    """Static tables: joint axis and point elements (16,), joint variable index (16,) into
    (q_arm, q_hand), carried-by matrix A (39, 16) and the points' mask (39,); without the fingers
    the arm's: (7,), (7,), (_FINGER, 7), (_FINGER,)."""
    axis = list(range(_Z, _Z + 7)) + [_AXES + 2] * 3 + [_FINGER + 6 * k + 1 for k in range(3)] \
        + [_FINGER + 6 * k + 3 for k in range(3)]
    origin = list(range(_O, _O + 7)) + [_FINGER + 6 * k for k in range(3)] + [_FINGER + 6 * k + 2 for k in range(3)] \
        + [_FINGER + 6 * k + 4 for k in range(3)]
    var = list(range(7)) + [7] * 3 + [8, 9, 10] * 2
    A = onp.zeros((NUM_ELEMENTS, 16))
    is_point = onp.zeros(NUM_ELEMENTS)
    for j in range(7):  # frame j + 1 moves with joints 0..j
        A[_Z + j, :j + 1] = A[_O + j, :j + 1] = 1.0
    for i, f in enumerate(point_frames):
        A[_POINTS + i, :f] = 1.0
    A[_AXES:_AXES + 3, :point_frames[3]] = 1.0
    for k in range(3):
        rows = slice(_FINGER + 6 * k, _FINGER + 6 * k + 6)
        A[rows, :point_frames[3]] = 1.0
        A[rows, 7 + k] = 1.0                          # spread
        A[_FINGER + 6 * k + 3:_FINGER + 6 * k + 6, 10 + k] = 1.0  # flexion: distal axis, point, tip
        A[_FINGER + 6 * k + 5, 13 + k] = 1.0          # distal joint: tip
    is_point[_O:_O + 7] = is_point[_POINTS:_POINTS + 4] = 1.0
    for k in range(3):
        is_point[[_FINGER + 6 * k, _FINGER + 6 * k + 2, _FINGER + 6 * k + 4, _FINGER + 6 * k + 5]] = 1.0
    if not fingers:
        return onp.array(axis[:7]), onp.array(origin[:7]), onp.array(var[:7]), A[:_FINGER, :7], is_point[:_FINGER]
    return onp.array(axis), onp.array(origin), onp.array(var), A, is_point


def _elements(point_frames, q, dh, T_world_base, hand: BarrettHand):
    """E (39, 3) by the 4×4 products (see above); q = (q_arm (7,), q_hand (4,)) rad, or q_arm (7,)
    alone: the arm's E (_FINGER, 3)."""
    frames = _frames(dh, T_world_base, q[:7])
    h = frames[point_frames[3]]
    arm = [jnp.stack([T[:3, 2] for T in frames[1:]]), jnp.stack([T[:3, 3] for T in frames[1:]]),
           jnp.stack([frames[f][:3, 3] for f in point_frames]), h[:3, :3].T]
    if q.shape[0] == ARM_DOF:
        return jnp.concatenate(arm)
    fing = _finger_frames(hand, h, q[7:])  # (3, 4, 4, 4)
    per_finger = jnp.stack([fing[:, 0, :3, 3], fing[:, 1, :3, 2], fing[:, 1, :3, 3], fing[:, 2, :3, 2],
                            fing[:, 2, :3, 3], fing[:, 3, :3, 3]], axis=1)  # (3, 6, 3)
    return jnp.concatenate(arm + [per_finger.reshape(18, 3)])


def _chain_tangent(E, q, tq, point_frames, dh, T_world_base, hand: BarrettHand):
    """dE (39, 3) for the joint rates tq (11,) (the arm's (_FINGER, 3) for tq (7,)): ω_e × e − ν_e (see above)."""
    fingers = q.shape[0] > ARM_DOF
    axis, origin, var, A, is_point = _element_tables(point_frames, fingers)
    rate = jnp.concatenate([jnp.ones(7, E.dtype), hand.r_k, jnp.ones(3, E.dtype),
                            jnp.broadcast_to(hand.distal_ratio, (3,))]) if fingers else jnp.ones(7, E.dtype)
    W = (rate * tq[var])[:, None] * E[axis]
    return jnp.cross(A @ W, E) - is_point[:, None] * (A @ jnp.cross(W, E[origin]))


chain_elements = variable_rule(_elements, _chain_tangent, static=1)
"""chain_elements(point_frames, q, dh, T_world_base, hand): the chain elements E (39, 3) of one
arm-hand at q = (q_arm (7,), q_hand (4,)) rad (the arm's, (_FINGER, 3), at q_arm (7,) alone),
differentiated in q by the twist rule (see above)."""


def _arm_elements(robot: Robot, dh, T_world_base, q_arm, q_hand=None):
    """E of one arm-hand at (q_arm (7,), q_hand (4,)); the arm's alone where q_hand is None."""
    q = q_arm if q_hand is None else jnp.concatenate([q_arm, q_hand])
    return chain_elements(robot.point_frames, q, dh, T_world_base, robot.hand)


def _both_elements(robot: Robot, q_arms, q_hands=None):
    """E (2, 39, 3) of both arms; q_arms (2, 7), q_hands (2, 4) (None: the arms' alone, (2, _FINGER, 3))."""
    return jax.vmap(lambda dh, T0, qa, qh: _arm_elements(robot, dh, T0, qa, qh))(robot.dh, robot.T_world_base,
                                                                                q_arms, q_hands)


def _points_of(E) -> ArmPoints:
    s, e, w, h = (E[_POINTS + i] for i in range(4))
    return ArmPoints(s, e, w, h, E[_AXES:_AXES + 3].T)


def _fingers_of(E):
    """(3, 4, 3) finger points (base, knuckle, distal joint, tip) from E."""
    return E[_FINGER:].reshape(3, 6, 3)[:, [0, 2, 4, 5]]


def arm_points(robot: Robot, side: int, q_arm) -> ArmPoints:
    """Shoulder, elbow, wrist and hand points and hand axes of arm `side` at q_arm (7,) rad."""
    q_arm = jnp.asarray(q_arm)
    return _points_of(_arm_elements(robot, robot.dh[side], robot.T_world_base[side], q_arm))


def hand_pose_error(pts: ArmPoints, goal_pos, goal_x, goal_z, d_ho):
    """The hand pose errors of P#a: e = Hand + dHO·z_H − p_goal (mm), x_H − x_t, z_H − z_t; each
    (..., 3) for points with leading axes (...) (e.g. both arms: (2, 3), d_ho (2,))."""
    z = pts.R_hand[..., :, 2]
    return pts.hand + d_ho[..., None] * z - goal_pos, pts.R_hand[..., :, 0] - goal_x, z - goal_z


def hand_transform(points: ArmPoints):
    """World pose of the hand frame H, (4, 4)."""
    return homogeneous(points.R_hand, points.hand)


def arm_spheres(robot: Robot, side: int, q_arm, q_hand, radii: SphereRadii):
    """The 15 spheres of one arm-hand (reference §2.1), (15, 4): centre (mm) and radius (mm).

    1 (S+E)/2, 2 E, 3 (E+W)/2, 4 W, 5 W+0.45(H-W), 6 W+0.75(H-W), 7-9 knuckles, 10-12 distal joints,
    13-15 fingertips of fingers 1..3. Midpoint radii are the same interpolation of the end radii.
    radii: one arm's SphereRadii (arm (4,), fingers (4, 3)).
    """
    E = _arm_elements(robot, robot.dh[side], robot.T_world_base[side], q_arm, q_hand)
    return _spheres(_points_of(E), _fingers_of(E), radii)


def _spheres(pts: ArmPoints, fing, radii: SphereRadii):
    r_sh, r_el, r_wr, r_ha = radii.arm[0], radii.arm[1], radii.arm[2], radii.arm[3]
    s4 = lambda p, r: jnp.concatenate([p, jnp.reshape(r, (1,))])  # noqa: E731
    lerp = lambda a, b, t: a + t * (b - a)  # noqa: E731
    arm = [
        s4(lerp(pts.shoulder, pts.elbow, 0.5), lerp(r_sh, r_el, 0.5)),
        s4(pts.elbow, r_el),
        s4(lerp(pts.elbow, pts.wrist, 0.5), lerp(r_el, r_wr, 0.5)),
        s4(pts.wrist, r_wr),
        s4(lerp(pts.wrist, pts.hand, 0.45), lerp(r_wr, r_ha, 0.45)),
        s4(lerp(pts.wrist, pts.hand, 0.75), lerp(r_wr, r_ha, 0.75)),
    ]
    finger = [s4(fing[k, row], radii.fingers[row, k]) for row in (1, 2, 3) for k in range(3)]
    return jnp.stack(arm + finger)


def both_arm_points(robot: Robot, q_arms) -> ArmPoints:
    """ArmPoints of both arms at once (leaves with a leading axis 2); q_arms (2, 7) rad."""
    q_arms = jnp.asarray(q_arms)
    return jax.vmap(_points_of)(_both_elements(robot, q_arms))


def both_arm_spheres(robot: Robot, q_arms, q_hands, radii: SphereRadii):
    """The 15 spheres of both arms, (2, 15, 4), and their ArmPoints; q_arms (2, 7), q_hands (2, 4)."""
    E = _both_elements(robot, q_arms, q_hands)
    pts = jax.vmap(_points_of)(E)
    sph = jax.vmap(lambda p, e, r: _spheres(p, _fingers_of(e), r))(pts, E, radii)
    return sph, pts


def side_radii(radii: SphereRadii, side: int) -> SphereRadii:
    """One arm's radii from a SphereRadii whose leaves have a leading axis of 2."""
    return SphereRadii(arm=radii.arm[side], fingers=radii.fingers[side])


@jax.jit
def posture_spheres(robot: Robot, q, radii: SphereRadii | None = None):
    """Spheres of both arms at the full posture q (22,), (2, 15, 4); radii default to the robot's."""
    radii = robot.radii if radii is None else radii
    return jnp.stack(
        [
            arm_spheres(robot, side, q[arm_slice(side)], q[hand_slice(side)], side_radii(radii, side))
            for side in (0, 1)
        ]
    )


@jax.jit
def posture_points(robot: Robot, q):
    """ArmPoints of (right, left) at the full posture q (22,) rad."""
    return tuple(arm_points(robot, side, q[arm_slice(side)]) for side in (0, 1))


@jax.jit
def points_batched(robot: Robot, q):
    """ArmPoints of (right, left) for postures of any batch shape (..., 22)."""
    q = jnp.asarray(q)
    if q.shape[-1:] != (22,):
        raise ValueError(f"q: expected postures of shape (..., 22) in rad, got {q.shape}")
    flat = q.reshape(-1, 22)
    out = jax.vmap(lambda x: posture_points(robot, x))(flat)
    return jax.tree_util.tree_map(lambda a: a.reshape(q.shape[:-1] + a.shape[1:]), out)


# --------------------------------------------------------------------------- grasp closure


def grasp_closure(hand: BarrettHand, r_obj, grip: str, k=None, tol_grip=0.0, iterations=50):
    """Finger flexion closing the hand on an object, and the hand-to-target distance dHO (§1.7).

    Solves d_FF(θ) = 2·A3·cos(kθ+φ2+φ3) − 2·D3·sin(kθ+φ2+φ3) + 2·A2·cos(θ+φ2) + 2·A1 = d_obj by Newton
    from 60°, with d_obj = 2·r_obj + tol (precision) or min(max_aperture, 2.4·r_obj + tol) (full).
    k defaults to 1 + distal_ratio (= 4/3, the model's own finger chain; HUMP ran k = 1, QUIRK 2).
    Args: r_obj (mm) = min(X, Y)/2 of the object box; grip "precision" or "full".
    Returns: (theta [rad], dHO [mm]); dHO = d_FH(θ) for a precision grip, r_obj + tol for a full one.
    """
    if grip not in ("precision", "full"):
        raise ValueError(f"grip: expected 'precision' or 'full', got {grip!r}")
    k = 1.0 + hand.distal_ratio if k is None else k
    return _grasp_closure(hand, r_obj, grip, k, tol_grip, iterations)


@functools.partial(jax.jit, static_argnames=("grip", "iterations"))
def _grasp_closure(hand: BarrettHand, r_obj, grip: str, k, tol_grip, iterations):
    """grasp_closure's Newton solve, compiled once (a planner per sweep case called it eagerly: a
    fori_loop traced and lowered on every call)."""
    off = hand.phi2 + hand.phi3
    if grip == "precision":
        d_obj = 2.0 * r_obj + tol_grip
    else:
        d_obj = jnp.minimum(hand.max_aperture, 1.2 * 2.0 * r_obj + tol_grip)

    def d_ff(th):
        return (
            2 * hand.A3 * jnp.cos(k * th + off) - 2 * hand.D3 * jnp.sin(k * th + off)
            + 2 * hand.A2 * jnp.cos(th + hand.phi2) + 2 * hand.A1
        )

    def newton(_, th):
        return th - (d_ff(th) - d_obj) / jax.grad(d_ff)(th)

    theta = jax.lax.fori_loop(0, iterations, newton, jnp.deg2rad(60.0) * jnp.ones_like(d_obj))
    d_fh = (
        hand.A3 * jnp.sin(k * theta + off) + hand.D3 * jnp.cos(k * theta + off)
        + hand.A2 * jnp.sin(theta + hand.phi2)
    )
    d_ho = d_fh if grip == "precision" else r_obj + tol_grip
    return theta, d_ho


# --------------------------------------------------------------------------- carried objects


def object_sphere_layout(size) -> tuple[onp.ndarray, float]:
    """Spheres approximating a carried box (reference §2.6), host side (fixes the sphere count).

    Diameter = smallest box size; spheres spaced one diameter along the largest and middle axes,
    centred on the box. Returns (offsets in the object frame (n_s, 3) mm, radius mm).
    A 90x90x340 column gives 3 spheres of radius 45 at 0, ±90 mm along its axis.
    """
    size = onp.asarray(size, dtype=onp.float64)
    if size.shape != (3,) or not onp.all(size > 0):
        raise ValueError(f"size: expected 3 positive box sizes in mm, got {size.tolist()}")
    order = onp.argsort(size)
    diam = size[order[0]]
    axes = []
    for ax in order[1:]:
        n = max(1, int(onp.floor(size[ax] / diam + 1e-9)))
        axes.append((ax, (onp.arange(n) - (n - 1) / 2.0) * diam))
    (ax1, o1), (ax2, o2) = axes
    offsets = []
    for a in o1:
        for b in o2:
            p = onp.zeros(3)
            p[ax1], p[ax2] = a, b
            offsets.append(p)
    return onp.array(offsets), float(diam / 2.0)


@jax.jit
def object_in_hand(p_target, R_target, p_obj, R_obj, d_ho):
    """Pose of a grasped object in the hand frame, (p (3,), R (3, 3)).

    At the grasp the hand frame has the target's axes and Hand + dHO·z_H = p_target; this is the
    rigid relation the carried object keeps (the correct rotation of HUMP's offset, QUIRK 11).
    """
    p = R_target.T @ (p_obj - p_target) + jnp.array([0.0, 0.0, 1.0]) * d_ho
    return p, R_target.T @ R_obj


def carried_object_spheres(T_world_hand, p_hand_obj, R_hand_obj, offsets, radius):
    """World spheres (n_s, 4) of a carried object given its pose in the hand frame."""
    R, p = T_world_hand[:3, :3], T_world_hand[:3, 3]
    local = p_hand_obj + mv(R_hand_obj, offsets)
    centres = p + mv(R, local)
    return jnp.concatenate([centres, jnp.full((centres.shape[0], 1), radius)], axis=1)
