"""The paper's problems posed as programs (`nlp.Program`): final posture P#a and bounce posture P#b (eq. 2).

Every constraint row is written as g >= 0. Families (reported per family):
  hand_position     β − ‖Hand + dHO·z_H − p_goal‖²                             [mm²]  (P#a)
  hand_orientation  δ − ‖x_H − x_t‖² − ‖z_H − z_t‖²                             [1]    (P#a)
  obstacles         spheres vs the arm's obstacle boxes, margin ζ_obs / ε_obs(t_i)   [mm] or [1]
  other_target      spheres vs the other hand's target object, ζ_tar / ε_tar(t_i)  [mm] or [1]
  own_target        spheres 4..15 vs the own target object, ε_own(t_i) schedule    [mm] or [1] (P#b)
  body              elbow, wrist, hand points vs the torso cylinder                [1]
  arm_arm           ‖p_L − p_R‖² − (r_L + r_R + γ or ψ(t_i))²                       [mm²]
Box rows are the true distance from the sphere to the box minus r + ε, in mm (`exact_boxes`, the
default), or the reference's ellipsoid rows Σ_k (local_k / semi_k)² − 1 (reference §2.2); the body
rows are Σ_k (local_k / semi_k)² − 1 of the torso cylinder (§2.4).
Joint limits are bounds on x: in P#a the limits themselves; in P#b the limits of θ_b (eq. 7) and of
θ(t_i) at every sample (eq. 3), which are linear in a single variable each and fold exactly into
bounds (reported as the family `joint_limits`, slack in rad).
Both arms are evaluated together (batched), so the compiled functions stay small; the Jacobian and
Hessian structure of the rows is found by `nlp.analyze` (each arm's rows depend on its own joints only).
Units: mm, rad, s. Variables: P#a x = (R arm 1..7, L arm 1..7); P#b x = per arm (arm 1..7, F1=F2, F3)
with free hands (18), or the arm joints only when the hands hold objects (14).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as onp

from . import kinematics as K
from ._pytree import array_module, pytree_dataclass, static
from .geometry import Boxes, sphere_solid_clearance, sphere_sphere_clearance, torso_clearance
from .nlp import Group, Program, placed, program, pushed, with_rows
from .robot import Robot, SphereRadii, arm_slice
from .trajectory import Boundary, basis, bounce_profile, coefficients, evaluate

ARM_ARM_FIRST, ARM_ARM_LAST = 3, 9  # spheres 4..9 (wrist, two hand points, three knuckles)
EXEMPT_ROW = 1e4
"""Value of an exempt sphere–obstacle row (ArmsData.exempt_from): always satisfied, zero derivative,
never carried by row screening."""
OWN_TARGET_SPHERES = (3, 15)  # spheres 4..15


@pytree_dataclass
class ArmsData:
    """Collision data of both arms (leading axis 2 = right, left where stated)."""

    radii: SphereRadii
    """(2, 4) and (2, 4, 3) mm."""
    obstacles: Boxes
    """(K,) every obstacle of either arm; `obstacle_index` says which arm keeps which."""
    other_target: Boxes
    """(2,) the object the other hand goes for (ignored unless `other_target_on`)."""
    own_target: Boxes
    """(2,) each hand's own object (P#b own-target avoidance; ignored unless `own_target_on`)."""
    carried_p: jnp.ndarray
    """(2, 3) mm: carried object position in the hand frame."""
    carried_R: jnp.ndarray
    """(2, 3, 3): carried object axes in the hand frame."""
    carried_offsets: jnp.ndarray
    """(2, n_s, 3) mm: carried sphere centres in the object frame; n_s = 0 if nothing is held."""
    carried_radius: jnp.ndarray
    """(2,) mm."""
    obstacle_index: jnp.ndarray
    """(2, K_b) int: each arm's obstacle slots, indices into `obstacles` (the reach filter's
    choice; K_b, the bucketed count, fixes the shape, the choice is a value)."""
    obstacle_on: jnp.ndarray
    """(2, K_b) bool: slots in use (padding slots: rows EXEMPT_ROW, off the row mask)."""
    exempt_from: jnp.ndarray
    """(2, K) int: spheres of that arm with index ≥ this are not checked against that obstacle (a
    carried column standing in a hole of the plate it is placed into or lifted out of)."""
    other_target_on: bool = static(default=False)
    own_target_on: bool = static(default=False)
    exact_boxes: bool = static(default=True)
    """Box rows by the exact distance (mm); False: by the boxes' ellipsoids (dimensionless)."""

    @property
    def num_spheres(self) -> int:
        return 15 + self.carried_offsets.shape[1]


ROW_TOLERANCE = {"joint_limits": 1e-9, "hand_position": 1e-3, "hand_orientation": 1e-6, "body": 1e-6,
                 "arm_arm": 1e-3, "box_mm": 1e-5, "box_ellipsoid": 1e-6}
"""Largest violation that still counts as satisfied, per family in its units: rad, mm², 1, 1, mm²;
the box families (obstacles, other_target, own_target) 1e-5 mm as exact distances, 1e-6 as ellipsoid
rows. IPOPT's own test (constr_viol_tol 1e-4 on the unscaled rows) is looser: a status 0 or 1 whose
rows break these is not a solution. The verification uses the same table."""
BOX_ROW_FAMILIES = ("obstacles", "other_target", "own_target")


def row_tolerance(family: str, exact_boxes: bool) -> float:
    """ROW_TOLERANCE of a family under the collision model (exact boxes or ellipsoids)."""
    if family in BOX_ROW_FAMILIES:
        return ROW_TOLERANCE["box_mm" if exact_boxes else "box_ellipsoid"]
    return ROW_TOLERANCE[family]


def violations(min_slack: dict, exact_boxes: bool) -> dict:
    """{family: violation} of the families whose smallest slack breaks their tolerance."""
    return {k: -v for k, v in min_slack.items() if v < -row_tolerance(k, exact_boxes)}


