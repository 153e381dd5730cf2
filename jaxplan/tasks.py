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

import numpy as onp

from . import ipm, ipopt
from ._config import compile_seconds
from .exported import Exported
from . import kinematics as K
from . import problems as P
from . import strategies as S
from . import world as W
from .params import bounce_name, check_options, final_name, movement_params
from .plan import CheckContext, Plan, ProblemResult, Stage
from .robot import load_robot
from .scene import load_scene
from .trajectory import static_boundary
from .verify import fine_taus, model_check, verify_plan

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
OTHER_STARTS_ALONG = (1.0,)
"""P#b's other starts (strategies.SolvePolicy.other_starts, where the first solve and any retries
failed): the postures θ_0 + s (θ_f − θ_0) of the movement at these s, θ_f alone. Session 37, the
first-set P1b of 64 perturbed Task 2 cases (JAX backend): two failed from θ_0 (the least-distance steps did not settle;
174 and 300 IPM iterations); from θ_f both settled and were solved (the cases then planned and
verified, P1b 0.0078 and 0.0082). With s = 1, ½, ¼ the same two were solved, to the same optima;
of the 11 lanes that do not settle from θ_0, 9 settled from θ_f, 4 from ½, 7 from ¼ (README, "The
planner")."""
REFINE_NEIGHBOURS = 1
"""A refinement adds each fine time where the model check failed; where that time lies within
REFINE_RECUR fine steps of a sample an earlier refinement added (the contact moved by a step or
two: it is chasing), also this many fine steps on each side of it (`added_samples`). Session 38,
64 perturbed Task 2 cases (JAX backend, with the IPM's local options): case 35's P1b chased its
contact through 10 refinements (0.36, 0.365, 0.38, 0.375, 0.355, 0.34, 0.345) and failed
verification; with this rule it is solved: 43 → 44 solved, P1b iterations 1952 → 1831 in all.
Against the session-start code (neither change), 14 of the 44 P1b objectives are higher with both
(to 7.9 %, most under 2.5 %), 5 lower; neighbours at every refinement instead: 45 solved, 1360
iterations, but 20 higher (to 22 %), 7 lower."""
REFINE_RECUR = 2

MIN_SAMPLES = 8


def added_samples(where, real, fine, added=()) -> list:
    """The sample times a P#b refinement adds (sorted): each fine time τ of `where` (the model check's
    failures), and τ ± k Δ (k ≤ REFINE_NEIGHBOURS, Δ the step of the fine times `fine`) where τ is
    within REFINE_RECUR Δ of an earlier refinement's sample (`added`); those inside (0, 1) and not
    among the samples `real`."""
    step = float(fine[1] - fine[0])
    added = onp.asarray(added, float)
    near = set()
    for t in map(float, where):
        k = REFINE_NEIGHBOURS if added.size and onp.min(onp.abs(added - t)) <= REFINE_RECUR * step * (1 + 1e-9) else 0
        near |= {round(t + j * step, 12) for j in range(-k, k + 1)}
    return sorted(t for t in near if 0.0 < t < 1.0 and not onp.any(onp.isclose(real, t)))


def padded_samples(k: int) -> int:
    """The P#b sample count for k real samples: the next power of two, at least MIN_SAMPLES. The
    padding rows are not model rows; a refinement that adds a few samples re-uses the compiled
    evaluators, and a P#b compiles at most a few layouts however often it is refined."""
    return max(MIN_SAMPLES, 1 << (int(k) - 1).bit_length())
PRESET_SPACER = {"default": 0.0, "hump": math.radians(1.0)}


# --------------------------------------------------------------------------- the planner


