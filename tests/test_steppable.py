"""The steppable planner: generators driven in lock-step give the plans of serial runs."""

import numpy as onp

from jaxplan import strategies
from jaxplan.tasks import TaskPlanner, drive_many

CASES = [{}, {"T": 1.2, "zeta_obs": 8.0}]


def _same(a, b):
    assert [r.name for r in a.problems] == [r.name for r in b.problems]
    for ra, rb in zip(a.problems, b.problems):
        assert (ra.status, ra.iterations, ra.M, ra.rows_passed, ra.added_samples) == \
            (rb.status, rb.iterations, rb.M, rb.rows_passed, rb.added_samples), ra.name
        assert ra.objective == rb.objective and onp.array_equal(ra.x, rb.x), ra.name
    for sa, sb in zip(a.stages, b.stages):
        assert sa.name == sb.name and onp.array_equal(onp.asarray(sa.boundary.theta_b),
                                                      onp.asarray(sb.boundary.theta_b))


def test_two_cases_in_lock_step_by_hand_equal_serial_runs():
    serial = [TaskPlanner("task1", overrides=o, movements=1).plan() for o in CASES]
    planners = [TaskPlanner("task1", overrides=o, movements=1) for o in CASES]
    gens = [p.steps() for p in planners]
    pending = [next(g) for g in gens]
    plans, rounds = [None, None], 0
    while any(p is not None for p in pending):
        rounds += 1
        for i, (pl, posed) in enumerate(zip(planners, pending)):
            if posed is None:
                continue
            try:
                pending[i] = gens[i].send(strategies.solve(pl.policy, pl.solver, posed))
            except StopIteration as stop:
                plans[i], pending[i] = stop.value, None
    assert rounds >= 3  # P1a1, P1a2, P1b at least
    for a, b in zip(plans, serial):
        _same(a, b)
    # the library's lock-step driver: one call per round with every unfinished case's problem
    planners = [TaskPlanner("task1", overrides=o, movements=1) for o in CASES]
    batches = []

    def solve_many(posed):
        batches.append([p.name for p in posed])
        return [strategies.solve(planners[0].policy, planners[0].solver, p) for p in posed]

    for a, b in zip(drive_many([p.steps() for p in planners], solve_many), serial):
        _same(a, b)
    assert batches[0] == ["P1a1", "P1a1"] and len(batches) == rounds