def split_posture(q):
    """(q_arms (2, 7), q_hands (2, 4)) from a posture (22,)."""
    return jnp.stack([q[0:7], q[11:18]]), jnp.stack([q[7:11], q[18:22]])


def posture_geometry(robot: Robot, q, ad: ArmsData):
    """Spheres (2, 15 + n_s, 4), body points (2, 3, 3) with radii (2, 3), and ArmPoints at q (22,)."""
    q_arms, q_hands = split_posture(q)
    sph, pts = K.both_arm_spheres(robot, q_arms, q_hands, ad.radii)
    T_H = jax.vmap(K.homogeneous)(pts.R_hand, pts.hand)
    carried = jax.vmap(K.carried_object_spheres)(T_H, ad.carried_p, ad.carried_R, ad.carried_offsets,
                                                 ad.carried_radius)
    S = jnp.concatenate([sph, carried], axis=1)
    body_p = jnp.stack([pts.elbow, pts.wrist, pts.hand], axis=1)
    body_r = ad.radii.arm[:, 1:4]
    return S, body_p, body_r, pts


def vs_boxes(S, boxes: Boxes, eps, exact: bool):
    """(K, n) clearances of spheres S (n, 4) vs boxes (K,)."""
    return jax.vmap(lambda b: vs_box(S, b, eps, exact))(boxes)


def vs_box(S, box: Boxes, eps, exact: bool):
    """(n,) clearances of spheres S (n, 4) vs one box."""
    return jax.vmap(lambda s: sphere_solid_clearance(s, box, eps, exact))(S)


def arm_arm_last(n: int) -> int:
    """One past the last sphere of the arm–arm rows of an arm of n spheres: 9, or all n (spheres 4..15
    and the carried ones) when the hands hold objects (n > 15)."""
    return n if n > 15 else ARM_ARM_LAST


def arm_arm_rows(S, gamma):
    """‖p_L − p_R‖² − (r_L + r_R + γ)² for spheres 4..9 of both arms (4..15 + carried when the
    hands hold objects, reference §2.5); S (2, n, 4) -> (n_sel, n_sel) mm²."""
    hi = arm_arm_last(S.shape[1])
    a, b = S[1, ARM_ARM_FIRST:hi], S[0, ARM_ARM_FIRST:hi]
    return jax.vmap(lambda s: jax.vmap(lambda t: sphere_sphere_clearance(s, t, gamma))(b))(a)


def side_obstacle_rows(S, ad: ArmsData, side: int, eps):
    """(K_b·n,) clearances of arm `side`'s spheres S (n, 4) vs its obstacle slots, slot-major
    (exempt spheres and padding slots EXEMPT_ROW)."""
    idx = ad.obstacle_index[side]
    ell = jax.tree_util.tree_map(lambda a: a[idx], ad.obstacles)
    rows = vs_boxes(S, ell, eps, ad.exact_boxes)
    keep = ad.obstacle_on[side][:, None] & (jnp.arange(S.shape[0])[None, :] < ad.exempt_from[side][idx][:, None])
    return jnp.where(keep, rows, EXEMPT_ROW).ravel()


def clearance_families(robot: Robot, S, body_p, body_r, ad: ArmsData, eps_obs, eps_tar):
    """obstacles, other_target and body rows at one posture (flattened, right arm first)."""
    obs = [side_obstacle_rows(S[side], ad, side, eps_obs) for side in (0, 1)]
    if ad.other_target_on:
        tar = jax.vmap(lambda s, e: vs_box(s, e, eps_tar, ad.exact_boxes))(S, ad.other_target).ravel()
    else:
        tar = jnp.zeros(0)
    torso = lambda p, r: torso_clearance(p, r, robot.torso_center, robot.torso_size)  # noqa: E731
    body = jax.vmap(jax.vmap(torso))(body_p, body_r).ravel()
    return jnp.concatenate(obs), tar, body


def posture_rows(robot: Robot, q, ad: ArmsData, eps_obs, eps_tar, gamma, arm_arm: bool, geometry=None):
    """The model's rows at one posture q (22,): (obstacles, other_target, body, arm_arm) with margins
    ε_obs, ε_tar and arm–arm clearance γ (or ψ(t_i)), and the spheres (2, n, 4). `geometry`: the
    posture's (S, body points, body radii) when already computed."""
    S, bp, br = posture_geometry(robot, q, ad)[:3] if geometry is None else geometry
    obs, tar, body = clearance_families(robot, S, bp, br, ad, eps_obs, eps_tar)
    aa = arm_arm_rows(S, gamma).ravel() if arm_arm else jnp.zeros(0)
    return (obs, tar, body, aa), S


def own_target_rows(S, ad: ArmsData, eps):
    """Spheres 4..15 of each arm vs its own target object, margin ε_own; S (2, n, 4) -> (2, 12)."""
    lo, hi = OWN_TARGET_SPHERES
    return jax.vmap(lambda s, box: vs_box(s[lo:hi], box, eps, ad.exact_boxes))(S, ad.own_target)


# =========================================================================== P#a


@pytree_dataclass
class FinalData:
    """Traced data of a final-posture problem P#a; static fields and shapes fix the structure."""

    robot: Robot
    q_ref: jnp.ndarray
    """Reference posture (22,) rad: objective Σλ(θ_ref − θ_f)² over the 14 arm joints."""
    q_hand: jnp.ndarray
    """Fixed hand joints at the final posture, (2, 4) rad."""
    lam: jnp.ndarray
    """(14,) joint expense factors λ."""
    arms: ArmsData
    goal_pos: jnp.ndarray
    """(2, 3) mm: the point that Hand + dHO·z_H must reach (target + stage offset)."""
    goal_x: jnp.ndarray
    """(2, 3) target x axes."""
    goal_z: jnp.ndarray
    """(2, 3) target z (approach) axes."""
    d_ho: jnp.ndarray
    """(2,) hand-to-target distance, mm."""
    beta: jnp.ndarray
    """(2,) position tolerance, mm²."""
    delta: jnp.ndarray
    """(2,) orientation tolerance."""
    zeta_obs: jnp.ndarray
    zeta_tar: jnp.ndarray
    gamma: jnp.ndarray
    arm_arm: bool = static(default=True)