class TaskPlanner:
    """Plans a task of a scene (IPOPT, or `solver="ipm"`); keeps the world state (object poses)
    between movements."""

    def __init__(self, scene, robot=None, overrides=None, preset="default", bounce="paper",
                 collision="box", refine=True, max_refinements=10, fine_factor=10,
                 ipopt_options=None, screen="auto", row_scaling=True, dry=False, movements=None,
                 start="ik", known_optimum=True, least_distance=True, retries=0, solver="ipopt", hand_start=True,
                 stop_at_failure=False):
        self.scene = load_scene(scene) if isinstance(scene, str) else scene
        self.robot = load_robot("aros") if robot is None else robot
        check_options(preset=preset, bounce=bounce, collision=collision, start=start, solver=solver)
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
                      known_optimum=known_optimum, least_distance=least_distance, hand_start=hand_start,
                      max_refinements=max_refinements, fine_factor=fine_factor, retries=retries,
                      stop_at_failure=stop_at_failure)
        self.solver = ipopt.IpoptSolver(preset, ipopt_options) if solver == "ipopt" else \
            ipm.IpmSolver(options=ipopt_options)
        """The solver of every problem (params.SOLVERS): IPOPT, or the pure-JAX IPM."""
        screen = self.solver.screen if isinstance(screen, str) else screen  # "auto": the solver's own
        self.policy = S.SolvePolicy(start=start, known_optimum=known_optimum, least_distance=least_distance,
                                    hand_start=hand_start, screen=screen,
                                    screen_scaling=tuple(self.screen_scaling_table.items()), retries=retries, dry=dry)
        """How problems are solved (strategies.SolvePolicy); `retries`: P#a after a failed solve and
        the reaching fallback, IPOPT again from the multi-start IK of up to this many further seed
        sets (each: the previous posture, θ_ref, 6 random draws); P#b IPOPT again from x0 with up to
        this many of ipopt.RETRY_OPTIONS."""
        self.row_scaling = row_scaling
        self.dry = dry
        self.stop_at_failure = stop_at_failure
        """True: the plan ends at the first problem that ends unsolved (its result names the violated rows
        and by how much); the Plan holds the problems and stages before it. Ignored in a dry run."""
        self.posed = []
        """`strategies.Posed` of every problem, in solving order (a refined P#b once per solve)."""
        self.world = W.World(self.scene, self.robot, collision)
        """The scene's goals, hand shapes, reach filter and collision data (world.World)."""

    # ----------------------------------------------------------------- P#a
    def pose_final(self, name, stage, p, ad, q_ref, q_hand, x0) -> S.Posed:
        """P#a of a stage posed: goals of both hands, parameters p, collision data ad; x0 the start."""
        self.world.check_reach(stage)
        gp, gx, gz = [], [], []
        for side in (0, 1):
            tgt, point = self.world.goal(side, stage)
            R = tgt.rotation
            gp.append(point), gx.append(R[:, 0]), gz.append(R[:, 2])
        d = P.FinalData(
            robot=self.robot, q_ref=onp.asarray(q_ref, float), q_hand=onp.asarray(q_hand, float),
            lam=onp.full(14, float(p["lambda"])), arms=ad, goal_pos=onp.array(gp, float),
            goal_x=onp.array(gx, float), goal_z=onp.array(gz, float),
            d_ho=onp.array([self.world.hands[s]["d_ho"] for s in (0, 1)], float),
            beta=onp.full(2, float(p["beta"])), delta=onp.full(2, float(p["delta"])),
            zeta_obs=onp.float64(p["zeta_obs"]), zeta_tar=onp.float64(p["zeta_tar"]),
            gamma=onp.float64(p["gamma"]), arm_arm=self.scene.arm_arm,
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
        mask = onp.asarray(prog.row_mask)
        fam = prog.layout.family_values(onp.where(mask, sol.g, onp.inf))
        slack = {k: float(v.min()) for k, v in fam.items() if v.size and onp.isfinite(v.min())}
        slack["joint_limits"] = float(min(onp.min(x - lo), onp.min(hi - x)))
        q = onp.asarray(P.final_posture(x, d))
        result = _result(name, "P#a", 14, None, 0, int(mask.sum()), solved, int(sol.iterations), solved.stats,
                         slack, ad.exact_boxes, self.hand_errors(q, d))
        return result, d, q

    def hand_errors(self, q, d: P.FinalData) -> dict:
        """Final hand pose errors of a P#a posture: position (mm), axis errors (norms), and the
        problem's tolerances: ‖e‖² ≤ β (mm²) and ‖x_H − x_t‖² + ‖z_H − z_t‖² ≤ δ."""
        errs = [onp.asarray(a) for a in _hand_pose_errors(q, d)]
        out = {}
        for side, nm in enumerate(("right", "left")):
            e, ex, ez = (float(onp.linalg.norm(a[side])) for a in errs)
            out[nm] = {"position_mm": e, "x_axis": ex, "z_axis": ez,
                       "beta_mm2": float(d.beta[side]), "orientation": ex**2 + ez**2,
                       "delta": float(d.delta[side])}
        return out

    def _row_scaling(self) -> dict | None:
        return self.row_scaling_table if self.row_scaling else None

    # ----------------------------------------------------------------- P#b
    def bounce_data(self, p, ad, q0, qf, free_hands, taus, own_schedule, num_real=None):
        """BounceData at sample times `taus` (the first `num_real` are real, the rest padding)."""
        N_t = p["N_t"]
        bd = static_boundary(q0, qf, q0, p["T"], p["t_b"])
        taus = onp.asarray(taus, dtype=float)
        N = len(taus)
        own = own_schedule is not None and ad.own_target_on
        eps = P.own_margin(taus, N_t, float(p["zeta_tar"]), own_schedule) if own else onp.zeros(N)
        own_rows = onp.full(N, own)
        d = P.BounceData(
            robot=self.robot, boundary=bd, taus=taus,
            lam=onp.full(P.bounce_num_vars(free_hands), float(p["lambda"])), arms=ad,
            eps_obs=onp.full(N, float(p["zeta_obs"])), eps_tar=onp.full(N, float(p["zeta_tar"])),
            psi=onp.full(N, float(p["psi"])), eps_own=onp.asarray(eps, float),
            free_hands=free_hands, arm_arm=self.scene.arm_arm, bounce=self.bounce,
        )
        return d, own_rows

    def solve_bounce(self, name, p, ad, q0, qf, free_hands, own_schedule, check):
        """Generator: P#b with adaptive refinement, re-posed with the sample times where the fine check
        failed; yields each posed P#b, receives it solved; returns (ProblemResult, Boundary, added τ).

        Sample counts are padded (`padded_samples`: padding rows are not model rows), so a refinement
        re-uses the compiled functions.
        """
        N_t = p["N_t"]
        base = onp.arange(1, N_t) / N_t
        fine = fine_taus(N_t, self.fine_factor)
        extra = []
        x_start = None
        fallback = None
        runs, iterations = [], 0
        for attempt in range(self.max_refinements + 1):
            real = onp.sort(onp.concatenate([base, onp.asarray(extra, dtype=float)]))
            N = padded_samples(len(real))
            taus = onp.concatenate([real, onp.full(N - len(real), real[-1])])
            d, own_rows = self.bounce_data(p, ad, q0, qf, free_hands, taus, own_schedule)
            lo, hi = P.bounce_bounds(d, self.robot)
            x0 = onp.clip(P.x_from_theta(q0, free_hands) if x_start is None else x_start, onp.asarray(lo),
                          onp.asarray(hi))
            prog = P.bounce_program(d, lo, hi, len(real), own_rows, self._row_scaling())
            # a refinement's x̄ breaks a row: the first set's, or (where x̄ solved it) an added sample's
            q0a, qfa = onp.asarray(q0, float), onp.asarray(qf, float)
            others = tuple(onp.clip(P.x_from_theta(q0a + s * (qfa - q0a), free_hands), onp.asarray(lo),
                                    onp.asarray(hi)) for s in OTHER_STARTS_ALONG)
            posed = S.Posed(name, "P#b", prog, x0, known_optimum=attempt == 0, other_starts=others)
            self.posed.append(posed)
            solved = yield posed
            fallback = solved.fallback or fallback
            res = solved.solution
            runs.append(solved.stats)
            iterations += int(res.iterations)
            bd = P.bounce_boundary(d, res.x)
            worst, where = model_check(self.robot, bd, self.bounce, check, fine, N_t)
            failing = added_samples(where, real, fine, extra)
            if self.dry or not self.refine or not failing or not res.success or attempt == self.max_refinements:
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
    def plan(self, solved: dict | None = None) -> Plan:
        """The task planned serially: every posed problem solved by the policy and the solver;
        `solved`: a dict that receives each problem's Solution by name (`recording`)."""
        steps = self.steps() if solved is None else recording(self.steps(), solved)
        return drive(steps, lambda posed: S.solve(self.policy, self.solver, posed))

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
            radii = W.sphere_radii(mv.radii)
            kind = mv.name
            carrying = kind == "transport-insert"
            if kind == "reach-to-grasp":
                obstacles = [b for n, b in world.items() if n not in own_names]
                other = [world[own_names[1]], world[own_names[0]]]
                ad = self.world.arms_data(radii, list(world.values()), obstacles, other=other)
                q_hand_pre = onp.stack([self.world.hands[s]["open"] for s in (0, 1)])
                q_hand_final = onp.stack([self.world.hands[s]["closed"] for s in (0, 1)])
            elif carrying:
                for s in (0, 1):
                    tgt = grasp_target[s]
                    obj = world[own_names[s]]
                    grasp_rel[s] = tuple(onp.asarray(a) for a in K.object_in_hand(
                        tgt.position, tgt.rotation, obj.position, obj.rotation, self.world.hands[s]["d_ho"]))
                obstacles = [b for n, b in world.items() if n not in own_names]
                ad = self.world.arms_data(radii, list(world.values()), obstacles, carried=grasp_rel)
                q_hand_pre = q_hand_final = onp.stack([self.world.hands[s]["closed"] for s in (0, 1)])
            else:  # go-home: the placed objects are obstacles of the other arm and own targets
                obstacles = [b for n, b in world.items() if n not in own_names]
                other = [world[own_names[1]], world[own_names[0]]]
                ad = self.world.arms_data(radii, list(world.values()), obstacles, other=other)
                q_hand_pre = q_hand_final = onp.stack([self.world.hands[s]["open"] for s in (0, 1)])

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
                                     if W.overlaps(b, self.world.placed(s)))
                lift_exempt = tuple((s, b.name, 15) for s in (0, 1) for b in obstacles
                                    if W.overlaps(b, world[own_names[s]]))
            for k, stage in enumerate(finals):
                qh = q_hand_final if stage in ("grasp", "place", "post_grasp") else q_hand_pre
                if kind == "go-home":
                    qh = q_hand_pre
                ad_k = self.world.exempted(ad, obstacles, place_exempt) if stage == "place" else ad
                res, d, qf = yield from self.solve_final(final_name(mi, k), stage, p, ad_k, q_ref, qh, x_prev)
                problems.append(res)
                if self._stops(res):
                    return self._plan(problems, stages, refinements)
                solved[stage] = qf
                q_ref, x_prev = qf, res.x
            # ---- stages: leading retreat, plan (P#b), approach
            lead, pre, final = stage_roles(finals)
            q_plan0 = q_start
            if lead is not None:
                q_lead = solved[lead]
                if kind == "go-home":
                    exempt = tuple((s, own_names[s], W.HAND_SPHERES) for s in (0, 1))
                else:  # lifting a carried object out of its support (e.g. a hole of the base)
                    exempt = lift_exempt
                chk = CheckContext(arms=self.world.exempted(ad, obstacles, exempt), own_schedule=None,
                                   boxes=self.world.boxes(world, carrying),
                                   exempt=exempt, carried_names=tuple(own_names) if carrying else (),
                                   **ctx_base)
                stages.append(Stage(mi + 1, "retreat", t, static_boundary(
                    q_start, q_lead, q_start, p["T_approach"], p["t_b"]),
                    "paper", chk, p["N_t"]))
                t += p["T_approach"]
                q_plan0 = q_lead
            q_plan_end = solved[pre] if pre is not None else onp.asarray(r.q_home)
            own_schedule = {"reach-to-grasp": "approach", "go-home": "retreat"}.get(kind)
            if own_schedule is not None:
                own = [world[own_names[0]], world[own_names[1]]]
                ad_b = self.world.arms_data(radii, list(world.values()), obstacles,
                                       other=[world[own_names[1]], world[own_names[0]]], own=own)
            else:
                ad_b = ad
            chk = CheckContext(arms=ad_b, own_schedule=own_schedule, boxes=self.world.boxes(world, carrying),
                               exempt=(),
                               carried_names=tuple(own_names) if carrying else (), **ctx_base)
            res, bd, extra = yield from self.solve_bounce(bounce_name(mi), p, ad_b, q_plan0, q_plan_end,
                                               free_hands=not carrying, own_schedule=own_schedule,
                                               check=chk)
            problems.append(res)
            refinements[res.name] = extra
            if self._stops(res):
                return self._plan(problems, stages, refinements)
            stages.append(Stage(mi + 1, "plan", t, bd, self.bounce, chk, p["N_t"]))
            t += p["T"]
            q = q_plan_end.copy()
            if final is not None:
                q_fin = solved[final]
                exempt = tuple((s, own_names[s], W.HAND_SPHERES) for s in (0, 1))
                if carrying:  # the carried column goes into a hole of the base
                    exempt = place_exempt
                chk = CheckContext(arms=self.world.exempted(ad, obstacles, exempt), own_schedule=None,
                                   boxes=self.world.boxes(world, carrying),
                                   exempt=exempt, carried_names=tuple(own_names) if carrying else (),
                                   **ctx_base)
                stages.append(Stage(mi + 1, "approach", t, static_boundary(
                    q, q_fin, q, p["T_approach"], p["t_b"]),
                    "paper", chk, p["N_t"]))
                t += p["T_approach"]
                q = q_fin.copy()
            if carrying:  # objects now stand at their place poses
                for s in (0, 1):
                    world[own_names[s]] = self.world.placed(s)
        return self._plan(problems, stages, refinements)

    def _plan(self, problems, stages, refinements) -> Plan:
        params = {"movements": self.params, "preset": self.preset, "bounce": self.bounce,
                  "collision": self.collision, "ipopt_options": ipopt.PRESETS[self.preset],
                  "solver": type(self.solver).__name__,
                  "row_scaling": self.row_scaling_table, "refine": self.refine, "planned_movements": self.movements}
        return Plan(self.scene.name, problems, stages, params, None, refinements)

    def _stops(self, res) -> bool:
        """The plan ends here (`stop_at_failure`): `res` ended unsolved."""
        return self.stop_at_failure and not self.dry and not res.success


