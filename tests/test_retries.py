"""Retries of the planner (TaskPlanner(retries=k)) on a perturbed case where a first solve fails."""

import jaxplan
from jaxplan.tasks import TaskPlanner


def test_a_stalled_bounce_problem_is_retried_with_other_barrier_options(robot):
    """Task 2's reach-to-grasp with both columns moved (perturbation benchmark case 1): from θ_0
    with the warm-start options IPOPT stalls in local infeasibility in P1b (an obstacle row 11 mm
    short); `retries` re-solves it from θ_0 with adaptive μ, which solves it."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from perturb import case_scene

    scene, _ = case_scene(jaxplan.load_scene("task2"), 2, 1)
    plan = TaskPlanner(scene, robot, movements=1, retries=1).plan()
    r = plan.result("P1b")
    assert r.fallback["first_status"] == 2 and r.fallback["retries"][0]["options"] == {"mu_strategy": "adaptive"}
    assert r.success and r.status == 0 and not r.violated, (r.status, r.violated)