FINAL_FAMILIES = ("hand_position", "hand_orientation", "obstacles", "other_target", "body", "arm_arm")


@jax.jit
def final_posture(x, d: FinalData):
    """Full posture (22,) from the P#a variables (14,) and the fixed hands."""
    return jnp.concatenate([x[:7], d.q_hand[0], x[7:], d.q_hand[1]])


def _final_ref(d: FinalData):
    """θ_ref of P#a's 14 variables (both arms' joints of q_ref)."""
    xp = array_module(d.q_ref)
    q = xp.asarray(d.q_ref)  # a concrete jax array's own ops would be staged inside a trace
    return xp.concatenate([q[arm_slice(0)], q[arm_slice(1)]])


def _final_objective(x, d: FinalData):
    """P#a's f = Σλ(θ_ref − θ_f)² over the 14 arm joints."""
    return jnp.sum(d.lam * (_final_ref(d) - x) ** 2)


def _hand_rows(pts, d: FinalData):
    """P#a's hand rows β − ‖e‖², δ − ‖x_H − x_t‖² − ‖z_H − z_t‖² (each (2,)) and the errors
    (e, x_H − x_t, z_H − z_t), each (2, 3), at both arms' points."""
    e, ex, ez = K.hand_pose_error(pts, d.goal_pos, d.goal_x, d.goal_z, d.d_ho)
    pos = d.beta - jnp.sum(e * e, axis=1)
    ori = d.delta - jnp.sum(ex * ex, axis=1) - jnp.sum(ez * ez, axis=1)
    return pos, ori, (e, ex, ez)


def _final_terms(x, d: FinalData):
    """P#a's objective, rows and hand pose errors (e, x_H − x_t, z_H − z_t), each (2, 3)."""
    q = final_posture(x, d)
    S, bp, br, pts = posture_geometry(d.robot, q, d.arms)
    pos, ori, errors = _hand_rows(pts, d)
    (obs, tar, body, aa), _ = posture_rows(d.robot, q, d.arms, d.zeta_obs, d.zeta_tar, d.gamma, d.arm_arm,
                                           geometry=(S, bp, br))
    return _final_objective(x, d), (pos, ori, obs, tar, body, aa), errors


def _final_fn(x, d: FinalData):
    f, rows, _ = _final_terms(x, d)
    return f, rows


REACH_FAMILIES = ("obstacles", "other_target", "body", "arm_arm")
REACH_POSITION_SCALE = 100.0  # mm: hand position errors enter the reach objective in units of 10 cm


def _reach_fn(x, d: FinalData):
    """Reaching problem used to find a start for P#a: min Σ_A ‖e_A/100 mm‖² + ‖x_H − x_t‖² +
    ‖z_H − z_t‖² + 1e-3·Σλ(θ_ref − θ)² subject to the clearance families of P#a (no hand rows)."""
    f_pa, rows, (e, ex, ez) = _final_terms(x, d)
    e = e / REACH_POSITION_SCALE
    f = jnp.sum(e * e) + jnp.sum(ex * ex) + jnp.sum(ez * ez) + 1e-3 * f_pa
    return f, rows[2:]


HAND_FAMILIES = ("hand_position", "hand_orientation")


def _hand_fn(x, d: FinalData):
    """P#a with its hand rows alone (the arms' forward kinematics, no spheres)."""
    pos, ori, _ = _hand_rows(K.both_arm_points(d.robot, jnp.stack([x[:7], x[7:]])), d)
    return _final_objective(x, d), (pos, ori)


FINAL_GROUP = Group(tuple(range(14)), _final_fn, FINAL_FAMILIES)
REACH_GROUP = Group(tuple(range(14)), _reach_fn, REACH_FAMILIES)
HAND_GROUP = Group(tuple(range(14)), _hand_fn, HAND_FAMILIES)


def final_program(d: FinalData, lo, hi, row_scaling: dict | None = None) -> Program:
    """P#a posed: f = Σλ(θ_ref − x)², its rows (the obstacle slots in use), bounds (lo, hi) and
    per-family row scale factors."""
    p = program(14, [FINAL_GROUP], d, lo, hi, distance=(d.lam, _final_ref(d)))
    mask = onp.ones(p.m, bool)
    for a, b in p.layout.family_slices["obstacles"]:
        mask[a:b] = obstacle_row_on(d.arms)
    return with_rows(p, mask, _scale_vector(p, row_scaling))


def obstacle_row_on(ad: ArmsData) -> onp.ndarray:
    """(2·K_b·n,) bool: the obstacle rows of one posture that are in use, in row order (arm, slot,
    sphere)."""
    return onp.repeat(onp.asarray(ad.obstacle_on, bool).ravel(), ad.num_spheres)


def reach_program(p: Program) -> Program:
    """The reaching problem of a posed P#a (same data and bounds; its rows keep their scale)."""
    q = program(14, [REACH_GROUP], p.data, p.lower, p.upper)
    scale = onp.asarray(p.row_scale)
    table = {name: float(scale[r[0][0]]) for name, r in p.layout.families if r and r[0][1] > r[0][0]}
    return _scaled(q, table)


def hand_program(p: Program) -> Program:
    """A posed P#a with its hand rows alone (P#a's first rows, their scale; same data, objective and
    bounds): its KKT point is a primal–dual start of P#a where no other row is active."""
    q = program(14, [HAND_GROUP], p.data, p.lower, p.upper, distance=p.distance)
    return dataclasses.replace(q, row_scale=p.row_scale[:q.layout.m])


def _scaled(p: Program, table: dict | None) -> Program:
    """p with per-family row scale factors (None or empty: as it is)."""
    return with_rows(p, row_scale=_scale_vector(p, table))


def _scale_vector(p: Program, table: dict | None):
    """(m,) per-family row scale factors of p's layout; None where the table is None or empty."""
    return onp.asarray(p.layout.family_vector(table), float) if table else None


