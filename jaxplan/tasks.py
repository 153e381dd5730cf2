"""Whole tasks: sequences of movements, each a chain of P#a problems and one P#b, solved with IPOPT.

A movement (scene `[[movements]]`) lists its final-posture stages in solving order, e.g.
reach-to-grasp = (pre_grasp, grasp): P#a(k+1) takes P#a(k)'s solution as reference and initial
guess. Its trajectory is made of stages, all eq. (1) with static ends:
  retreat  (min-jerk, no bounce) from the movement's start to a leading post_* posture, if any;
  plan     (min-jerk + bounce from P#b) to the pre_* posture (or home, for go-home);
  approach (min-jerk, no bounce) from the pre_* posture to the final grasp/place posture.
Fingers open (by the hand's `aperture_opening`) before grasping, close on the object in the approach,
and open again in the retreat after placing. Units: mm, rad, s.
"""

import dataclasses
import math
import time

import jax.numpy as jnp
import numpy as onp

from . import ipopt
from . import strategies as S
from . import kinematics as K
from . import problems as P
from .robot import Robot, SphereRadii, load_robot
from .geometry import check_collision, rpy_from_matrix
from .scene import Box, Scene, boxes_pytree, load_scene, validate_movement_params
from .solution import STATUS_OK
from .trajectory import BOUNCE_KINDS, Boundary, evaluate, static_boundary

# Row scaling handed to IPOPT (the problem is unchanged): mm² rows in units of about (100 mm)².
FAMILY_SCALING = {"hand_position": 1e-4, "arm_arm": 1e-5}
SCREEN_SCALING = {"hand_position": 1e-4, "arm_arm": 1e-4}
"""Row screening compares c·g with the threshold; arm–arm rows ‖p_L − p_R‖² − R² (mm²) are
divided by about R² = (r_L + r_R + γ)² ≈ (100 mm)², so that, like the ellipsoid rows, c·g + 1 is a
squared distance in units of the clearance."""
BOX_SCALING = {"ipopt": 0.02, "screen": 1.0 / 30.0}
"""Exact box rows (mm): IPOPT sees them in units of 50 mm (their gradient then has the size of the
ellipsoid rows' near a column); screening carries those within 300 mm of their clearance at the
threshold 10 (about where it carries a column's ellipsoid rows)."""
NOT_EXEMPT = 2**30  # ArmsData.exempt_from of a sphere–obstacle pair that is checked
SAMPLE_BUCKET = 4  # P#b sample counts are padded to a multiple of this (refinement re-uses compiles)
HAND_SPHERES = 4  # spheres 5..15 (hand points and fingers) may touch the object they grasp
PRESET_SPACER = {"default": 0.0, "hump": math.radians(1.0)}
PAPER = {  # the paper's Tables 2-3: problem -> (N, N_t, M, Obj, CPU s)
    "task1": {"P1a1": (14, None, 226, 17.997, 0.87), "P1a2": (14, None, 226, 0.61, 0.43),
              "P1b": (18, 15, 2406, 0.085, 1.01), "P2a1": (14, None, 226, 4.106, 0.63),
              "P2a2": (14, None, 226, 3.362, 0.41), "P2b": (14, 20, 1984, 0.021, 1.14),
              "P3a1": (14, None, 272, 0.077, 0.62), "P3b": (18, 10, 1531, 0.034, 1.53)},
    "task2": {"P1a1": (14, None, 151, 15.886, 0.33), "P1a2": (14, None, 151, 0.102, 0.40),
              "P1b": (18, 20, 1597, 0.137, 2.17), "P2a1": (14, None, 151, 0.102, 0.56),
              "P2a2": (14, None, 151, 1.40, 0.31), "P2a3": (14, None, 116, 0.124, 0.22),
              "P2b": (14, 10, 1792, 0.033, 2.34), "P3a1": (14, None, 116, 0.421, 0.56),
              "P3b": (18, 10, 566, 0.196, 0.67)},
}


class UnreachableTarget(ValueError):
    """A hand goal lies beyond the arm's reach (checked before solving)."""