def stage_roles(finals) -> tuple:
    """(lead, pre, final) of a movement's P#a stages: the leading post_* stage that the movement
    retreats to first, the pre_* stage its P#b trajectory ends at, the grasp/place stage its approach
    ends at; None where the movement has none (the P#b then starts at the movement's start, or ends
    at home)."""
    lead = finals[0] if finals[0].startswith("post_") else None
    pre = next((s for s in finals if s.startswith("pre_")), None)
    final = next((s for s in finals if s in ("grasp", "place")), None)
    return lead, pre, final


def _hand_pose_errors_fn(q, d: P.FinalData):
    """kinematics.hand_pose_error of both hands at the posture q (22,) for P#a's goals."""
    pts = K.both_arm_points(d.robot, P.split_posture(q)[0])
    return K.hand_pose_error(pts, d.goal_pos, d.goal_x, d.goal_z, d.d_ho)


_hand_pose_errors = Exported("hand-pose-errors", _hand_pose_errors_fn)


def drive(steps, solve):
    """Run a planner generator to its end, solving each problem it yields with `solve(posed) ->
    Solved`; returns the generator's result (the Plan)."""
    try:
        posed = next(steps)
        while True:
            posed = steps.send(solve(posed))
    except StopIteration as stop:
        return stop.value


def recording(steps, solved: dict):
    """A planner generator that also records each problem's Solution in `solved` by name (a refined
    P#b: its last solve), e.g. for derivatives at the plan's solutions (differentiate)."""
    try:
        posed = next(steps)
        while True:
            answer = yield posed
            solved[posed.name] = answer.solution
            posed = steps.send(answer)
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


def plan_task(scene, robot=None, overrides=None, preset="default", bounce="paper",
              collision="box", refine=True, verify=True, screen="auto", **options) -> Plan:
    """Plan a whole task (e.g. "task1", "task2" or a Scene) and verify it independently."""
    planner = TaskPlanner(scene, robot, overrides, preset, bounce, collision, refine, screen=screen,
                          **options)
    t0, c0 = time.perf_counter(), compile_seconds()
    plan = planner.plan()
    times = {"planning": time.perf_counter() - t0, "planning_compile": compile_seconds() - c0}
    if not verify:
        return dataclasses.replace(plan, times=times)
    t0, c0 = time.perf_counter(), compile_seconds()
    report = verify_plan(planner.robot, plan)
    times["verification"] = time.perf_counter() - t0
    times["verification_compile"] = compile_seconds() - c0
    return dataclasses.replace(plan, verification=report, times=times)
