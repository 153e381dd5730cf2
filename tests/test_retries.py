"""Retries of the planner (TaskPlanner(retries=k)) on a perturbed case where a first solve fails."""

import sys
from pathlib import Path

import jaxplan
from jaxplan.tasks import TaskPlanner

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))  # the benchmarks' cases


def test_a_stalled_bounce_problem_is_retried_with_other_barrier_options(robot):
    """Task 2's reach-to-grasp with both columns moved (perturbation benchmark case 1): from θ_0
    with the warm-start options IPOPT stalls in local infeasibility in P1b (an obstacle row 11 mm
    short); `retries` re-solves it from θ_0 with adaptive μ, which solves it."""
    from perturb import case_scene

    scene, _ = case_scene(jaxplan.load_scene("task2"), 2, 1)
    plan = TaskPlanner(scene, robot, movements=1, retries=1).plan()
    r = plan.result("P1b")
    assert r.fallback["first_status"] == 2 and r.fallback["retries"][0]["options"] == {"mu_strategy": "adaptive"}
    assert r.success and r.status == 0 and not r.violated, (r.status, r.violated)


def test_a_bounce_problem_that_fails_from_theta_0_is_solved_from_its_other_start(robot):
    """Perturbed case 30 of benchmarks/throughput.py (each hand's column and target moved): P1b's
    least-distance steps from θ_0 do not settle. The planner's IPM solves it from θ_0 (its local
    options, μ_0 = 1e-6, beginning in restoration: `infeasible_options`) with no fallback, every row
    met. With its warm options (μ_0 = 1e-3) as local options and no restoration first it fails from θ_0; its
    other start, θ_f (tasks.OTHER_STARTS_ALONG), settles, the IPM solves it from there and the plan
    verifies."""
    from throughput import perturbed_cases

    from jaxplan.sweeps import Target, split_case
    from jaxplan.verify import verify_plan

    task2 = jaxplan.load_scene("task2")
    scene, _ = split_case(Target(task2, movements=1), perturbed_cases(task2, 31)[30])
    first = TaskPlanner(scene, robot, movements=1, solver="ipm").plan().result("P1b")
    assert first.success and first.fallback is None and not first.violated
    planner = TaskPlanner(scene, robot, movements=1, solver="ipm")
    planner.solver.local_options, planner.solver.infeasible_options = planner.solver.warm_options, {}
    plan = planner.plan()
    r = plan.result("P1b")
    assert r.fallback["first_status"] not in (0, 1) and "retries" not in r.fallback
    tried = r.fallback["other_starts"]
    assert len(tried) == 1 and tried[0]["start"] == 0 and tried[0]["status"] == 0 and tried[0]["objective"] < 0.1
    assert r.fallback["kept"] == 0 and r.success and not r.violated
    rep = verify_plan(robot, plan, distances="jax")
    assert rep["passed"], rep["failures"]