@dataclasses.dataclass
class ProblemResult:
    """One solved P#a or P#b. Times in s; slacks per family (units of the family, see problems)."""

    name: str
    kind: str
    N: int
    N_t: int | None
    added_samples: int
    M: int
    objective: float
    status: int
    message: str
    iterations: int
    solve_time: float
    compile_time: float
    max_violation: float
    min_slack: dict
    eval_time: float
    x: onp.ndarray
    hand_errors: dict | None = None
    rows_passed: int = 0
    """Rows IPOPT carried after screening (M counts the model's rows)."""
    solves: int = 1
    fallback: dict | None = None
    """Set when the first IPOPT solve failed: P#a the reach-then-solve fallback and any retries
    (`retries`), P#b the retries with other IPOPT options."""
    start: dict | None = None
    """How the initial guess was found (P#a: the hand-pose IK start; its time is in solve_time)."""
    violated: dict = dataclasses.field(default_factory=dict)
    """Families whose rows break problems.ROW_TOLERANCE at the returned x, with the violation."""

    @property
    def success(self) -> bool:
        """IPOPT reported success (status 0 or 1) and every row and bound holds within tolerance."""
        return self.status in STATUS_OK and not self.violated

    def to_dict(self) -> dict:
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "x"}
        out["x"] = onp.asarray(self.x).tolist()
        return out


@dataclasses.dataclass
class Stage:
    """A piece of the trajectory: eq. (1) over [t0, t0 + T] with its collision context."""

    movement: int
    name: str
    t0: float
    boundary: Boundary
    bounce: str
    check: "CheckContext"
    N_t: int


@dataclasses.dataclass
class CheckContext:
    """What the verification checks along a stage (the model's families and the true boxes)."""

    arms: P.ArmsData
    eps_obs: float
    eps_tar: float
    psi: float
    arm_arm: bool
    own_schedule: str | None  # "approach", "retreat" or None
    zeta_own: float
    boxes: tuple  # Box objects in the world during the stage
    exempt: tuple  # ((side, box name, first sphere index), ...): spheres from that index on are not
    # checked against that true box (intended contact: fingers on the grasped object, a carried
    # column going into its hole)
    carried_names: tuple  # names of carried objects (not in `boxes`)


@dataclasses.dataclass
class Plan:
    """A planned task: problems in solving order, trajectory stages, parameters, verification."""

    task: str
    problems: list
    stages: list
    params: dict
    verification: dict | None = None
    refinements: dict = dataclasses.field(default_factory=dict)
    times: dict = dataclasses.field(default_factory=dict)
    """Wall times of plan_task, s: "planning" (problems posed, compiled, solved, refined) and
    "verification"."""

    @property
    def duration(self) -> float:
        last = self.stages[-1]
        return last.t0 + float(last.boundary.T)

    def sample(self, dt: float = 0.01):
        """t (K,), θ, θ̇, θ̈ (K, 22) of the whole task on a grid of step ≤ dt s (stage ends included)."""
        ts, pos, vel, acc = [], [], [], []
        for i, st in enumerate(self.stages):
            T = float(st.boundary.T)
            n = max(2, int(math.ceil(T / dt)) + 1)
            t = onp.linspace(0.0, T, n)
            if i > 0:
                t = t[1:]
            p, v, a = (onp.asarray(z) for z in evaluate(st.boundary, t, st.bounce))
            ts.append(st.t0 + t), pos.append(p), vel.append(v), acc.append(a)
        return onp.concatenate(ts), onp.concatenate(pos), onp.concatenate(vel), onp.concatenate(acc)

    def result(self, name: str) -> ProblemResult:
        for r in self.problems:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def all_solved(self) -> bool:
        return all(r.success for r in self.problems)


# --------------------------------------------------------------------------- parameters


def movement_params(scene: Scene, overrides: dict | None = None) -> list:
    """Per-movement parameter dicts from the scene, with overrides applied.

    overrides: {"zeta_obs": 5.0} applies to every movement; {"m2.N_t": 15} to movement 2 only.
    Names: N_t, beta, delta, zeta_tar, zeta_obs, gamma, psi, lambda, T, t_b, T_approach.
    psi (mm), the arm-arm clearance ψ(t_i) along the trajectory, defaults to gamma (the final
    posture's arm-arm clearance γ).
    """
    out = []
    for i, mv in enumerate(scene.movements):
        p = dict(mv.params)
        p["T_approach"] = 0.5
        p["psi"] = None
        out.append(p)
    for key, value in (overrides or {}).items():
        target = range(len(out))
        name = key
        if "." in key:
            head, name = key.split(".", 1)
            if not (head.startswith("m") and head[1:].isdigit() and 1 <= int(head[1:]) <= len(out)):
                raise ValueError(f"parameter {key!r}: expected a movement prefix m1..m{len(out)}")
            target = [int(head[1:]) - 1]
        if name not in out[0]:
            raise ValueError(f"parameter {key!r}: unknown; expected one of {sorted(out[0])}")
        for i in target:
            out[i][name] = value
    for i, p in enumerate(out):
        if p["psi"] is None:
            p["psi"] = p["gamma"]
        validate_params(p, f"movement {i + 1}")
    return out


