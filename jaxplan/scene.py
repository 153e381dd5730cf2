"""Scenes: boxes on a table, hand targets and what each hand does, from `experiments/scenes/*.toml`.

Host-side, immutable; names live here, never in traced data. `Scene.ellipsoids()` gives the JAX
pytree the problems use. Units: mm, rad; RPY as reference §2.2 (R = Rz(roll)·Ry(pitch)·Rx(yaw)).
"""

import dataclasses
from pathlib import Path

import numpy as onp

from ._datafile import DataFileError, Fields, read_toml
import jax.numpy as jnp

from .geometry import ELLIPSOID_SIZES, box_ellipsoid, rpy_matrix

SCENE_DIR = Path(__file__).resolve().parent.parent / "experiments" / "scenes"
GRIPS = ("precision", "full")
STAGE_OFFSETS = ("approach", "retreat", "pre_place", "post_place")


@dataclasses.dataclass(frozen=True)
class Box:
    """A scene object: centre (3,) mm, rpy (3,) rad, full size (3,) mm along its own axes."""

    name: str
    position: onp.ndarray
    rpy: onp.ndarray
    size: onp.ndarray
    collision: str = "inscribed"
    """Which ellipsoid stands for the box in the model (geometry.ELLIPSOID_SIZES)."""

    @property
    def rotation(self) -> onp.ndarray:
        return onp.asarray(rpy_matrix(self.rpy))


@dataclasses.dataclass(frozen=True)
class Pose:
    """A hand goal frame: position (3,) mm, rpy (3,) rad; its z axis is the approach direction."""

    name: str
    position: onp.ndarray
    rpy: onp.ndarray

    @property
    def rotation(self) -> onp.ndarray:
        return onp.asarray(rpy_matrix(self.rpy))


@dataclasses.dataclass(frozen=True)
class Offset:
    """A stage offset: unit direction (3,) in the target frame, distance mm (reference §3.3)."""

    direction: onp.ndarray
    distance: float


@dataclasses.dataclass(frozen=True)
class HandTask:
    """What one hand does in the task: the object, the grip, the grasp and place goals, offsets."""

    object: str
    grip: str
    grasp_target: str
    place_target: str
    offsets: dict  # name in STAGE_OFFSETS -> Offset


FINAL_STAGES = ("pre_grasp", "grasp", "post_grasp", "pre_place", "place", "post_place")
MOVEMENT_KINDS = ("reach-to-grasp", "transport-insert", "go-home")
MOVEMENT_PARAMS = ("N_t", "beta", "delta", "zeta_tar", "zeta_obs", "gamma", "lambda", "T", "t_b")


@dataclasses.dataclass(frozen=True)
class MovementSpec:
    """One movement of a task: its kind, its P#a stages (in solving order) and its parameters.

    params: N_t (steps), beta (mm²), delta, zeta_tar, zeta_obs, gamma (mm), lambda, T (s), t_b.
    radii: per arm (arm radii (4,), finger radius) in mm.
    """

    name: str
    finals: tuple
    params: dict
    radii: tuple


@dataclasses.dataclass(frozen=True)
class Scene:
    """Objects, named targets, the two hands' tasks (index 0 = right, 1 = left) and the movements."""

    name: str
    description: str
    objects: tuple
    targets: dict
    hands: tuple
    path: Path
    movements: tuple = ()
    arm_arm: bool = True

    def object(self, name: str) -> Box:
        for box in self.objects:
            if box.name == name:
                return box
        raise KeyError(f"scene {self.name}: no object {name!r}; objects: {self.object_names}")

    @property
    def object_names(self) -> tuple:
        return tuple(b.name for b in self.objects)

    def ellipsoids(self, names=None, kind: str = "scene"):
        """Ellipsoid pytree (K,) of the named objects (default: all), in that order.

        kind: "scene" (each object's own `collision` setting), "inscribed" or "enclosing" (all).
        """
        boxes = self.objects if names is None else [self.object(n) for n in names]
        return boxes_ellipsoids(boxes, kind)


def with_offsets(scene: Scene, offsets: dict) -> Scene:
    """A copy of the scene with objects or targets moved: offsets {name: (dx, dy, dz) mm, world frame}.

    A name is looked up among the objects first, then the targets. Moving an object does not move
    its hand target (give both to move a grasped column with its goal).
    """
    objects, targets = list(scene.objects), dict(scene.targets)
    for name, d in offsets.items():
        d = onp.asarray(d, dtype=float)
        if d.shape != (3,) or not onp.all(onp.isfinite(d)):
            raise ValueError(f"offset of {name!r} = {d.tolist()}: expected 3 finite numbers (mm)")
        idx = [i for i, b in enumerate(objects) if b.name == name]
        if idx:
            b = objects[idx[0]]
            objects[idx[0]] = dataclasses.replace(b, position=b.position + d)
        elif name in targets:
            targets[name] = dataclasses.replace(targets[name], position=targets[name].position + d)
        else:
            raise ValueError(f"offset of {name!r}: no such object or target in scene {scene.name}; "
                             f"objects: {list(scene.object_names)}, targets: {sorted(targets)}")
    return dataclasses.replace(scene, objects=tuple(objects), targets=targets)