def final_bounds(robot: Robot, spacer: float = 0.0):
    """Bounds of the 14 P#a variables: the arm joint limits shrunk by `spacer` rad."""
    xp = array_module(robot.q_min, robot.q_max, spacer)
    q_min, q_max = xp.asarray(robot.q_min), xp.asarray(robot.q_max)
    lo = xp.concatenate([q_min[arm_slice(s)] for s in (0, 1)]) + spacer
    hi = xp.concatenate([q_max[arm_slice(s)] for s in (0, 1)]) - spacer
    return lo, hi


# =========================================================================== P#b


@pytree_dataclass
class BounceData:
    """Traced data of a bounce-posture problem P#b."""

    robot: Robot
    boundary: Boundary
    """Boundary of the 22 joints (its theta_b is unused: θ_b is built from x)."""
    taus: jnp.ndarray
    """Sample times τ_i of the rows, (N,) (the interior samples i = 1..N_t − 1, plus refinements)."""
    lam: jnp.ndarray
    """(n,) λ of the variables."""
    arms: ArmsData
    eps_obs: jnp.ndarray
    """(N,) mm."""
    eps_tar: jnp.ndarray
    """(N,) mm."""
    psi: jnp.ndarray
    """(N,) mm."""
    eps_own: jnp.ndarray
    """(N,) margins of the own-target rows (rows of samples outside the schedule are masked)."""
    free_hands: bool = static(default=True)
    arm_arm: bool = static(default=True)
    bounce: str = static(default="paper")


BOUNCE_FAMILIES = ("obstacles", "other_target", "own_target", "body", "arm_arm")


def bounce_num_vars(free_hands: bool) -> int:
    return 18 if free_hands else 14


def theta_b_from_x(x, theta_0, free_hands: bool):
    """Full θ_b (22,) from the P#b variables; the spread (and held hands) stay at θ_0."""
    x, theta_0 = jnp.asarray(x), jnp.asarray(theta_0)
    if not free_hands:
        return jnp.concatenate([x[:7], theta_0[7:11], x[7:14], theta_0[18:22]])
    parts = []
    for s in (0, 1):
        z = x[9 * s:9 * s + 9]
        parts += [z[:7], theta_0[11 * s + 7:11 * s + 8], z[7:8], z[7:8], z[8:9]]
    return jnp.concatenate(parts)


def x_from_theta(theta, free_hands: bool):
    """P#b variables from a posture (22,): arm joints [and (F1, F3)] of each arm (numpy where theta
    is concrete, `array_module`)."""
    xp = array_module(theta)
    return xp.asarray(theta, xp.float64)[_x_of_theta(free_hands)]


def _samples_min_jerk(d: BounceData):
    """Min-jerk + boundary part m_i (N, 22) and bounce weights b_i (N,) at the sample times."""
    bd = d.boundary
    coef = coefficients(bd)
    P = jax.vmap(lambda t: basis(t)[0])(d.taus)
    b = jax.vmap(lambda t: bounce_profile(t, bd.t_b, d.bounce)[0])(d.taus)
    return bd.theta_0 + P @ coef, b


def _bounce_objective(x, d: BounceData):
    """f = Σλ(x_0 − x)², x_0 the variables of θ_0."""
    return jnp.sum(d.lam * (x_from_theta(d.boundary.theta_0, d.free_hands) - x) ** 2)


def _bounce_postures(x, d: BounceData):
    """(f = Σλ(x_0 − x)², the postures θ(t_i) (N, 22) at the sample times)."""
    th0 = d.boundary.theta_0
    th_b = theta_b_from_x(x, th0, d.free_hands)
    m, b = _samples_min_jerk(d)
    return _bounce_objective(x, d), m + b[:, None] * (th_b - th0)


def _arm_samples(z, d: BounceData, side: int):
    """Arm `side`'s postures (N, 11) (arm joints, hand) at the sample times from its P#b variables z
    (9 or 7,): `_bounce_postures`' columns of that arm."""
    th0 = d.boundary.theta_0.reshape(2, 11)[side]  # (side may be traced: an index, not a slice)
    hand = jnp.concatenate([th0[7:8], z[7:8], z[7:8], z[8:9]]) if d.free_hands else th0[7:11]
    m, b = _samples_min_jerk(d)
    return m.reshape(-1, 2, 11)[:, side] + b[:, None] * (jnp.concatenate([z[:7], hand]) - th0)


def _arm_geometry(q, d: BounceData, side: int):
    """Spheres (n, 4) and body points (3, 3) of arm `side` at its posture q (11,): `posture_geometry`'s
    of that arm."""
    ad = d.arms
    E = K._arm_elements(d.robot, d.robot.dh[side], d.robot.T_world_base[side], q[:7], q[7:])
    pts = K._points_of(E)
    sph = K._spheres(pts, K._fingers_of(E), K.side_radii(ad.radii, side))
    carried = K.carried_object_spheres(K.homogeneous(pts.R_hand, pts.hand), ad.carried_p[side], ad.carried_R[side],
                                       ad.carried_offsets[side], ad.carried_radius[side])
    return jnp.concatenate([sph, carried], axis=0), jnp.stack([pts.elbow, pts.wrist, pts.hand])


def _arm_sample_geometry(z, d: BounceData, side: int):
    """Arm `side`'s spheres (N, n, 4) and body points (N, 3, 3) at the sample times from its P#b
    variables z: `_arm_geometry` of `_arm_samples`."""
    return jax.vmap(lambda q: _arm_geometry(q, d, side))(_arm_samples(z, d, side))


