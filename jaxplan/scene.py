"""Scenes: boxes on a table, hand targets and what each hand does, from `experiments/scenes/*.toml`.

Host-side, immutable; names live here, never in traced data. `Scene.boxes()` gives the JAX
pytree the problems use. Units: mm, rad; RPY as reference §2.2 (R = Rz(roll)·Ry(pitch)·Rx(yaw)).
"""

import dataclasses
import math
from pathlib import Path

import numpy as onp

from ._datafile import DataFileError, Fields, read_toml

from .geometry import check_collision, make_boxes, rpy_from_matrix, rpy_matrix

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
MOVEMENT_STAGES = {  # kind -> (optional stages, required stages); solving order = optional + required
    "reach-to-grasp": ((), ("pre_grasp", "grasp")),
    "transport-insert": (("post_grasp",), ("pre_place", "place")),
    "go-home": ((), ("post_place",)),
}
PARAM_RANGES = {
    "N_t": (2, 200), "beta": (0.0, 1e4), "delta": (0.0, 8.0), "zeta_tar": (0.0, 500.0),
    "zeta_obs": (0.0, 500.0), "gamma": (0.0, 500.0), "psi": (0.0, 500.0), "lambda": (0.0, 1e6),
    "T": (0.0, 60.0), "t_b": (0.01, 0.99), "T_approach": (0.0, 60.0),
}
"""Physical ranges of the movement parameters: N_t steps in [2, 200]; β mm², δ, λ, T and T_approach s
in (lo, hi] (δ ≤ 8 = the largest ‖x_H − x_t‖² + ‖z_H − z_t‖²); the clearances ζ, γ, ψ mm in [0, 500];
t_b in [0.01, 0.99]. Sample counts and trajectory lengths stay bounded (a plan is sampled every 5 ms)."""
_OPEN_BELOW = ("beta", "delta", "lambda", "T", "T_approach")


def validate_movement_params(p: dict):
    """Reject a value of the movement parameters in `p` outside PARAM_RANGES: a ValueError
    "NAME = VALUE: expected RULE"."""
    for name, (lo, hi) in PARAM_RANGES.items():
        if name not in p:
            continue
        v = p[name]
        if name == "N_t":
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise ValueError(f"{name} = {v!r}: expected an integer in [{lo}, {hi}]")
            continue
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"{name} = {v!r}: expected a finite number")
        if name in _OPEN_BELOW and not lo < v <= hi:
            raise ValueError(f"{name} = {v!r}: expected a number in ({lo:g}, {hi:g}]")
        if name not in _OPEN_BELOW and not lo <= v <= hi:
            raise ValueError(f"{name} = {v!r}: expected a number in [{lo:g}, {hi:g}]")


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

    def boxes(self, names=None, model: str = "box"):
        """geometry.Boxes (K,) of the named objects (default: all), in that order, for a collision
        model of geometry.COLLISION_MODELS."""
        boxes = self.objects if names is None else [self.object(n) for n in names]
        return boxes_pytree(boxes, model)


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


def rigid_move(scene: Scene, names, offset=(0.0, 0.0, 0.0), yaw: float = 0.0, pivot=None) -> Scene:
    """A copy of the scene with the named objects and targets moved together as one rigid body: a
    rotation by `yaw` rad about the world z axis through `pivot` (mm; default: the first name's
    position), then a translation by `offset` (mm, world frame). E.g. a column with its grasp target."""
    objects, targets = list(scene.objects), dict(scene.targets)
    offset = onp.asarray(offset, dtype=float)
    if offset.shape != (3,) or not onp.all(onp.isfinite(offset)) or not math.isfinite(yaw):
        raise ValueError(f"rigid_move: offset {offset.tolist()} and yaw {yaw!r}: expected 3 finite "
                         "numbers (mm) and a finite angle (rad)")
    Rz = onp.asarray(rpy_matrix(onp.array([yaw, 0.0, 0.0])))

    def lookup(name):
        for i, b in enumerate(objects):
            if b.name == name:
                return "object", i, b
        if name in targets:
            return "target", name, targets[name]
        raise ValueError(f"rigid_move: no object or target {name!r} in scene {scene.name}")

    items = [lookup(n) for n in names]
    c = items[0][2].position if pivot is None else onp.asarray(pivot, dtype=float)
    for kind, key, item in items:
        moved = dataclasses.replace(item, position=c + Rz @ (item.position - c) + offset,
                                    rpy=rpy_from_matrix(Rz @ item.rotation))
        if kind == "object":
            objects[key] = moved
        else:
            targets[key] = moved
    return dataclasses.replace(scene, objects=tuple(objects), targets=targets)