def final_name(movement: int, k: int) -> str:
    """The paper's name of the k-th P#a (0-based) of a movement (0-based): P1a1, P2a3, ..."""
    return f"P{movement + 1}a{k + 1}"


def bounce_name(movement: int) -> str:
    """The paper's name of a movement's (0-based) P#b: P1b, P2b, ..."""
    return f"P{movement + 1}b"


def problem_names(scene: Scene, movements: int | None = None) -> list:
    """The problems of the first `movements` movements (all when None), in solving order."""
    return [name for i, mv in enumerate(scene.movements[:movements])
            for name in [final_name(i, k) for k in range(len(mv.finals))] + [bounce_name(i)]]


def validate_params(p: dict, where: str):
    """Reject invalid parameter values (scene.PARAM_RANGES) with a message naming the field, the
    value and the rule."""
    try:
        validate_movement_params(p)
    except ValueError as err:
        raise ValueError(f"{where}: parameter {err}") from None


def check_options(**opts):
    """Refuse a planner option outside its choices or range, naming it, before any work: preset,
    bounce, collision, start (choices), screen (None or a finite threshold > 0), the flags (True or
    False) and max_refinements, fine_factor, retries (integers)."""
    choices = {"preset": tuple(ipopt.PRESETS), "bounce": BOUNCE_KINDS, "start": S.START_METHODS}
    for name, value in opts.items():
        if name == "collision":
            check_collision(value)
        elif name in choices:
            if value not in choices[name]:
                raise ValueError(f"{name}: expected one of {list(choices[name])}, got {value!r}")
        elif name == "screen":
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not math.isfinite(value) or value <= 0):
                raise ValueError(f"screen = {value!r}: expected a finite threshold > 0, or None (0 on "
                                 "the command line) to carry every row")
        elif name in ("max_refinements", "fine_factor", "retries"):
            low = 2 if name == "fine_factor" else 0
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= 100:
                raise ValueError(f"{name} = {value!r}: expected an integer in [{low}, 100]")
        elif not isinstance(value, bool):
            raise ValueError(f"{name} = {value!r}: expected True or False")


# --------------------------------------------------------------------------- scene helpers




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


def _radii(mv_radii) -> SphereRadii:
    arm = onp.stack([onp.asarray(mv_radii[s][0]) for s in (0, 1)])
    fingers = onp.stack([onp.full((4, 3), mv_radii[s][1]) for s in (0, 1)])
    return SphereRadii(jnp.asarray(arm), jnp.asarray(fingers))


def _moved(box: Box, T_new_old_R, p_old_t, p_new_t) -> Box:
    """The box carried rigidly from a target pose (p_old_t, R_old) to (p_new_t, R_new):
    p' = p'_t + R'R_oldᵀ(p − p_t), R'_obj = R'R_oldᵀR_obj (the intended rotation, QUIRK 11)."""
    R_rel = T_new_old_R
    p = p_new_t + R_rel @ (box.position - p_old_t)
    return Box(box.name, p, rpy_from_matrix(R_rel @ box.rotation), box.size)


# --------------------------------------------------------------------------- the planner


