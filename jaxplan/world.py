"""The world of a task: object poses, the hands' goals, the reach filter, the collision data of
both arms for a movement, carried objects and the exemptions of intended contact. Units: mm, rad.
"""

import dataclasses

import numpy as onp

from . import kinematics as K
from . import problems as P
from ._pytree import canonical
from .geometry import rpy_from_matrix
from .robot import Robot, SphereRadii
from .scene import Box, boxes_pytree

NOT_EXEMPT = 2**30  # ArmsData.exempt_from of a sphere–obstacle pair that is checked
OBSTACLE_BUCKET = 1
"""Each arm's obstacle slots (the reach filter's choice, a value) are padded to the larger of the
two arms' counts, rounded up to a multiple of this: an obstacle leaving or entering one arm's reach
changes values, not the compiled shape, unless it changes that count. 1 keeps the paper's tasks'
rows as they were: with 2, Task 1 (3 obstacles per arm, padded to 4) solved P2a1 in 50 IPOPT
iterations instead of 39, to the same objective (3.5e-16 relative; the padded rows are constants,
so only rounding changed; measured). A batch pads its programs to its largest count."""
HAND_SPHERES = 4  # spheres 5..15 (hand points and fingers) may touch the object they grasp


class UnreachableTarget(ValueError):
    """A hand goal lies beyond the arm's reach (checked before solving)."""


def arm_reach(robot: Robot) -> float:
    """Upper arm + forearm + wrist-to-palm length (mm): 1044 for ARoS."""
    return float(onp.sum(onp.asarray(robot.dh)[0, :, 2]) - onp.asarray(robot.dh)[0, 0, 2])


def obstacle_filter(robot: Robot, boxes, shoulder, margin=5.0):
    """Indices of the boxes an arm can reach: its shoulder lies inside the box's reach ellipsoid
    Σ_k (R_kᵀ(s − c) / (reach + size_k/2 + margin))² < 1 (reference §2.2, with Rᵀ and half sizes)."""
    reach = arm_reach(robot)
    keep = []
    for i, b in enumerate(boxes):
        loc = b.rotation.T @ (onp.asarray(shoulder) - b.position)
        if onp.sum((loc / (reach + b.size / 2 + margin)) ** 2) < 1.0:
            keep.append(i)
    return tuple(keep)


def sphere_radii(mv_radii) -> SphereRadii:
    """SphereRadii of both arms from a movement's radii [(arm (4,), finger), (arm, finger)] (mm)."""
    arm = onp.stack([onp.asarray(mv_radii[s][0]) for s in (0, 1)])
    fingers = onp.stack([onp.full((4, 3), mv_radii[s][1]) for s in (0, 1)])
    return canonical(SphereRadii(arm, fingers))


def moved(box: Box, T_new_old_R, p_old_t, p_new_t) -> Box:
    """The box carried rigidly from a target pose (p_old_t, R_old) to (p_new_t, R_new):
    p' = p'_t + R'R_oldᵀ(p − p_t), R'_obj = R'R_oldᵀR_obj (the intended rotation, QUIRK 11)."""
    R_rel = T_new_old_R
    p = p_new_t + R_rel @ (box.position - p_old_t)
    return Box(box.name, p, rpy_from_matrix(R_rel @ box.rotation), box.size)


def overlaps(box: Box, obj: Box) -> bool:
    """Whether two boxes overlap along the support box's axes (a column standing in a hole of a
    plate overlaps the plate): the carried object's extent is projected on the box's axes."""
    loc = box.rotation.T @ (obj.position - box.position)
    extent = onp.abs(box.rotation.T @ obj.rotation) @ (obj.size / 2)
    return bool(onp.all(onp.abs(loc) < box.size / 2 + extent))