def _arm_rows(S, bp, d: BounceData, side: int):
    """Arm `side`'s rows at the samples from its spheres S (N, n, 4) and body points bp (N, 3, 3):
    (obstacles, other_target, own_target, body), each (N, rows of the family per arm)."""
    ad, lo, hi = d.arms, *OWN_TARGET_SPHERES
    other = jax.tree_util.tree_map(lambda a: a[side], ad.other_target)
    own = jax.tree_util.tree_map(lambda a: a[side], ad.own_target)
    torso = lambda p, r: torso_clearance(p, r, d.robot.torso_center, d.robot.torso_size)  # noqa: E731

    def at(Ss, b, eo, et, ew):
        return (side_obstacle_rows(Ss, ad, side, eo),
                vs_box(Ss, other, et, ad.exact_boxes) if ad.other_target_on else jnp.zeros(0),
                vs_box(Ss[lo:hi], own, ew, ad.exact_boxes) if ad.own_target_on else jnp.zeros(0),
                jax.vmap(torso)(b, ad.radii.arm[side, 1:4]))

    return jax.vmap(at)(S, bp, d.eps_obs, d.eps_tar, d.eps_own)


def _bounce_first(x, d: BounceData):
    """(f, ∇f, g, J) of `_bounce_fn` (`nlp.Group.first`), J by arm: each arm's rows depend on its
    own variables (half of x) only, so its geometry is differentiated along those alone (both arms
    in one vmapped pass: the kinematics traced once), its rows pushed from the geometry's tangents,
    and the arm–arm rows from both arms'; forward mode through `_bounce_fn` differentiates both arms
    along every variable. The same formulas (tested equal to forward mode)."""
    n = x.shape[0]
    h = n // 2
    f, df = pushed(lambda z: _bounce_objective(z, d), (x,), (jnp.eye(n, dtype=x.dtype),))

    def arm(z, side):  # the arm's spheres, their tangents, its rows' families and their tangents
        (S, bp), (dS, dbp) = pushed(lambda v: _arm_sample_geometry(v, d, side), (z,), (jnp.eye(h, dtype=x.dtype),))
        rows, drows = pushed(lambda S_, b_: _arm_rows(S_, b_, d, side), (S, bp), (dS, dbp))
        return S, dS, rows, drows

    geo, dgeo, fams, dfams = jax.vmap(arm)(x.reshape(2, h), jnp.arange(2))  # leading axis: the arm
    gs, Js = [], []
    for k in range(4):  # per sample: the right arm's rows, then the left's
        gs.append(jnp.stack([fams[k][0], fams[k][1]], axis=1).reshape(-1))
        J = [placed(dfams[k][side], tuple(range(side * h, side * h + h)), n, (dfams[k].ndim - 2,)) for side in (0, 1)]
        Js.append(jnp.stack(J, axis=1).reshape(-1, n))
    if d.arm_arm:
        aa = lambda S0, S1: jax.vmap(lambda a, b, p: arm_arm_rows(jnp.stack([a, b]), p).ravel())(S0, S1, d.psi)  # noqa: E731
        g_aa, d_right = pushed(lambda S_: aa(S_, geo[1]), (geo[0],), (dgeo[0],))
        d_left = pushed(lambda S_: aa(geo[0], S_), (geo[1],), (dgeo[1],))[1]
        gs.append(g_aa.reshape(-1))
        Js.append(jnp.concatenate([d_right, d_left], axis=-1).reshape(-1, n))
    else:
        gs.append(jnp.zeros(0, x.dtype)), Js.append(jnp.zeros((0, n), x.dtype))
    # _bounce_fn's family order: obstacles, other_target, own_target, body, arm_arm
    return f, df, jnp.concatenate(gs), jnp.concatenate(Js)


def _bounce_fn(x, d: BounceData):
    f, Q = _bounce_postures(x, d)
    at = lambda q, eo, et, psi: posture_rows(d.robot, q, d.arms, eo, et, psi, d.arm_arm)  # noqa: E731
    (obs, tar, body, aa), S = jax.vmap(at)(Q, d.eps_obs, d.eps_tar, d.psi)
    own = jax.vmap(lambda Ss, e: own_target_rows(Ss, d.arms, e))(S, d.eps_own) if d.arms.own_target_on \
        else jnp.zeros(0)
    return f, (obs, tar, own, body, aa)


def _arm_arm_spheres(d: BounceData) -> int:
    """Spheres per arm in P#b's arm–arm rows (0 where they are off)."""
    return arm_arm_last(d.arms.num_spheres) - ARM_ARM_FIRST if d.arm_arm else 0


def _bounce_row_counts(d: BounceData, n_sel: int) -> tuple:
    """Rows per sample of each family of BOUNCE_FAMILIES (in `_bounce_fn`'s order; 0 where off), with
    n_sel spheres per arm in the arm–arm rows (0 where off)."""
    n, K = d.arms.num_spheres, d.arms.obstacle_index.shape[1]
    lo, hi = OWN_TARGET_SPHERES
    return (2 * K * n, 2 * n if d.arms.other_target_on else 0, 2 * (hi - lo) if d.arms.own_target_on else 0, 6,
            n_sel * n_sel)


def _bounce_subset(x, d: BounceData, rows):
    """(f, the rows `rows` (R,) of `_bounce_fn`'s g alone): the postures' spheres at every sample,
    then one clearance per requested row (`_subset_rows`), the same formulas as `_bounce_fn`'s
    (`nlp.Group.subset`)."""
    f, Q = _bounce_postures(x, d)
    S, body_p, _ = jax.vmap(lambda q: posture_geometry(d.robot, q, d.arms)[:3])(Q)
    return f, _subset_rows(S, body_p, d, rows)


@pytree_dataclass
class _RowPick:
    """Where each requested row (R,) of `_bounce_fn`'s g takes its inputs from (flat indices into the
    spheres (N·2·n, 4) and body points (N·2·3, 3) at the samples) and its constants: family, box,
    margin, whether it is kept (an exempted obstacle row is EXEMPT_ROW), body radius, ψ."""

    fam: jnp.ndarray
    sphere: jnp.ndarray
    body: jnp.ndarray
    left: jnp.ndarray
    right: jnp.ndarray
    box: Boxes
    eps: jnp.ndarray
    keep: jnp.ndarray
    body_r: jnp.ndarray
    psi: jnp.ndarray