class TaskPlanner:
    """Plans a task of a scene with IPOPT; keeps the world state (object poses) between movements."""

    def __init__(self, scene, robot=None, overrides=None, preset="default", bounce="paper",
                 collision="box", refine=True, max_refinements=10, fine_factor=10,
                 ipopt_options=None, screen=10.0, row_scaling=True, dry=False, movements=None,
                 start="ik", known_optimum=True, least_distance=True, retries=0):
        self.scene = load_scene(scene) if isinstance(scene, str) else scene
        self.robot = load_robot("aros") if robot is None else robot
        check_options(preset=preset, bounce=bounce, collision=collision, start=start)
        self.params = movement_params(self.scene, overrides)
        n = len(self.params)
        if movements is not None and (isinstance(movements, bool) or not isinstance(movements, int)
                                      or not 1 <= movements <= n):
            raise ValueError(f"movements = {movements!r}: expected an integer in 1..{n} (plan the "
                             f"first k movements of {self.scene.name})")
        self.movements = n if movements is None else movements
        self.preset, self.bounce, self.collision = preset, bounce, collision
        exact = collision == "box"
        self.row_scaling_table = {**FAMILY_SCALING, **({f: BOX_SCALING["ipopt"] for f in P.BOX_ROW_FAMILIES}
                                                      if exact else {})}
        self.screen_scaling_table = {**SCREEN_SCALING, **({f: BOX_SCALING["screen"] for f in P.BOX_ROW_FAMILIES}
                                                         if exact else {})}
        self.refine, self.max_refinements, self.fine_factor = refine, max_refinements, fine_factor
        check_options(screen=screen, refine=refine, row_scaling=row_scaling, dry=dry,
                      known_optimum=known_optimum, least_distance=least_distance,
                      max_refinements=max_refinements, fine_factor=fine_factor, retries=retries)
        self.solver = ipopt.IpoptSolver(preset, ipopt_options)
        self.policy = S.SolvePolicy(start=start, known_optimum=known_optimum, least_distance=least_distance,
                                    screen=screen, screen_scaling=tuple(self.screen_scaling_table.items()),
                                    retries=retries, dry=dry)
        """How problems are solved (strategies.SolvePolicy); `retries`: P#a after a failed solve and
        the reaching fallback, IPOPT again from the multi-start IK of up to this many further seed
        sets (each: the previous posture, θ_ref, 6 random draws); P#b IPOPT again from x0 with up to
        this many of ipopt.RETRY_OPTIONS."""
        self.row_scaling = row_scaling
        self.dry = dry
        self.posed = []
        """`strategies.Posed` of every problem, in solving order (a refined P#b once per solve)."""
        r = self.robot
        self.hands = []  # per side: grasp angle, dHO, closed and open hand vectors
        for side, h in enumerate(self.scene.hands):
            obj = self.scene.object(h.object)
            theta, d_ho = K.grasp_closure(r.hand, float(min(obj.size[:2])) / 2.0, h.grip)
            theta, d_ho = float(theta), float(d_ho)
            q_min = onp.asarray(r.q_min)[11 * side + 8:11 * side + 11]
            opened = onp.maximum(theta - float(r.hand.aperture_opening), q_min)
            self.hands.append(dict(theta=theta, d_ho=d_ho, closed=onp.array([0.0, theta, theta, theta]),
                                   open=onp.concatenate([[0.0], opened])))
        self.shoulders = [onp.asarray(p.shoulder) for p in K.posture_points(r, r.q_home)]

    # ----------------------------------------------------------------- goals
    def _goal(self, side, stage):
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
            tgt, p = self._goal(side, stage)
            dist = float(onp.linalg.norm(p - self.shoulders[side]))
            d_t = float(onp.linalg.norm(tgt.position - self.shoulders[side]))
            if dist >= reach or d_t >= reach:
                raise UnreachableTarget(
                    f"{name} arm cannot reach {tgt.name} ({stage}): the target is {d_t:.1f} mm and the "
                    f"stage goal {dist:.1f} mm from the {name} shoulder, beyond the arm's reach of "
                    f"{reach:.1f} mm")

    # ----------------------------------------------------------------- arm data
    def _arms_data(self, params_radii, world, obstacles, other=None, own=None, carried=None) -> P.ArmsData:
        """ArmsData from box lists. other/own: per side Box or None; carried: per side (p, R) or None."""
        kind = self.collision
        rows = tuple(obstacle_filter(self.robot, obstacles, self.shoulders[s]) for s in (0, 1))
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
        return P.ArmsData(
            radii=params_radii, obstacles=boxes_pytree(list(obstacles), kind),
            other_target=boxes_pytree(list(other) if other_on else [dummy, dummy], kind),
            own_target=boxes_pytree(list(own) if own_on else [dummy, dummy], kind),
            carried_p=jnp.asarray(cp), carried_R=jnp.asarray(cR), carried_offsets=jnp.asarray(offsets),
            carried_radius=jnp.asarray(radius), obstacle_rows=rows, other_target_on=other_on,
            own_target_on=own_on, exact_boxes=kind == "box",
            exempt_from=jnp.full((2, len(obstacles)), NOT_EXEMPT, dtype=jnp.int32),
        )

    @staticmethod
    def _exempted(ad: P.ArmsData, obstacles, exempt) -> P.ArmsData:
        """`ad` with the exemptions ((side, box name, first sphere), ...) of the boxes in `obstacles`."""
        first = onp.asarray(ad.exempt_from).copy()
        for side, name, k in exempt:
            for i, b in enumerate(obstacles):
                if b.name == name:
                    first[side, i] = min(first[side, i], k)
        return dataclasses.replace(ad, exempt_from=jnp.asarray(first))

    # ----------------------------------------------------------------- P#a
    def pose_final(self, name, stage, p, ad, q_ref, q_hand, x0) -> S.Posed:
        """P#a of a stage posed: goals of both hands, parameters p, collision data ad; x0 the start."""
        self.check_reach(stage)
        gp, gx, gz = [], [], []
        for side in (0, 1):
            tgt, point = self._goal(side, stage)
            R = tgt.rotation
            gp.append(point), gx.append(R[:, 0]), gz.append(R[:, 2])
        d = P.FinalData(
            robot=self.robot, q_ref=jnp.asarray(q_ref), q_hand=jnp.asarray(q_hand),
            lam=jnp.full(14, float(p["lambda"])), arms=ad, goal_pos=jnp.asarray(onp.array(gp)),
            goal_x=jnp.asarray(onp.array(gx)), goal_z=jnp.asarray(onp.array(gz)),
            d_ho=jnp.asarray([self.hands[s]["d_ho"] for s in (0, 1)]),
            beta=jnp.full(2, float(p["beta"])), delta=jnp.full(2, float(p["delta"])),
            zeta_obs=jnp.asarray(float(p["zeta_obs"])), zeta_tar=jnp.asarray(float(p["zeta_tar"])),
            gamma=jnp.asarray(float(p["gamma"])), arm_arm=self.scene.arm_arm,
        )
        lo, hi = P.final_bounds(self.robot, PRESET_SPACER[self.preset])
        prog = P.final_program(d, lo, hi, self._row_scaling())
        return S.Posed(name, "P#a", prog, onp.asarray(x0, float))

    def solve_final(self, name, stage, p, ad, q_ref, q_hand, x0):
        """Generator: yields the posed P#a, receives it solved; returns (ProblemResult, data, θ_f)."""
        posed = self.pose_final(name, stage, p, ad, q_ref, q_hand, x0)
        self.posed.append(posed)
        solved = yield posed
        prog, sol = posed.program, solved.solution
        d, x = prog.data, onp.asarray(sol.x)
        lo, hi = onp.asarray(prog.lower), onp.asarray(prog.upper)
        fam = prog.layout.family_values(sol.g)
        slack = {k: float(v.min()) for k, v in fam.items() if v.size}
        slack["joint_limits"] = float(min(onp.min(x - lo), onp.min(hi - x)))
        q = onp.asarray(P.final_posture(jnp.asarray(x), d))
        result = _result(name, "P#a", 14, None, 0, prog.layout.m, solved, int(sol.iterations), solved.stats,
                         slack, ad.exact_boxes, self.hand_errors(q, d))
        return result, d, q

    def hand_errors(self, q, d: P.FinalData) -> dict:
        """Final hand pose errors of a P#a posture: position (mm), axis errors (norms), and the
        problem's tolerances: ‖e‖² ≤ β (mm²) and ‖x_H − x_t‖² + ‖z_H − z_t‖² ≤ δ."""
        pts = K.posture_points(self.robot, q)
        out = {}
        for side, nm in enumerate(("right", "left")):
            pt = pts[side]
            R = onp.asarray(pt.R_hand)
            e = onp.asarray(pt.hand) + float(d.d_ho[side]) * R[:, 2] - onp.asarray(d.goal_pos[side])
            ex = float(onp.linalg.norm(R[:, 0] - onp.asarray(d.goal_x[side])))
            ez = float(onp.linalg.norm(R[:, 2] - onp.asarray(d.goal_z[side])))
            out[nm] = {"position_mm": float(onp.linalg.norm(e)), "x_axis": ex, "z_axis": ez,
                       "beta_mm2": float(d.beta[side]), "orientation": ex**2 + ez**2,
                       "delta": float(d.delta[side])}
        return out

    def _row_scaling(self) -> dict | None:
        return self.row_scaling_table if self.row_scaling else None

    # ----------------------------------------------------------------- P#b
    def bounce_data(self, p, ad, q0, qf, free_hands, taus, own_schedule, num_real=None):
        """BounceData at sample times `taus` (the first `num_real` are real, the rest padding)."""
        N_t = p["N_t"]
        bd = static_boundary(jnp.asarray(q0), jnp.asarray(qf), jnp.asarray(q0), p["T"], p["t_b"])
        taus = onp.asarray(taus, dtype=float)
        N = len(taus)
        own = own_schedule is not None and ad.own_target_on
        eps = P.own_margin(taus, N_t, float(p["zeta_tar"]), own_schedule) if own else onp.zeros(N)
        own_rows = onp.full(N, own)
        d = P.BounceData(
            robot=self.robot, boundary=bd, taus=jnp.asarray(taus),
            lam=jnp.full(P.bounce_num_vars(free_hands), float(p["lambda"])), arms=ad,
            eps_obs=jnp.full(N, float(p["zeta_obs"])), eps_tar=jnp.full(N, float(p["zeta_tar"])),
            psi=jnp.full(N, float(p["psi"])), eps_own=jnp.asarray(eps),
            free_hands=free_hands, arm_arm=self.scene.arm_arm, bounce=self.bounce,
        )
        return d, own_rows

    def solve_bounce(self, name, p, ad, q0, qf, free_hands, own_schedule, check):
        """Generator: P#b with adaptive refinement, re-posed with the sample times where the fine check
        failed; yields each posed P#b, receives it solved; returns (ProblemResult, Boundary, added τ).

        Sample counts are padded to a multiple of SAMPLE_BUCKET (padding rows are not model rows),
        so a refinement re-uses the compiled functions.
        """
        from .verify import fine_taus, model_check

        N_t = p["N_t"]
        base = onp.arange(1, N_t) / N_t
        extra = []
        x_start = None
        fallback = None
        runs, iterations = [], 0
        for attempt in range(self.max_refinements + 1):
            real = onp.sort(onp.concatenate([base, onp.asarray(extra, dtype=float)]))
            N = int(math.ceil(len(real) / SAMPLE_BUCKET) * SAMPLE_BUCKET)
            taus = onp.concatenate([real, onp.full(N - len(real), real[-1])])
            d, own_rows = self.bounce_data(p, ad, q0, qf, free_hands, taus, own_schedule)
            lo, hi = P.bounce_bounds(d, self.robot)
            x0 = onp.clip(P.x_from_theta(q0, free_hands) if x_start is None else x_start, lo, hi)
            prog = P.bounce_program(d, lo, hi, len(real), own_rows, self._row_scaling())
            posed = S.Posed(name, "P#b", prog, x0)
            self.posed.append(posed)
            solved = yield posed
            fallback = solved.fallback or fallback
            res = solved.solution
            runs.append(solved.stats)
            iterations += int(res.iterations)
            bd = P.bounce_boundary(d, res.x)
            worst, where = model_check(self.robot, bd, self.bounce, check, fine_taus(N_t, self.fine_factor), N_t)
            failing = sorted({float(t) for t in where if not onp.any(onp.isclose(real, t))})
            if self.dry or not self.refine or not failing or not res.success:
                break
            extra += failing
            x_start = res.x
        mask = onp.asarray(prog.row_mask)
        fam = prog.layout.family_values(onp.where(mask, res.g, onp.inf))
        slack = {k: float(v.min()) for k, v in fam.items() if v.size and onp.isfinite(v.min())}
        Q = P.bounce_samples(d, res.x)[: len(real)]
        slack["joint_limits"] = float(P.joint_limit_slack(self.robot, Q).min())
        solved = dataclasses.replace(solved, fallback=fallback)
        result = _result(name, "P#b", P.bounce_num_vars(free_hands), N_t, len(extra), int(mask.sum()), solved,
                         iterations, runs[0].plus(*runs[1:]), slack, ad.exact_boxes)
        return result, bd, sorted(extra)

    # ----------------------------------------------------------------- a whole task
    def plan(self) -> Plan:
        """The task planned serially: every posed problem solved by the policy with IPOPT."""
        return drive(self.steps(), lambda posed: S.solve(self.policy, self.solver, posed))

    def steps(self):
        """The planner as a generator: yields `strategies.Posed` problems in solving order, receives
        each one's `strategies.Solved`, returns the Plan (drive several in lock-step to batch)."""
        sc, r = self.scene, self.robot
        world = {b.name: b for b in sc.objects}
        own_names = [h.object for h in sc.hands]
        q = onp.asarray(r.q_home).copy()
        t = 0.0
        problems, stages, refinements = [], [], {}
        grasp_rel = [None, None]  # carried object pose in the hand frame
        grasp_target = [sc.targets[h.grasp_target] for h in sc.hands]

        for mi, (mv, p) in enumerate(zip(sc.movements[:self.movements], self.params)):
            radii = _radii(mv.radii)
            kind = mv.name
            carrying = kind == "transport-insert"
            if kind == "reach-to-grasp":
                obstacles = [b for n, b in world.items() if n not in own_names]
                other = [world[own_names[1]], world[own_names[0]]]
                ad = self._arms_data(radii, list(world.values()), obstacles, other=other)
                q_hand_pre = onp.stack([self.hands[s]["open"] for s in (0, 1)])
                q_hand_final = onp.stack([self.hands[s]["closed"] for s in (0, 1)])
            elif carrying:
                for s in (0, 1):
                    tgt = grasp_target[s]
                    obj = world[own_names[s]]
                    grasp_rel[s] = tuple(onp.asarray(a) for a in K.object_in_hand(
                        jnp.asarray(tgt.position), jnp.asarray(tgt.rotation), jnp.asarray(obj.position),
                        jnp.asarray(obj.rotation), self.hands[s]["d_ho"]))
                obstacles = [b for n, b in world.items() if n not in own_names]
                ad = self._arms_data(radii, list(world.values()), obstacles, carried=grasp_rel)
                q_hand_pre = q_hand_final = onp.stack([self.hands[s]["closed"] for s in (0, 1)])
            else:  # go-home: the placed objects are obstacles of the other arm and own targets
                obstacles = [b for n, b in world.items() if n not in own_names]
                other = [world[own_names[1]], world[own_names[0]]]
                ad = self._arms_data(radii, list(world.values()), obstacles, other=other)
                q_hand_pre = q_hand_final = onp.stack([self.hands[s]["open"] for s in (0, 1)])

            ctx_base = dict(eps_obs=float(p["zeta_obs"]), eps_tar=float(p["zeta_tar"]),
                            psi=float(p["psi"]), arm_arm=sc.arm_arm, zeta_own=float(p["zeta_tar"]))
            # ---- the P#a chain
            finals = list(mv.finals)
            q_start = q.copy()
            solved = {}
            q_ref = q.copy()
            x_prev = onp.concatenate([q[0:7], q[11:18]])
            # a carried column may stand in a hole of a plate: where it is placed, where it is lifted from
            place_exempt = lift_exempt = ()
            if carrying:
                place_exempt = tuple((s, b.name, 15) for s in (0, 1) for b in obstacles
                                     if _overlaps(b, self._placed(s)))
                lift_exempt = tuple((s, b.name, 15) for s in (0, 1) for b in obstacles
                                    if _overlaps(b, world[own_names[s]]))
            for k, stage in enumerate(finals):
                qh = q_hand_final if stage in ("grasp", "place", "post_grasp") else q_hand_pre
                if kind == "go-home":
                    qh = q_hand_pre
                ad_k = self._exempted(ad, obstacles, place_exempt) if stage == "place" else ad
                res, d, qf = yield from self.solve_final(final_name(mi, k), stage, p, ad_k, q_ref, qh, x_prev)
                problems.append(res)
                solved[stage] = qf
                q_ref, x_prev = qf, res.x
            # ---- stages: leading retreat, plan (P#b), approach
            lead = finals[0] if finals[0].startswith("post_") else None
            pre = next((s for s in finals if s.startswith("pre_")), None)
            final = next((s for s in finals if s in ("grasp", "place")), None)
            q_plan0 = q_start
            if lead is not None:
                q_lead = solved[lead]
                if kind == "go-home":
                    exempt = tuple((s, own_names[s], HAND_SPHERES) for s in (0, 1))
                else:  # lifting a carried object out of its support (e.g. a hole of the base)
                    exempt = lift_exempt
                chk = CheckContext(arms=self._exempted(ad, obstacles, exempt), own_schedule=None,
                                   boxes=self._boxes(world, carrying),
                                   exempt=exempt, carried_names=tuple(own_names) if carrying else (),
                                   **ctx_base)
                stages.append(Stage(mi + 1, "retreat", t, static_boundary(
                    jnp.asarray(q_start), jnp.asarray(q_lead), jnp.asarray(q_start), p["T_approach"], p["t_b"]),
                    "paper", chk, p["N_t"]))
                t += p["T_approach"]
                q_plan0 = q_lead
            q_plan_end = solved[pre] if pre is not None else onp.asarray(r.q_home)
            own_schedule = {"reach-to-grasp": "approach", "go-home": "retreat"}.get(kind)
            if own_schedule is not None:
                own = [world[own_names[0]], world[own_names[1]]]
                ad_b = self._arms_data(radii, list(world.values()), obstacles,
                                       other=[world[own_names[1]], world[own_names[0]]], own=own)
            else:
                ad_b = ad
            chk = CheckContext(arms=ad_b, own_schedule=own_schedule, boxes=self._boxes(world, carrying),
                               exempt=(),
                               carried_names=tuple(own_names) if carrying else (), **ctx_base)
            res, bd, extra = yield from self.solve_bounce(bounce_name(mi), p, ad_b, q_plan0, q_plan_end,
                                               free_hands=not carrying, own_schedule=own_schedule,
                                               check=chk)
            problems.append(res)
            refinements[res.name] = extra
            stages.append(Stage(mi + 1, "plan", t, bd, self.bounce, chk, p["N_t"]))
            t += p["T"]
            q = q_plan_end.copy()
            if final is not None:
                q_fin = solved[final]
                exempt = tuple((s, own_names[s], HAND_SPHERES) for s in (0, 1))
                if carrying:  # the carried column goes into a hole of the base
                    exempt = place_exempt
                chk = CheckContext(arms=self._exempted(ad, obstacles, exempt), own_schedule=None,
                                   boxes=self._boxes(world, carrying),
                                   exempt=exempt, carried_names=tuple(own_names) if carrying else (),
                                   **ctx_base)
                stages.append(Stage(mi + 1, "approach", t, static_boundary(
                    jnp.asarray(q), jnp.asarray(q_fin), jnp.asarray(q), p["T_approach"], p["t_b"]),
                    "paper", chk, p["N_t"]))
                t += p["T_approach"]
                q = q_fin.copy()
            if carrying:  # objects now stand at their place poses
                for s in (0, 1):
                    world[own_names[s]] = self._placed(s)
        params = {"movements": self.params, "preset": self.preset, "bounce": self.bounce,
                  "collision": self.collision, "ipopt_options": ipopt.PRESETS[self.preset],
                  "row_scaling": self.row_scaling_table, "refine": self.refine, "planned_movements": self.movements}
        return Plan(sc.name, problems, stages, params, None, refinements)

    def _boxes(self, world, carrying):
        own = [h.object for h in self.scene.hands]
        return tuple(b for n, b in world.items() if not (carrying and n in own))

    def _placed(self, side: int) -> Box:
        """The object of `side` at its place pose."""
        h = self.scene.hands[side]
        g_t, pl_t = self.scene.targets[h.grasp_target], self.scene.targets[h.place_target]
        return _moved(self.scene.object(h.object), pl_t.rotation @ g_t.rotation.T, g_t.position,
                      pl_t.position)