class World:
    """A scene's fixed facts for planning: the hands' grasp shapes and the shoulders, the goals of
    each P#a stage, and the collision data of a movement (`arms_data`)."""

    def __init__(self, scene, robot: Robot, collision: str):
        self.scene, self.robot, self.collision = scene, robot, collision
        r = robot
        self.hands = []  # per side: grasp angle, dHO, closed and open hand vectors
        for side, h in enumerate(scene.hands):
            obj = scene.object(h.object)
            theta, d_ho = K.grasp_closure(r.hand, float(min(obj.size[:2])) / 2.0, h.grip)
            theta, d_ho = float(theta), float(d_ho)
            q_min = onp.asarray(r.q_min)[11 * side + 8:11 * side + 11]
            opened = onp.maximum(theta - float(r.hand.aperture_opening), q_min)
            self.hands.append(dict(theta=theta, d_ho=d_ho, closed=onp.array([0.0, theta, theta, theta]),
                                   open=onp.concatenate([[0.0], opened])))
        self.shoulders = [onp.asarray(p.shoulder) for p in K.posture_points(r, r.q_home)]

    def goal(self, side, stage):
        """(target Pose, point for Hand + dHO·z_H) of a P#a stage for one hand."""
        h = self.scene.hands[side]
        tgt_name = h.grasp_target if stage in ("pre_grasp", "grasp", "post_grasp") else h.place_target
        tgt = self.scene.targets[tgt_name]
        key = {"pre_grasp": "approach", "post_grasp": "retreat", "pre_place": "pre_place",
               "post_place": "post_place"}.get(stage)
        p = tgt.position.copy()
        if key is not None:
            off = h.offsets[key]
            p = p + off.distance * tgt.rotation @ off.direction
        return tgt, p

    def check_reach(self, stage):
        """Raise UnreachableTarget if a goal of this stage is beyond an arm's reach."""
        reach = arm_reach(self.robot)
        for side, name in enumerate(("right", "left")):
            tgt, p = self.goal(side, stage)
            dist = float(onp.linalg.norm(p - self.shoulders[side]))
            d_t = float(onp.linalg.norm(tgt.position - self.shoulders[side]))
            if dist >= reach or d_t >= reach:
                raise UnreachableTarget(
                    f"{name} arm cannot reach {tgt.name} ({stage}): the target is {d_t:.1f} mm and the "
                    f"stage goal {dist:.1f} mm from the {name} shoulder, beyond the arm's reach of "
                    f"{reach:.1f} mm")

    def arms_data(self, params_radii, world, obstacles, other=None, own=None, carried=None) -> P.ArmsData:
        """ArmsData from box lists. other/own: per side Box or None; carried: per side (p, R) or None."""
        kind = self.collision
        kept = [obstacle_filter(self.robot, obstacles, self.shoulders[s]) for s in (0, 1)]
        slots = -(-max(len(k) for k in kept) // OBSTACLE_BUCKET) * OBSTACLE_BUCKET
        index = onp.zeros((2, slots), onp.int32)
        on = onp.zeros((2, slots), bool)
        for s, k in enumerate(kept):
            index[s, :len(k)], on[s, :len(k)] = k, True
        dummy = world[0]
        other_on = other is not None
        own_on = own is not None
        if carried is not None:
            offs, rad = [], []
            for s in (0, 1):
                o, r = K.object_sphere_layout(self.scene.object(self.scene.hands[s].object).size)
                offs.append(o), rad.append(r)
            cp = onp.stack([c[0] for c in carried])
            cR = onp.stack([c[1] for c in carried])
            offsets, radius = onp.stack(offs), onp.array(rad)
        else:
            cp, cR = onp.zeros((2, 3)), onp.tile(onp.eye(3), (2, 1, 1))
            offsets, radius = onp.zeros((2, 0, 3)), onp.zeros(2)
        return canonical(P.ArmsData(  # built on the host, then one transfer
            radii=params_radii, obstacles=boxes_pytree(list(obstacles), kind),
            other_target=boxes_pytree(list(other) if other_on else [dummy, dummy], kind),
            own_target=boxes_pytree(list(own) if own_on else [dummy, dummy], kind),
            carried_p=onp.asarray(cp, float), carried_R=onp.asarray(cR, float),
            carried_offsets=onp.asarray(offsets, float), carried_radius=onp.asarray(radius, float),
            obstacle_index=index, obstacle_on=on, other_target_on=other_on,
            own_target_on=own_on, exact_boxes=kind == "box",
            exempt_from=onp.full((2, len(obstacles)), NOT_EXEMPT, dtype=onp.int32),
        ))

    @staticmethod
    def exempted(ad: P.ArmsData, obstacles, exempt) -> P.ArmsData:
        """`ad` with the exemptions ((side, box name, first sphere), ...) of the boxes in `obstacles`."""
        first = onp.asarray(ad.exempt_from).copy()
        for side, name, k in exempt:
            for i, b in enumerate(obstacles):
                if b.name == name:
                    first[side, i] = min(first[side, i], k)
        return dataclasses.replace(ad, exempt_from=canonical(first))

    def placed(self, side: int) -> Box:
        """The object of `side` at its place pose."""
        h = self.scene.hands[side]
        g_t, pl_t = self.scene.targets[h.grasp_target], self.scene.targets[h.place_target]
        return moved(self.scene.object(h.object), pl_t.rotation @ g_t.rotation.T, g_t.position,
                      pl_t.position)

    def boxes(self, world, carrying):
        """The boxes of the world that are checked in a stage (not the carried objects)."""
        own = [h.object for h in self.scene.hands]
        return tuple(b for n, b in world.items() if not (carrying and n in own))