def boxes_ellipsoids(boxes, kind: str = "scene"):
    """Ellipsoid pytree (K,) of a list of Boxes; K = 0 gives empty leaves."""
    if kind != "scene" and kind not in ELLIPSOID_SIZES:
        raise ValueError(f"ellipsoid: expected 'scene' or one of {sorted(ELLIPSOID_SIZES)}, got {kind!r}")
    if not boxes:
        return box_ellipsoid(onp.zeros((0, 3)), onp.zeros((0, 3, 3)), onp.ones((0, 3)))
    ell = box_ellipsoid(onp.stack([b.position for b in boxes]), onp.stack([b.rotation for b in boxes]),
                        onp.stack([b.size for b in boxes]))
    scale = [ELLIPSOID_SIZES[b.collision if kind == "scene" else kind] for b in boxes]
    return dataclasses.replace(ell, scale=jnp.asarray(scale))


def _vector(f: Fields, key: str, unit=False, positive=False):
    v = f.array(key, (3,), positive=positive)
    if unit and abs(onp.linalg.norm(v) - 1.0) > 1e-3:
        f.fail(key, v.tolist(), "a unit vector (norm 1 within 1e-3)")
    return v


def load_scene(name_or_path) -> Scene:
    """Load and validate a scene: `experiments/scenes/<name>.toml` or a path to a TOML file.

    Errors (`DataFileError`) name the file, the field and the value: missing fields, wrong shapes,
    non-finite numbers, non-positive sizes, duplicate names, and references to unknown objects
    or targets.
    """
    path = Path(name_or_path)
    if not path.is_file() and (SCENE_DIR / f"{name_or_path}.toml").is_file():
        path = SCENE_DIR / f"{name_or_path}.toml"
    root = Fields(read_toml(path), path)
    objects, targets = [], {}
    for f in root.subs("objects"):
        name = f.string("name")
        if name in [b.name for b in objects]:
            f.fail("name", name, "a name not used by another object")
        collision = f.string("collision", choices=ELLIPSOID_SIZES) if f.has("collision") else "inscribed"
        objects.append(Box(name, _vector(f, "position"), _vector(f, "rpy"),
                           _vector(f, "size", positive=True), collision))
    for f in root.subs("targets"):
        name = f.string("name")
        if name in targets:
            f.fail("name", name, "a name not used by another target")
        targets[name] = Pose(name, _vector(f, "position"), _vector(f, "rpy"))
    hands_f = root.sub("hands")
    hands = []
    for side in ("right", "left"):
        h = hands_f.sub(side)
        obj = h.string("object", choices=[b.name for b in objects])
        grip = h.string("grip", choices=GRIPS)
        grasp = h.string("grasp_target", choices=targets)
        place = h.string("place_target", choices=targets)
        offsets = {}
        for key in STAGE_OFFSETS:
            o = h.sub(key)
            offsets[key] = Offset(_vector(o, "direction", unit=True), o.number("distance", nonnegative=True))
        hands.append(HandTask(obj, grip, grasp, place, offsets))
    if hands[0].object == hands[1].object:
        raise DataFileError(
            f"{path}: field 'hands.left.object' = {hands[1].object!r}: expected an object other "
            "than the right hand's (two-handed carrying is not modelled)"
        )
    movements = []
    if root.has("movements"):
        for f in root.subs("movements"):
            kind = f.string("name", choices=MOVEMENT_KINDS)
            finals = f.raw("finals")
            if not isinstance(finals, list) or not finals or any(x not in FINAL_STAGES for x in finals):
                f.fail("finals", finals, f"a non-empty list of stages from {list(FINAL_STAGES)}")
            params = {"N_t": f.integer("N_t", 2, 200)}
            for k in MOVEMENT_PARAMS[1:]:
                params[k] = f.number(k, nonnegative=True)
            if not 0.0 < params["t_b"] < 1.0:
                f.fail("t_b", params["t_b"], "a number in (0, 1)")
            if params["T"] <= 0:
                f.fail("T", params["T"], "a duration > 0 s")
            r = f.sub("radii")
            radii = tuple((r.array(side, (4,), nonnegative=True), r.number(f"fingers_{side}", nonnegative=True))
                          for side in ("right", "left"))
            movements.append(MovementSpec(kind, tuple(finals), params, radii))
    arm_arm = root.raw("arm_arm") if root.has("arm_arm") else True
    if not isinstance(arm_arm, bool):
        root.fail("arm_arm", arm_arm, "true or false")
    return Scene(
        movements=tuple(movements),
        arm_arm=arm_arm,
        name=root.string("name"),
        description=root.string("description") if root.has("description") else "",
        objects=tuple(objects),
        targets=targets,
        hands=tuple(hands),
        path=path,
    )


__all__ = ["Scene", "Box", "Pose", "HandTask", "Offset", "MovementSpec", "load_scene"]