def drive(steps, solve):
    """Run a planner generator to its end, solving each problem it yields with `solve(posed) ->
    Solved`; returns the generator's result (the Plan)."""
    try:
        posed = next(steps)
        while True:
            posed = steps.send(solve(posed))
    except StopIteration as stop:
        return stop.value


def drive_many(steps, solve_many):
    """Run several planner generators in lock-step: each round, the problems that every unfinished
    generator yields are solved together by `solve_many([Posed, ...]) -> [Solved, ...]` (a batched
    backend stacks them) and sent back; returns the Plans in the order of `steps`."""
    steps = list(steps)
    plans = [None] * len(steps)
    pending = {}
    for i, gen in enumerate(steps):
        try:
            pending[i] = next(gen)
        except StopIteration as stop:
            plans[i] = stop.value
    while pending:
        order = list(pending)
        for i, solved in zip(order, solve_many([pending[i] for i in order])):
            try:
                pending[i] = steps[i].send(solved)
            except StopIteration as stop:
                plans[i] = stop.value
                del pending[i]
    return plans


def _result(name, kind, N, N_t, added, M, solved, iterations, stats, slack, exact_boxes, hand_errors=None):
    """The ProblemResult of a solved problem (iterations and stats of all its solves)."""
    sol = solved.solution
    return ProblemResult(name, kind, N, N_t, added, M, float(sol.f), int(sol.status), stats.message, iterations,
                         stats.solve_time, stats.compile_time, float(sol.max_violation), slack, stats.eval_time,
                         onp.asarray(sol.x), hand_errors, rows_passed=stats.rows_passed, solves=stats.solves,
                         fallback=solved.fallback, start=solved.start,
                         violated=P.violations(slack, exact_boxes))


def _overlaps(box: Box, obj: Box) -> bool:
    """Whether two boxes overlap along the support box's axes (a column standing in a hole of a
    plate overlaps the plate): the carried object's extent is projected on the box's axes."""
    loc = box.rotation.T @ (obj.position - box.position)
    extent = onp.abs(box.rotation.T @ obj.rotation) @ (obj.size / 2)
    return bool(onp.all(onp.abs(loc) < box.size / 2 + extent))


def plan_task(scene, robot=None, overrides=None, preset="default", bounce="paper",
              collision="box", refine=True, verify=True, screen=10.0, **options) -> Plan:
    """Plan a whole task (e.g. "task1", "task2" or a Scene) and verify it independently."""
    planner = TaskPlanner(scene, robot, overrides, preset, bounce, collision, refine, screen=screen,
                          **options)
    t0 = time.perf_counter()
    plan = planner.plan()
    plan.times["planning"] = time.perf_counter() - t0
    if verify:
        from .verify import verify_plan

        t0 = time.perf_counter()
        plan.verification = verify_plan(planner.robot, plan)
        plan.times["verification"] = time.perf_counter() - t0
    return plan
