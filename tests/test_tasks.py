"""Whole tasks planned with IPOPT, checked against the paper and independently verified."""

import dataclasses
import json

import numpy as onp
import pytest
import trimesh

import jaxplan
from jaxplan.cli import main
from jaxplan.report import paper_table, save_plan, verification_summary
from jaxplan.paper import PAPER
from jaxplan.tasks import TaskPlanner, plan_task
from jaxplan.world import UnreachableTarget

_PLANS = {}


def planned(task, **kw):
    key = (task, tuple(sorted(kw.items())))
    if key not in _PLANS:
        _PLANS[key] = plan_task(task, screen=10.0, **kw)
    return _PLANS[key]


@pytest.mark.parametrize("task", ["task1", "task2"])
def test_task_is_solved_and_verified(task, tmp_path, robot, capsys):
    plan = planned(task)
    paper = PAPER[task]
    assert [r.name for r in plan.problems] == list(paper)
    for r in plan.problems:
        assert r.status == 0, (r.name, r.status, r.message, r.min_slack)
        assert r.N == paper[r.name][0] and r.N_t == paper[r.name][1]
        assert r.max_violation < 1e-4  # IPOPT's constr_viol_tol (rows in mm² or dimensionless)
    if task == "task2":
        # the P#a that starts from the initial posture, in the paper's own scene: within 10 %
        # (Task 1's scene is not published; ours is built, see the README)
        p1a1 = plan.result("P1a1").objective
        assert abs(p1a1 - paper["P1a1"][3]) <= 0.10 * paper["P1a1"][3], p1a1
    rep = plan.verification
    assert rep["passed"], rep["failures"]  # true boxes included: the exact box model has no leaks
    assert all(st["true_min_distance_mm"] >= 0.0 for st in rep["stages"])
    for st in rep["stages"]:
        assert st["samples"] >= 10 * 2
    # the batched backend's check (true distances in JAX) finds the same worst distances as trimesh's
    from jaxplan.verify import verify_plan

    in_jax = verify_plan(robot, plan, distances="jax")
    assert in_jax["passed"] and in_jax["distances"] == "jax"
    for a, b in zip(in_jax["stages"], rep["stages"]):
        assert abs(a["true_min_distance_mm"] - b["true_min_distance_mm"]) <= 1e-6
        # the same arm and box; the sample may be the next one: an optimum holds several samples at
        # the clearance ε, whose distances tie to 1e-6 (Task 2's movement 3 at t = 4.22 / 4.23 s)
        wa, wb = a["true_worst"], b["true_worst"]
        assert (wa["arm"], wa["box"]) == (wb["arm"], wb["box"])
        assert abs(wa["t"] - wb["t"]) <= 1.01 * b["T"] / (b["samples"] - 1)
    for j in rep["junctions"]:
        assert j["position"] < 1e-9 and j["velocity"] < 1e-9
    for errs in rep["hand_errors"].values():
        for e in errs.values():
            assert e["position_mm"] ** 2 <= 1.0 + 1e-4  # β = 1 mm², within IPOPT's constr_viol_tol
    text = paper_table(plan) + verification_summary(rep)
    assert "P1a1" in text and ("PASSED" in text or "FAILED" in text)
    paths = save_plan(plan, robot, jaxplan.load_scene(task), tmp_path)
    res = json.loads(paths["results"].read_text())
    assert {p["name"] for p in res["problems"]} == set(paper)
    z = onp.load(paths["trajectory"])
    assert z["theta"].shape[1] == 22 and z["t"].shape[0] == z["theta_ddot"].shape[0]
    assert onp.all(onp.diff(z["t"]) > 0)
    assert abs(z["t"][-1] - plan.duration) < 1e-9
    assert onp.allclose(z["theta"][0], robot.q_home) and onp.allclose(z["theta"][-1], robot.q_home)
    assert paths["hand_speed"].stat().st_size > 1000 and paths["joint_angles"].stat().st_size > 1000
    # motion.glb: the robot's spheres at key frames every 0.25 s (groups 2f, 2f + 1: right, left arm
    # of frame f), each where posture_geometry puts it at that time with its stage's arms data
    from jaxplan.problems import posture_geometry

    glb = trimesh.load(paths["motion"]).geometry
    frames = onp.arange(0, len(z["t"]), 25)
    for f in (0, len(frames) // 2, len(frames) - 1):
        k = frames[f]
        st = next(s for s in reversed(plan.stages) if s.t0 <= z["t"][k] + 1e-12)
        S = onp.asarray(posture_geometry(robot, z["theta"][k], st.check.arms)[0])
        for side in (0, 1):
            centres = onp.array([glb[f"sphere_{2 * f + side}_{i}"].vertices.mean(axis=0) for i in range(S.shape[1])])
            assert onp.abs(centres - S[side, :, :3]).max() <= 1e-3, (f, side)  # GLB vertices are float32
        assert f"sphere_{2 * f}_{S.shape[1]}" not in glb
    # the metric table of the saved plan, one segment per movement
    assert main(["metrics", str(tmp_path), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert list(m) == [f"m{i + 1}" for i in range(len(jaxplan.load_scene(task).movements))]
    for seg in m.values():
        assert 0.0 < seg["right"]["time_to_peak_ratio"] < 1.0 and seg["left"]["peak_speed"] > 0
    assert main(["metrics", str(tmp_path)]) == 0
    assert "log_dimensionless_jerk" in capsys.readouterr().out


def test_refinement_catches_violations_between_samples():
    """Without refinement the fine re-check finds the model violated between the N_t samples of
    some P#b; with it, the plan passes and the added samples are reported apart from N_t."""
    plan = planned("task2")
    assert sum(len(v) for v in plan.refinements.values()) > 0
    coarse = planned("task2", refine=False, movements=1)  # its P1b needs the refinement
    fails = [f for f in coarse.verification["failures"] if "violated" in f]
    assert fails, "expected the fine check to catch violations between samples"
    for r in coarse.problems:
        assert r.added_samples == 0
    # no refinement allowed: the fine check's failures after the one solve are not reported as added
    none = planned("task2", max_refinements=0, movements=1)
    assert [f for f in none.verification["failures"] if "violated" in f] == fails
    assert not any(none.refinements.values()) and all(r.added_samples == 0 for r in none.problems)


def test_a_refinement_adds_each_failing_fine_time_and_its_neighbours_where_a_contact_recurs():
    from jaxplan.tasks import REFINE_NEIGHBOURS as k, REFINE_RECUR as r, added_samples
    from jaxplan.verify import fine_taus

    fine, real, step = fine_taus(20), onp.arange(1, 20) / 20, 0.005  # real: multiples of 0.05
    close = lambda got, want: onp.testing.assert_allclose(got, sorted(want), atol=1e-12)
    close(added_samples([0.345, 0.415, 0.35], real, fine), [0.345, 0.415])  # 0.35 is a sample already
    # 0.345 within r fine steps of an added sample: with its neighbours (not 0.35); 0.415, far, alone
    want = {round(0.345 + j * step, 12) for j in range(-k, k + 1)} | {0.415}
    got = added_samples([0.345, 0.415], real, fine, [0.345 + r * step])
    close(got, [t for t in want if not onp.isclose(real, t).any()])
    close(added_samples([0.345], real, fine, [0.345 + (r + 1) * step]), [0.345])  # one step further: alone
    real2 = onp.append(real, 0.99)  # an earlier refinement added 0.99; at 0.995 the contact recurs
    want = [t for t in (round(0.995 + j * step, 12) for j in range(-k, k + 1))
            if t < 1 and not onp.isclose(real2, t).any()]
    close(added_samples([0.995], real2, fine, [0.99]), want)  # inside (0, 1) only


def test_a_refined_bounce_posture_is_never_its_known_optimum():
    """The planner poses a refined P#b with known_optimum False (the test skipped): at its x̄ some row
    breaks, of the first sample set or an added sample, so the test could only fail there."""
    from jaxplan.strategies import known_optimum

    planner = TaskPlanner("task2", movements=1, screen=10.0)
    planner.plan()
    sets = [p for p in planner.posed if p.kind == "P#b"]
    assert len(sets) > 1 and sets[0].known_optimum and not any(p.known_optimum for p in sets[1:])
    for p in sets:
        assert known_optimum(p.program, p.program.distance.x_bar) is None


def test_hand_pose_beyond_beta_fails_verification(robot):
    """A plan whose P#a hand errors exceed β (or δ) fails verification, whatever IPOPT reported."""
    from jaxplan.verify import verify_plan

    plan = planned("task1")
    assert plan.verification["passed"]
    r = plan.problems[0]
    far = {side: {**e, "position_mm": 5.0} for side, e in r.hand_errors.items()}  # β = 1 mm²
    twisted = {side: {**e, "orientation": 0.1} for side, e in r.hand_errors.items()}  # δ = 1e-5
    for errs, what in ((far, "mm from its goal, beyond sqrt(beta)"), (twisted, "beyond delta")):
        changed = dataclasses.replace(plan, problems=[dataclasses.replace(r, hand_errors=errs),
                                                      *plan.problems[1:]])
        rep = verify_plan(robot, changed)
        assert not rep["passed"] and any(what in f for f in rep["failures"]), rep["failures"]


def test_unreachable_target_is_reported_before_solving(task2):
    import dataclasses

    tgt = task2.targets["GreenColumn_targetLeft"]
    far = dataclasses.replace(tgt, position=tgt.position + onp.array([-1500.0, 0.0, 0.0]))
    scene = dataclasses.replace(task2, targets={**task2.targets, tgt.name: far})
    with pytest.raises(UnreachableTarget, match=r"left arm cannot reach GreenColumn_targetLeft.*mm"):
        TaskPlanner(scene).plan()


@pytest.mark.parametrize("over,msg", [
    ({"zeta_obs": -1.0}, r"zeta_obs = -1.0: expected a number in \[0, 500\]"),
    ({"t_b": 1.2}, r"t_b = 1.2: expected a number in \[0.01, 0.99\]"),
    ({"m2.N_t": 1}, r"N_t = 1: expected an integer in \[2, 200\]"),
    ({"N_t": 10**6}, r"N_t = 1000000: expected an integer in \[2, 200\]"),
    ({"T": 0.0}, r"T = 0.0: expected a number in \(0, 60\]"),
    ({"T": 1e300}, r"T = 1e\+300: expected a number in \(0, 60\]"),
    ({"m1.T_approach": 1e6}, r"T_approach = 1000000.0: expected a number in \(0, 60\]"),
    ({"gamma": 1e9}, r"gamma = 1000000000.0: expected a number in \[0, 500\]"),
    ({"delta": 9.0}, r"delta = 9.0: expected a number in \(0, 8\]"),
    ({"speed": 3.0}, "parameter 'speed': unknown"),
    ({"m9.T": 1.0}, "movement prefix m1..m3"),
    ({"beta": "big"}, "beta = 'big': expected a finite number"),
])
def test_invalid_parameters_are_rejected(over, msg):
    with pytest.raises(ValueError, match=msg):
        TaskPlanner("task2", overrides=over)


def test_solver_failure_is_a_result_not_an_exception():
    # from the IK point (the hand rows' KKT start solves P1a1 within 2 iterations)
    plan = plan_task("task1", ipopt_options={"max_iter": 2}, refine=False, movements=1, hand_start=False)
    r = plan.result("P1a1")
    assert r.status != 0 and not r.success
    assert r.min_slack["hand_position"] < 0  # which family is violated, and by how much
    assert not plan.verification["passed"]
    assert any("P1a1: IPOPT status" in f for f in plan.verification["failures"])


def test_ik_start_and_known_optimum_change_only_how_solves_begin():
    """The IK start (P#a) and the known-optimum check (P#b) reach the optima that IPOPT reaches
    from the previous posture and from θ_b = θ_0 (Task 1's first movement)."""
    fast = planned("task1")
    for r in fast.problems:
        if r.kind == "P#a":
            assert r.start["method"] == "ik" and r.start["converged"], r.start
        elif r.start["method"] == "known_optimum":
            assert r.objective == 0.0 and r.iterations == 0 and r.status == 0
    assert fast.result("P1b").start["method"] == "known_optimum"
    slow = planned("task1", movements=1, start="previous", known_optimum=False, least_distance=False)
    for name in ("P1a1", "P1a2"):
        a, b = fast.result(name), slow.result(name)
        assert b.start["method"] == "previous"
        assert abs(a.objective - b.objective) <= 1e-4 * max(1.0, abs(b.objective)), (name, a.objective, b.objective)
    b = slow.result("P1b")
    assert b.iterations > 0 and b.status == 0 and b.objective < 1e-9


def test_least_distance_start_reaches_the_optimum_of_the_plain_start():
    """Task 2's P1b (θ_b = θ_0 violates rows): IPOPT from the least-distance steps' primal–dual
    point ends where IPOPT from θ_0 ends, in fewer iterations."""
    fast = planned("task2").result("P1b")
    slow = planned("task2", movements=1, least_distance=False).result("P1b")
    assert fast.start["method"] == "least_distance" and fast.start["steps"] >= 1
    assert slow.start["method"] == "previous"
    assert fast.status == 0 and slow.status == 0 and fast.objective > 0
    assert abs(fast.objective - slow.objective) <= 1e-3 * slow.objective, (fast.objective, slow.objective)
    assert fast.iterations < slow.iterations
    assert fast.min_slack["obstacles"] >= -1e-6 and fast.min_slack["arm_arm"] >= -1e-4



def test_hand_start_reaches_the_optimum_of_the_ik_start():
    """Task 2's P#a from the KKT point of their hand rows alone (the Newton refinement where it
    converges, else the hand rows' program solved by IPOPT): every start taken, the optima of the
    solve from the IK point in at most 2 iterations (from the IK point 14-57, measured)."""
    fast = planned("task2")
    slow = planned("task2", movements=1, hand_start=False)
    for name in ("P1a1", "P1a2"):
        a, b = fast.result(name), slow.result(name)
        assert a.start["hand_start"]["method"] in ("kkt", "hand_program"), a.start
        assert "hand_start" not in b.start
        assert a.status == 0 and b.status == 0 and a.iterations <= 2 < b.iterations
        assert abs(a.objective - b.objective) <= 1e-8 * abs(b.objective), (name, a.objective, b.objective)
        assert onp.abs(onp.asarray(a.x) - onp.asarray(b.x)).max() < 1e-5