def _row_pick(d: BounceData, N: int, rows) -> _RowPick:
    """The `_RowPick` of rows (R,) at N samples: each row's family, sample and pair decoded from its
    index."""
    ad, n = d.arms, d.arms.num_spheres
    n_sel = _arm_arm_spheres(d)
    per = _bounce_row_counts(d, n_sel)
    K = ad.obstacle_index.shape[1]
    starts = onp.cumsum([0] + [N * c for c in per])
    lo, own_per = OWN_TARGET_SPHERES[0], max(per[2] // 2, 1)
    fam = jnp.sum(rows[:, None] >= jnp.asarray(starts[1:-1])[None, :], axis=1)
    j = rows - jnp.asarray(starts[:-1])[fam]
    width = jnp.asarray([max(c, 1) for c in per])[fam]
    i_s, k = j // width, j % width
    # sphere–box rows: obstacles (side, slot, sphere), other target (side, sphere), own target
    side = jnp.where(fam == 0, k // max(K * n, 1), jnp.where(fam == 1, k // n, k // own_per)) % 2
    sphere = jnp.where(fam == 2, lo + k % own_per, k % n) % n
    boxes = [jax.tree_util.tree_map(lambda a: a[side], ad.other_target),
             jax.tree_util.tree_map(lambda a: a[side], ad.own_target)]
    keep = jnp.ones(rows.shape, bool)
    if K:
        slot = (k % (K * n)) // n
        box_i = ad.obstacle_index[side, slot]
        boxes.insert(0, jax.tree_util.tree_map(lambda a: a[box_i], ad.obstacles))
        keep = jnp.where(fam == 0, ad.obstacle_on[side, slot] & (sphere < ad.exempt_from[side, box_i]), True)
    pick = jnp.clip(fam - (0 if K else 1), 0, len(boxes) - 1)
    box = jax.tree_util.tree_map(lambda *a: jnp.stack(a)[pick, jnp.arange(len(rows))], *boxes)
    eps = jnp.stack([d.eps_obs[i_s], d.eps_tar[i_s], d.eps_own[i_s]])[jnp.clip(fam, 0, 2), jnp.arange(len(rows))]
    # body rows (side, point) and arm–arm rows (left sphere a, right sphere b)
    b_at = (i_s * 2 + (k // 3) % 2) * 3 + k % 3
    body_r = jnp.broadcast_to(ad.radii.arm[:, 1:4], (N, 2, 3)).reshape(-1)[b_at]
    a_, b_ = ((k // n_sel) % n_sel, k % n_sel) if n_sel else (k * 0, k * 0)
    left, right = ((i_s * 2 + sd) * n + ARM_ARM_FIRST + t for sd, t in ((1, a_), (0, b_)))
    return _RowPick(fam=fam, sphere=(i_s * 2 + side) * n + sphere, body=b_at, left=left, right=right, box=box,
                    eps=eps, keep=keep, body_r=body_r, psi=d.psi[i_s])


def _row_inputs(S, body_p, pick: _RowPick):
    """Each picked row's inputs gathered from the spheres S (N, 2, n, 4) and body points body_p
    (N, 2, 3, 3): (its sphere (R, 4), body point (R, 3), arm–arm spheres (R, 4) and (R, 4))."""
    S_flat, B = S.reshape(-1, 4), body_p.reshape(-1, 3)
    return S_flat[pick.sphere], B[pick.body], S_flat[pick.left], S_flat[pick.right]


def _row_values(U, pick: _RowPick, d: BounceData):
    """The picked rows (R,) from their own inputs U (`_row_inputs`): row r depends on U[·][r] alone."""
    sph, pt, left, right = U
    ad = d.arms
    clear = jax.vmap(lambda s_, b_, e_: sphere_solid_clearance(s_, b_, e_, ad.exact_boxes))(sph, pick.box, pick.eps)
    box_row = jnp.where(pick.keep, clear, EXEMPT_ROW)
    torso = lambda pt_, r: torso_clearance(pt_, r, d.robot.torso_center, d.robot.torso_size)  # noqa: E731
    body = jax.vmap(torso)(pt, pick.body_r)
    if _arm_arm_spheres(d):
        aa = jax.vmap(sphere_sphere_clearance)(left, right, pick.psi)
    else:
        aa = jnp.zeros(len(pick.fam))
    return jnp.where(pick.fam <= 2, box_row, jnp.where(pick.fam == 3, body, aa))


def _subset_rows(S, body_p, d: BounceData, rows):
    """The rows `rows` (R,) of `_bounce_fn`'s g from the spheres S (N, 2, n, 4) and body points body_p
    (N, 2, 3, 3) at the samples: one clearance per row, its family, sample and pair decoded from its
    index."""
    pick = _row_pick(d, S.shape[0], rows)
    return _row_values(_row_inputs(S, body_p, pick), pick, d)


def _bounce_hessian(x, d: BounceData, lam, rows, sigma):
    """The Hessian (n, n) of σ f + Σ_r λ_r g_{rows_r} (`nlp.Group.subset_hessian`; lam, rows (R,)) by
    arm: with G the arms' geometry (spheres, body points) at the samples, U = P G each row's inputs
    gathered from G (`_row_inputs`, linear) and ℓ(U) = Σ_r λ_r g_r(U_r),
    ∇²(ℓ∘P∘G) = (P J_G)ᵀ ∇²ℓ (P J_G) + Σ (Pᵀ ∂ℓ/∂U) ∇²G. ∇²ℓ is block diagonal by row, so the first
    term is pushed row by row along the gathered tangents P J_G (no scatter: XLA's CPU scatter of
    the gather's transpose, vmapped along the n tangents, ran as loops of 3R and R steps; Task 2's
    P1b iteration 6.82 → 6.29 ms without it); each arm's G depends on its own variables (half of x), so the second
    term is each arm's Hessian of ⟨Pᵀ ∂ℓ/∂U, G⟩ along its own variables (forward over reverse, the
    arm's J_G from the same pass; both arms in one vmapped pass), and the first couples the arms
    through the arm–arm rows only. The same formulas as `_bounce_subset`'s (tested equal to
    jax.hessian through it)."""
    n = x.shape[0]
    h = n // 2
    H = sigma * jax.hessian(lambda z: _bounce_objective(z, d))(x)
    Z, sides = x.reshape(2, h), jnp.arange(2)
    pick = _row_pick(d, d.taus.shape[0], rows)

    def inputs(G):  # G: both arms' (spheres (2, N, n, 4), body points (2, N, 3, 3)) -> U
        S, bp = (jnp.swapaxes(a, 0, 1) for a in G)
        return _row_inputs(S, bp, pick)

    def ell(U):
        return jnp.vdot(lam, _row_values(U, pick, d))

    G = jax.vmap(lambda z, side: _arm_sample_geometry(z, d, side))(Z, sides)
    U, to_rows = jax.vjp(inputs, G)
    w = to_rows(jax.grad(ell)(U))[0]

    def geo_and_pull(z, w_side, side):  # (G, J_Gᵀ w) of an arm at z, w held: tangents (J_G, Σ w ∇²G)
        Gs, pull = jax.vjp(lambda v: _arm_sample_geometry(v, d, side), z)
        return Gs, pull(w_side)[0]

    eye = jnp.eye(h, dtype=x.dtype)
    _, (dG, curv) = jax.vmap(lambda z, ws, s: pushed(lambda v: geo_and_pull(v, ws, s), (z,), (eye,)))(Z, w, sides)
    # (P J_G)ᵀ ∇²ℓ (P J_G): the rows' inputs' tangents along the n columns (arm k's in its columns,
    # 0 in the other's), ∇ℓ pushed along them
    T = jax.tree_util.tree_map(lambda t: jnp.concatenate([jnp.stack([t[0], jnp.zeros_like(t[1])]),
                                                          jnp.stack([jnp.zeros_like(t[0]), t[1]])], axis=-1), dG)
    dU = pushed(inputs, (G,), (T,))[1]
    _, HdU = pushed(jax.grad(ell), (U,), (dU,))
    for t, ht in zip(jax.tree_util.tree_leaves(dU), jax.tree_util.tree_leaves(HdU)):
        H = H + jnp.tensordot(t, ht, axes=(tuple(range(t.ndim - 1)), tuple(range(ht.ndim - 1))))
    return H.at[:h, :h].add(curv[0]).at[h:, h:].add(curv[1])


def _x_of_theta(free_hands: bool) -> onp.ndarray:
    """Indices into a posture (22,) of the P#b variables: arm joints [and (F1, F3)] of each arm."""
    return onp.r_[0:7, 8, 10, 11:18, 19, 21] if free_hands else onp.r_[0:7, 11:18]


OWN_TARGET_SCHEDULE = (0.8, 0.95)  # ε_own: ζ until 80 % of the samples, ζ/100 until 95 %, 0 after


def own_margin(taus, N_t: int, zeta: float, schedule: str):
    """ε_own (mm) at sample times τ of the own-target rows.

    approach: ζ for l ≤ 0.8(N_t + 1), ζ/100 for l < 0.95(N_t + 1), 0 after (HUMP's 1-based sample
    index l = τ·N_t + 1, `i` here); retreat mirrors it in time. HUMP leaves the last ⌊0.1 N_t⌋
    samples without rows, for a plan that ends on the object; our plan stage ends at the pre-grasp
    posture (and the go-home one starts at the post-place posture), clear of the object, so those
    samples keep their rows at ε = 0: without them the fingers entered the column they had just
    released by up to 4 mm (perturbation benchmark, exact boxes).
    """
    taus = onp.asarray(taus, dtype=float)
    tt = taus if schedule == "approach" else 1.0 - taus
    i = tt * N_t + 1.0
    a, b = OWN_TARGET_SCHEDULE
    return onp.where(i <= a * (N_t + 1), zeta, onp.where(i < b * (N_t + 1), zeta / 100.0, 0.0))


def bounce_row_mask(layout, ad: ArmsData, num_real: int, num_samples: int, own_rows) -> onp.ndarray:
    """Model rows of a P#b whose samples were padded: rows of samples >= num_real are not model
    rows; own-target rows only where `own_rows` (N,) is True (all or none: whether the movement has an
    own-target schedule); obstacle rows of the slots in use. Rows are sample-major per family."""
    mask = onp.zeros(layout.m, bool)
    for fam, ranges in layout.families:
        for a, b in ranges:
            per = (b - a) // num_samples
            ok = onp.arange(num_samples) < num_real
            if fam == "own_target":
                ok &= onp.asarray(own_rows, bool)
            mask[a:b] = onp.repeat(ok, per)
            if fam == "obstacles":
                mask[a:b] &= onp.tile(obstacle_row_on(ad), num_samples)
    return mask


BOUNCE_GROUPS = {n: Group(tuple(range(n)), _bounce_fn, BOUNCE_FAMILIES, _bounce_subset, _bounce_first,
                       _bounce_hessian)
                 for n in (14, 18)}


def bounce_program(d: BounceData, lo, hi, num_real: int, own_rows, row_scaling: dict | None = None) -> Program:
    """P#b posed: f = Σλ(x_0 − x)² (x_0 the variables of θ_0), its rows at d.taus (the first
    `num_real` real, the rest padding), bounds and per-family row scale factors."""
    n = bounce_num_vars(d.free_hands)
    x_bar = x_from_theta(d.boundary.theta_0, d.free_hands)
    p = program(n, [BOUNCE_GROUPS[n]], d, lo, hi, distance=(d.lam, x_bar))
    mask = bounce_row_mask(p.layout, d.arms, num_real, len(d.taus), own_rows)
    return with_rows(p, mask, _scale_vector(p, row_scaling))


@jax.jit
def bounce_bounds(d: BounceData, robot: Robot):
    """Bounds of the P#b variables: θ_m ≤ θ_b ≤ θ_M (eq. 7) intersected with the joint limits of
    θ(t_i) at every sample (eq. 3), linear in one variable each: θ_m ≤ m_i + b_i(θ_b − θ_0) ≤ θ_M
    with b_i > 0. Pure JAX (differentiable in T, t_b and θ_0, θ_f); returns (lo, hi) of the n
    variables."""
    m, b = _samples_min_jerk(d)
    th0 = d.boundary.theta_0
    q_min, q_max = robot.q_min, robot.q_max
    lo = jnp.maximum(jnp.max(th0 + (q_min - m) / b[:, None], axis=0), q_min)
    hi = jnp.minimum(jnp.min(th0 + (q_max - m) / b[:, None], axis=0), q_max)
    if not d.free_hands:
        sel = onp.r_[0:7, 11:18]
        return lo[sel], hi[sel]
    out_lo, out_hi = [], []
    for s in (0, 1):
        o = 11 * s
        out_lo += [lo[o:o + 7], jnp.maximum(lo[o + 8], lo[o + 9])[None], lo[o + 10:o + 11]]
        out_hi += [hi[o:o + 7], jnp.minimum(hi[o + 8], hi[o + 9])[None], hi[o + 10:o + 11]]
    return jnp.concatenate(out_lo), jnp.concatenate(out_hi)


@jax.jit
def bounce_boundary(d: BounceData, x) -> Boundary:
    """The movement's Boundary with θ_b from the P#b solution x."""
    bd = d.boundary
    th_b = theta_b_from_x(x, bd.theta_0, d.free_hands)
    return Boundary(bd.theta_0, bd.theta_f, th_b, bd.omega_0, bd.omega_f, bd.alpha_0, bd.alpha_f, bd.T, bd.t_b)


def joint_limit_slack(robot: Robot, Q):
    """min(θ − θ_m, θ_M − θ) per posture and joint (rad); Q (..., 22)."""
    Q = onp.asarray(Q)
    return onp.minimum(Q - onp.asarray(robot.q_min), onp.asarray(robot.q_max) - Q)


def bounce_samples(d: BounceData, x):
    """Postures (N, 22) of the trajectory at the P#b sample times."""
    bd = bounce_boundary(d, x)
    return onp.asarray(evaluate(bd, onp.asarray(d.taus) * float(bd.T), d.bounce)[0])


# =========================================================================== parameters as values

FINAL_FIELDS = {"beta": "beta", "delta": "delta", "zeta_obs": "zeta_obs", "zeta_tar": "zeta_tar", "gamma": "gamma",
                "lambda": "lam", "goal_pos": "goal_pos", "goal_x": "goal_x", "goal_z": "goal_z", "q_ref": "q_ref"}
BOUNCE_FIELDS = {"zeta_obs": "eps_obs", "psi": "psi", "lambda": "lam"}
BOUNDARY_FIELDS = ("T", "t_b", "theta_0", "theta_f")
FINAL_PARAMETERS = (*FINAL_FIELDS, "obstacle_center")
BOUNCE_PARAMETERS = (*BOUNDARY_FIELDS, *BOUNCE_FIELDS, "zeta_tar", "obstacle_center")
"""The parameters `repose` can set (units as `params`: mm, mm², rad, s; goal_pos (2, 3) mm, goal axes
(2, 3), q_ref / theta_0 / theta_f (22,) rad, obstacle_center (K, 3) mm, the others scalars or, for
the per-hand β and δ, (2,))."""


def _full(like, value):
    return jnp.broadcast_to(jnp.asarray(value, jnp.float64), jnp.shape(like))


def _set(obj, table, values):
    """obj with the fields table[name] of the given values set (broadcast to the fields' shapes)."""
    return dataclasses.replace(obj, **{field: _full(getattr(obj, field), values[name])
                                       for name, field in table.items() if name in values})


def _moved_obstacles(ad: ArmsData, center) -> ArmsData:
    return dataclasses.replace(ad, obstacles=dataclasses.replace(ad.obstacles, center=jnp.asarray(center)))


def repose(p: Program, **values) -> Program:
    """A posed P#a or P#b with some parameters set to new (possibly traced) values, everything else as
    posed: layout, row mask, row scale. P#b's bounds (eq. 3 and 7) and both problems' distance
    objective follow the new values. Pure JAX in the values (jit, vmap and autodiff apply); the names
    are FINAL_PARAMETERS or BOUNCE_PARAMETERS."""
    d = p.data
    final = isinstance(d, FinalData)
    names = FINAL_PARAMETERS if final else BOUNCE_PARAMETERS
    unknown = sorted(set(values) - set(names))
    if not isinstance(d, (FinalData, BounceData)) or unknown:
        kind = "P#a" if final else "P#b" if isinstance(d, BounceData) else type(d).__name__
        raise ValueError(f"repose: {unknown or type(d).__name__} not parameters of a {kind} program; "
                         f"expected some of {list(names)}")
    v = values
    if final:
        d = _set(d, FINAL_FIELDS, v)
        lower, upper = p.lower, p.upper
        distance = dataclasses.replace(p.distance, w=d.lam, x_bar=_final_ref(d))
    else:
        d = _set(d, BOUNCE_FIELDS, v)
        d = dataclasses.replace(d, boundary=_set(d.boundary, {k: k for k in BOUNDARY_FIELDS}, v))
        if "zeta_tar" in v:  # ε_own is ζ_tar times its schedule's factors (1, 1/100, 0: own_margin)
            eps_tar = _full(d.eps_tar, v["zeta_tar"])
            factor = jnp.where(d.eps_tar > 0, d.eps_own / jnp.where(d.eps_tar > 0, d.eps_tar, 1.0), 0.0)
            d = dataclasses.replace(d, eps_tar=eps_tar, eps_own=factor * eps_tar)
        bd = d.boundary
        lower, upper = bounce_bounds(d, d.robot)
        distance = dataclasses.replace(p.distance, w=d.lam, x_bar=x_from_theta(bd.theta_0, d.free_hands))
    if "obstacle_center" in v:
        d = dataclasses.replace(d, arms=_moved_obstacles(d.arms, _full(d.arms.obstacles.center,
                                                                        v["obstacle_center"])))
    return dataclasses.replace(p, data=d, lower=lower, upper=upper, distance=distance)