def boxes_pytree(boxes, model: str = "box"):
    """geometry.Boxes (K,) of a list of scene Boxes for a collision model; K = 0: empty leaves."""
    check_collision(model)
    if not boxes:
        return make_boxes(onp.zeros((0, 3)), onp.zeros((0, 3, 3)), onp.ones((0, 3)), model)
    return make_boxes(onp.stack([b.position for b in boxes]), onp.stack([b.rotation for b in boxes]),
                      onp.stack([b.size for b in boxes]), model)


def _vector(f: Fields, key: str, unit=False, positive=False, bound=1e5):
    v = f.array(key, (3,), positive=positive, bound=bound)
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
    for f in root.subs("objects", nonempty=True):
        name = f.string("name")
        if name in [b.name for b in objects]:
            f.fail("name", name, "a name not used by another object")
        objects.append(Box(name, _vector(f, "position"), _vector(f, "rpy", bound=4 * math.pi),
                           _vector(f, "size", positive=True)))
    for f in root.subs("targets"):
        name = f.string("name")
        if name in targets:
            f.fail("name", name, "a name not used by another target")
        targets[name] = Pose(name, _vector(f, "position"), _vector(f, "rpy", bound=4 * math.pi))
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
            offsets[key] = Offset(_vector(o, "direction", unit=True),
                                  o.number("distance", nonnegative=True, bound=2000.0))
        hands.append(HandTask(obj, grip, grasp, place, offsets))
    if hands[0].object == hands[1].object:
        raise DataFileError(
            f"{path}: field 'hands.left.object' = {hands[1].object!r}: expected an object other "
            "than the right hand's (two-handed carrying is not modelled)"
        )
    movements = []
    for i, f in enumerate(root.subs("movements", nonempty=True)):
        kind = f.string("name", choices=MOVEMENT_KINDS)
        if i >= len(MOVEMENT_KINDS) or kind != MOVEMENT_KINDS[i]:
            f.fail("name", kind, f"movement {i + 1} of the sequence {list(MOVEMENT_KINDS)} (a task is a "
                   f"prefix of it), i.e. {MOVEMENT_KINDS[i] if i < len(MOVEMENT_KINDS) else 'no more'!r}")
        finals = f.raw("finals")
        allowed = MOVEMENT_STAGES[kind]
        if (not isinstance(finals, list) or not all(isinstance(x, str) for x in finals)
                or not set(allowed[1]) <= set(finals) or not set(finals) <= set(allowed[0] + allowed[1])
                or finals != [x for x in allowed[0] + allowed[1] if x in finals]):
            f.fail("finals", finals, f"for {kind}: the stages {list(allowed[1])}, optionally with "
                   f"{list(allowed[0])}, in the order {list(allowed[0] + allowed[1])}")
        params = {}
        for k in MOVEMENT_PARAMS:
            params[k] = f.integer(k) if k == "N_t" else f.number(k)
        try:
            validate_movement_params(params)
        except ValueError as err:
            name = str(err).split(" ", 1)[0]
            f.fail(name, params[name], str(err).split("expected ", 1)[1])
        r = f.sub("radii")
        radii = tuple((r.array(side, (4,), nonnegative=True, bound=500.0),
                       r.number(f"fingers_{side}", nonnegative=True, bound=500.0)) for side in ("right", "left"))
        movements.append(MovementSpec(kind, tuple(finals), params, radii))
    arm_arm = root.raw("arm_arm") if root.has("arm_arm") else True
    if not isinstance(arm_arm, bool):
        root.fail("arm_arm", arm_arm, "true or false")
    root.string("name")
    if root.has("description"):
        root.string("description")
    root.finish()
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
