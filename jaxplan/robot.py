"""The dual arm-hand robot as an immutable pytree, loaded from `robot/<name>/robot.toml`.

Units: mm, rad. Arm index 0 = right (R), 1 = left (L). Posture layout (22,):
`[R arm 1..7, R hand (spread, F1, F2, F3), L arm 1..7, L hand (spread, F1, F2, F3)]`.
"""

import math
from pathlib import Path

import jax.numpy as jnp
import numpy as onp

from ._datafile import DataFileError, Fields, read_toml
from ._pytree import pytree_dataclass, static

RIGHT, LEFT = 0, 1
SIDES = ("right", "left")
NUM_JOINTS = 22
ARM_DOF, HAND_DOF = 7, 4
ROBOT_DIR = Path(__file__).resolve().parent.parent / "robot"


def arm_slice(side: int) -> slice:
    """Indices of the 7 arm joints of `side` in the 22-vector."""
    return slice(11 * side, 11 * side + ARM_DOF)


def hand_slice(side: int) -> slice:
    """Indices of the 4 hand joints (spread, F1, F2, F3) of `side` in the 22-vector."""
    return slice(11 * side + ARM_DOF, 11 * side + 11)


@pytree_dataclass
class BarrettHand:
    """Barrett hand constants (reference §1.7). Lengths mm, angles rad."""

    max_aperture: jnp.ndarray
    Aw: jnp.ndarray
    A1: jnp.ndarray
    A2: jnp.ndarray
    A3: jnp.ndarray
    D3: jnp.ndarray
    phi2: jnp.ndarray
    phi3: jnp.ndarray
    r_k: jnp.ndarray
    """Spread sign of each finger, (3,)."""
    j_k: jnp.ndarray
    """Base orientation sign of each finger, (3,)."""
    distal_ratio: jnp.ndarray
    """Coupled distal joint angle / proximal angle (1/3)."""
    aperture_opening: jnp.ndarray
    """Pre-grasp finger opening (AP), rad."""


@pytree_dataclass
class SphereRadii:
    """Radii (mm) of the 15-sphere model of one arm (reference §2.1); batch-able with a leading axis."""

    arm: jnp.ndarray
    """(r_shoulder, r_elbow, r_wrist, r_hand), (..., 4)."""
    fingers: jnp.ndarray
    """(..., 4, 3): rows base, knuckle, distal, tip; columns fingers 1..3."""


@pytree_dataclass
class Robot:
    """Kinematic and collision data of the robot. All leaves are arrays; only `name` is static."""

    dh: jnp.ndarray
    """Modified DH table per arm, (2, 7, 3): columns alpha [rad], a [mm], d [mm]."""
    T_world_base: jnp.ndarray
    """World -> arm base transforms, (2, 4, 4), mm."""
    q_min: jnp.ndarray
    """Lower joint limits, (22,), rad."""
    q_max: jnp.ndarray
    """Upper joint limits, (22,), rad."""
    q_home: jnp.ndarray
    """Home (initial) posture, (22,), rad."""
    hand: BarrettHand
    torso_center: jnp.ndarray
    """(3,) mm."""
    torso_size: jnp.ndarray
    """Full box size of the torso, (3,) mm; the body constraint uses size[:2] / 2."""
    radii: SphereRadii
    """Default sphere radii per arm, leaves with leading axis 2."""
    name: str = static()
    point_frames: tuple = static(default=(1, 3, 5, 7))
    """DH frames whose origins are shoulder, elbow, wrist, hand."""


def load_robot(name_or_path="aros") -> Robot:
    """Load a robot from `robot/<name>/robot.toml`, a directory holding robot.toml, or a file path.

    Every missing or malformed field raises `DataFileError` naming the file, the field and the value.
    """
    path = Path(name_or_path)
    if not path.exists() and (ROBOT_DIR / str(name_or_path)).is_dir():
        path = ROBOT_DIR / str(name_or_path)
    if path.is_dir():
        path = path / "robot.toml"
    root = Fields(read_toml(path), path)
    name = root.string("name")

    arm = root.sub("arm")
    alpha, a, d = (arm.array(k, (7,)) for k in ("dh_alpha", "dh_a", "dh_d"))
    dh = onp.stack([alpha, a, d], axis=-1)
    frame_keys = ("shoulder_frame", "elbow_frame", "wrist_frame", "hand_frame")
    frames = tuple(arm.integer(k, 1, 7) for k in frame_keys)
    for k, lo, hi in zip(frame_keys[1:], frames[:-1], frames[1:]):
        if hi <= lo:
            arm.fail(k, hi, f"a frame after the previous point's frame {lo} (shoulder < elbow < wrist < hand)")
    arm.array("dh_alpha", (7,), bound=2 * math.pi)

    T, q_min, q_max, q_home = [], [], [], []
    for side in SIDES:
        s = root.sub(side)
        T_side = s.array("T_world_base", (4, 4))
        R = T_side[:3, :3]
        if (not onp.allclose(R @ R.T, onp.eye(3), atol=1e-4) or not onp.allclose(T_side[3], [0, 0, 0, 1])
                or onp.linalg.det(R) < 0):
            s.fail("T_world_base", T_side.tolist(), "a rigid transform (a proper rotation: orthonormal, det +1)")
        lo, hi, home = (s.array(k, (11,), bound=2 * math.pi) for k in ("q_min", "q_max", "q_home"))
        if onp.any(lo >= hi):
            s.fail("q_max", hi.tolist(), f"every entry > q_min = {lo.tolist()}")
        if onp.any(home < lo) or onp.any(home > hi):
            s.fail("q_home", home.tolist(), "a posture within [q_min, q_max]")
        T.append(T_side), q_min.append(lo), q_max.append(hi), q_home.append(home)

    h = root.sub("hand")
    hand = BarrettHand(
        **{k: jnp.asarray(h.number(k, positive=True)) for k in ("max_aperture", "Aw", "A1", "A2", "A3")},
        D3=jnp.asarray(h.number("D3", nonnegative=True)),
        phi2=jnp.asarray(h.number("phi2", bound=2 * math.pi)),
        phi3=jnp.asarray(h.number("phi3", bound=2 * math.pi)),
        r_k=jnp.asarray(_signs(h, "r_k", (-1.0, 0.0, 1.0))),
        j_k=jnp.asarray(_signs(h, "j_k", (-1.0, 1.0))),
        distal_ratio=jnp.asarray(h.number("distal_ratio", positive=True, bound=10.0)),
        aperture_opening=jnp.asarray(h.number("aperture_opening", nonnegative=True, bound=math.pi)),
    )
    torso = root.sub("torso")
    spheres = root.sub("spheres")
    arm_r = spheres.array("arm", (4,), nonnegative=True)
    fing_r = spheres.array("fingers", (4, 3), nonnegative=True)
    torso_center, torso_size = torso.array("center", (3,)), torso.array("size", (3,), positive=True)
    root.finish()
    return Robot(
        dh=jnp.asarray(onp.stack([dh, dh])),
        T_world_base=jnp.asarray(onp.stack(T)),
        q_min=jnp.asarray(onp.concatenate(q_min)),
        q_max=jnp.asarray(onp.concatenate(q_max)),
        q_home=jnp.asarray(onp.concatenate(q_home)),
        hand=hand,
        torso_center=jnp.asarray(torso_center),
        torso_size=jnp.asarray(torso_size),
        radii=SphereRadii(arm=jnp.asarray(onp.stack([arm_r, arm_r])),
                          fingers=jnp.asarray(onp.stack([fing_r, fing_r]))),
        name=name,
        point_frames=frames,
    )


def _signs(f, key: str, allowed) -> onp.ndarray:
    """A (3,) array of signs from `allowed` (the finger chain's r_k and j_k)."""
    v = f.array(key, (3,))
    if not all(x in allowed for x in v):
        f.fail(key, v.tolist(), f"three signs from {list(allowed)}")
    return v


def check_posture(q, robot: Robot | None = None, name: str = "q") -> onp.ndarray:
    """Validate a host-side posture (22,) in rad; optionally against the robot's joint limits."""
    q = onp.asarray(q, dtype=onp.float64)
    if q.shape != (NUM_JOINTS,):
        raise ValueError(f"{name}: expected a posture of shape (22,) in rad, got shape {q.shape}")
    if not onp.all(onp.isfinite(q)):
        raise ValueError(f"{name}: expected finite joint angles, got {q.tolist()}")
    return q


__all__ = ["Robot", "BarrettHand", "SphereRadii", "load_robot", "DataFileError"]
