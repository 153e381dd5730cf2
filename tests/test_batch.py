"""The batched path: exact sphere–box distances in JAX, strategies over stacked lanes, the JAX sweep
backend (grid, resume, a failing lane as a row, agreement with the IPOPT backend)."""

import numpy as onp
import pandas as pd
import pytest

from jaxplan import ipm, nlp, strategies
from jaxplan.differentiate import differentiable
from jaxplan.meshes import sphere_box_distance
from jaxplan.scene import Box
from jaxplan.sweeps import JaxBackend, sweep
from jaxplan.tasks import TaskPlanner
from jaxplan.verify import box_clearances
from test_sweeps import Interrupting, _deterministic

SENS = ["T", "beta"]
CASES = [{"T": 1.2}, {"T": 1.5, "offset.GreenColumn_targetRight.x": 3000.0}, {"T": 1.8}]


def _random_box(rng, name):
    return Box(name=name, position=rng.uniform(-200, 200, 3), rpy=rng.uniform(-onp.pi, onp.pi, 3),
               size=rng.uniform(5, 300, 3))


def test_verification_distances_in_jax_equal_trimesh_on_scene_boxes():
    """verify.box_clearances (scene boxes stacked, all pairs in one call) is the mesh distance
    (geometry's formula itself: tests/test_geometry.py on 10 000 pairs)."""
    rng = onp.random.default_rng(7)
    boxes = [_random_box(rng, f"b{i}") for i in range(10)]
    spheres = onp.concatenate([rng.uniform(-400, 400, (300, 3)), rng.uniform(0, 60, (300, 1))], axis=1)
    jax_d = box_clearances(spheres, boxes)
    mesh_d = onp.stack([sphere_box_distance(spheres, b) for b in boxes])
    assert jax_d.shape == (10, 300)
    assert (jax_d < 0).sum() > 30 and (jax_d > 0).sum() > 30  # inside and outside both met
    assert onp.max(onp.abs(jax_d - mesh_d)) <= 1e-6


def test_lanes_are_padded_to_the_next_power_of_two_with_copies_of_the_last():
    """nlp.padded, the one padding rule of every batch (map_lanes, the IPM's lanes and compaction,
    the least-distance lanes, verification's spheres, the report's frames)."""
    for idx in ([4], [0, 1], [3, 5, 7], [2, 9, 4, 1, 8], list(range(9))):
        pad = nlp.padded(idx)
        assert len(pad) == nlp.lanes_bucket(len(idx)) and len(pad) & (len(pad) - 1) == 0 and len(pad) >= len(idx)
        assert pad[:len(idx)].tolist() == idx and set(pad[len(idx):].tolist()) <= {idx[-1]}
    assert nlp.padded([3, 5, 7]).tolist() == [3, 5, 7, 7] and len(nlp.padded(list(range(9)))) == 16
    assert nlp.padded([]).tolist() == []


def test_lanes_solved_together_equal_lanes_solved_alone():
    planners = [TaskPlanner("task1", movements=1, dry=True, overrides=o) for o in ({}, {"zeta_obs": 25.0})]
    posed = []
    for pl in planners:
        pl.plan()
        posed.append(pl.posed[0])  # P1a1 of each case: one layout
    solver = ipm.IpmSolver()
    policy = TaskPlanner("task1").policy
    together = strategies.solve_many(policy, solver, posed)
    for p, both in zip(posed, together):
        alone = strategies.solve(policy, solver, p)
        assert both.solution.status == alone.solution.status == 0
        assert abs(float(both.solution.f) - float(alone.solution.f)) <= 1e-9 * abs(float(alone.solution.f))
        onp.testing.assert_allclose(both.solution.x, alone.solution.x, atol=1e-7)
        assert both.start["method"] == "ik" and both.start["converged"]


def test_jax_backend_grid_resume_failing_lane_and_agreement_with_ipopt(tmp_path):
    whole = sweep("task1:m1", cases=CASES, out=tmp_path / "whole", backend="jax", chunk=2, progress=False,
                  sensitivity=SENS)
    df = whole.frame
    assert list(df.case) == [0, 1, 2] and whole.ran == 3
    assert list(df.status) == ["solved", "error", "solved"]  # the unreachable lane fails alone
    assert "UnreachableTarget" in df.error[1]
    assert (df.verification[[0, 2]] == "passed").all() and (df["min_true_distance_mm"][[0, 2]] > 0).all()
    spec = (tmp_path / "whole" / "sweep.json").read_text()
    assert '"backend": "jax"' in spec and '"verify": "jax"' in spec

    # interrupted after the first chunk's rows, then resumed: the same table
    with pytest.raises(KeyboardInterrupt):
        sweep("task1:m1", cases=CASES, out=tmp_path / "cut",
              backend=Interrupting(JaxBackend(chunk=2, sensitivity=SENS), 2), progress=False)
    assert len((tmp_path / "cut" / "results.csv").read_text().splitlines()) == 3
    resumed = sweep("task1:m1", cases=CASES, out=tmp_path / "cut", solver="ipm", chunk=2, progress=False,
                    sensitivity=SENS)
    assert (resumed.ran, resumed.skipped) == (1, 2)
    pd.testing.assert_frame_equal(_deterministic(resumed.frame), _deterministic(df))

    # the IPOPT backend on the same cases: the same statuses, and the same optima
    ref = sweep("task1:m1", cases=CASES, out=tmp_path / "ipopt", progress=False, sensitivity=SENS).frame
    assert list(ref.status) == list(df.status)
    for name in ("P1a1", "P1a2", "P1b"):
        a, b = df[f"{name}.objective"][[0, 2]].to_numpy(), ref[f"{name}.objective"][[0, 2]].to_numpy()
        assert onp.all(onp.abs(a - b) <= 1e-6 * onp.abs(b) + 1e-9), name
    onp.testing.assert_allclose(df["m1.right.time_to_peak_ratio"][[0, 2]], ref["m1.right.time_to_peak_ratio"][[0, 2]],
                                atol=1e-4)

    # the sensitivity columns: both backends, and the derivative of the movement planned alone
    cols = [c for c in df.columns if ".d_" in c]
    assert len(cols) == 31 * len(SENS) and df[cols].iloc[[0, 2]].notna().all().all() and df[cols].iloc[1].isna().all()
    onp.testing.assert_allclose(df[cols].iloc[[0, 2]], ref[cols].iloc[[0, 2]], rtol=1e-5, atol=1e-6)
    values, jac = differentiable("task1", params=SENS, movement=1, overrides=CASES[2]).jacobian()
    for who, metric in (("right", "peak_speed"), ("left", "path_length"), ("sync", "peak_speed_lag")):
        for p in SENS:
            want = float(jac[who][metric][p])
            assert abs(df[f"m1.{who}.{metric}.d_{p}"][2] - want) <= 1e-7 * (1 + abs(want)), (who, metric, p)
    assert abs(df["m1.right.peak_speed.d_T"][2] + df["m1.right.peak_speed"][2] / 1.8) <= 1e-3  # v ∝ 1/T (eq. 1)


@pytest.mark.parametrize("kwargs, msg", [
    (dict(backend="gpu"), "backend = 'gpu'"),
    (dict(solver="cplex"), "solver = 'cplex'"),
    (dict(backend="ipopt", solver="ipm"), "disagree"),
    (dict(backend="jax", chunk=0), "chunk = 0"),
    (dict(backend="jax", verify="mesh"), "verify = 'mesh'"),
    (dict(backend="jax", retries=2), "unknown options \\['retries'\\] of the jax backend"),
    (dict(backend="jax", stop_at_failure="no"), "stop_at_failure = 'no': expected True or False"),
    (dict(sensitivity=["t_b", "speed"]), "sensitivity = \\['t_b', 'speed'\\]"),
    (dict(backend="jax", sensitivity=["T", "T"]), "distinct parameter names"),
    (dict(sensitivity="T", scope="task"), "expected scope 'plan'"),
])
def test_bad_backend_options_are_refused_before_solving(tmp_path, kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        sweep("task1:m1", cases=CASES[:1], out=tmp_path / "s", progress=False, **kwargs)


class _StallsAwayFrom:
    """IPOPT, except that a solve not started from `x_good` reports a stall (status 3)."""

    exact_hessian = True
    retry_options = ()

    def __init__(self, x_good):
        from jaxplan.ipopt import WARM_START, IpoptSolver

        self.inner, self.x_good, self.warm_options = IpoptSolver(), onp.asarray(x_good), WARM_START
        self.calls = []

    def solve(self, program, x0, start=None, warm=None):
        import dataclasses

        self.calls.append((onp.asarray(x0), warm))
        sol, stats = self.inner.solve(program, x0, start=start, warm=warm)
        if not onp.allclose(x0, self.x_good):
            sol = dataclasses.replace(sol, status=3)
        return sol, stats


def test_a_p_a_whose_ik_missed_its_goals_starts_from_the_ik_point_with_the_default_options(monkeypatch):
    pl = TaskPlanner("task1", movements=1, dry=True)
    pl.plan()
    posed = pl.posed[0]
    x_ik, info = strategies.ik_start(posed.program, posed.x0)
    assert info["converged"]
    for converged in (True, False):
        seen = {**info, "converged": converged}
        monkeypatch.setattr(strategies, "ik_start_many", lambda progs, x0s, seed=0, seen=seen: [(x_ik, seen)])
        solver = _StallsAwayFrom(x_ik)  # fails from anywhere else (x0, the reaching start)
        solved = strategies.solve(strategies.SolvePolicy(screen=None), solver, posed)  # one solve: no screening
        assert solved.solution.status == 0 and solved.start["converged"] is converged and solved.fallback is None
        onp.testing.assert_allclose(solver.calls[0][0], x_ik)
        assert solver.calls[0][1] == (solver.warm_options if converged else None)


class _Recording:
    """IPOPT that records the row mask, start and options of each solve."""

    exact_hessian = True
    retry_options = ()
    warm_options, local_options = {"mu_init": 1e-3}, {"mu_init": 1e-5}

    def __init__(self):
        from jaxplan.ipopt import IpoptSolver

        self.inner, self.calls = IpoptSolver(), []

    def solve(self, program, x0, start=None, warm=None):
        self.calls.append((onp.asarray(program.row_mask, bool).copy(), start, warm))
        return self.inner.solve(program, x0, start=start, warm=warm)


def test_a_lane_with_a_primal_dual_start_is_screened_at_the_start():
    """strategies.screened_many: a lane's first round carries the rows that screening passes where
    the solver begins, at its primal–dual start's x (with the start's rows g where it has them),
    not at x0."""
    pl = TaskPlanner("task1", movements=1, dry=True)
    pl.plan()
    p, x0 = pl.posed[0].program, pl.posed[0].x0
    x_ik, _ = strategies.ik_start(p, x0)
    scale, th = strategies._screen_vector(strategies.SolvePolicy(), p), 10.0
    at_x0, at_ik = (strategies.screened_rows(p, x, th, scale) for x in (x0, x_ik))
    assert (at_x0 != at_ik).any()  # the two points screen differently
    zeros = onp.zeros(p.n)
    for g in (None, onp.where(onp.arange(p.layout.m) % 2 == 0, -1.0, 1e9)):  # g: rows that pass every other
        solver = _Recording()
        start = strategies.primal_dual_start(p, x_ik, slice(None), onp.zeros(p.layout.m), zeros, zeros, g)
        strategies.screened_many(solver, [p], [x0], [th], [scale], [None], restrict=False, starts=[start])
        mask, used, _ = solver.calls[0]
        assert used is start
        expected = at_ik if g is None else onp.asarray(p.row_mask, bool) & (g < 0)
        onp.testing.assert_array_equal(mask, expected)


def test_a_bounce_problem_without_a_least_distance_start_is_solved_from_x0_with_the_local_options():
    """strategies.solve_bounce_many: a P#b lane that starts from x0 (here the least-distance steps
    are off) is solved with the solver's local_options, not its warm_options."""
    pl = TaskPlanner("task1", movements=1, dry=True)
    pl.plan()
    posed = next(p for p in pl.posed if p.kind == "P#b")
    solver = _Recording()
    policy = strategies.SolvePolicy(known_optimum=False, least_distance=False, screen=None)
    solved = strategies.solve(policy, solver, posed)
    assert len(solver.calls) == 1 and solved.start == {"method": "previous"}
    _, start, warm = solver.calls[0]
    assert start is None and warm == solver.local_options


def test_a_batched_solve_that_raises_costs_only_the_case_that_raises_alone(tmp_path, monkeypatch):
    """A solver call that raises for a batch holding case 1's P1b (T = 1.8): the chunk's cases are
    planned again one at a time; case 0 is solved and verified as in a batch, case 1 is an error
    row with the exception."""
    real = strategies.solve_many

    def raising(policy, solver, posed):
        if any(p.kind == "P#b" and float(p.program.data.boundary.T) == 1.8 for p in posed):
            raise RuntimeError("injected failure of case 1's P1b")
        return real(policy, solver, posed)

    monkeypatch.setattr(strategies, "solve_many", raising)
    res = sweep("task1:m1", cases=[CASES[0], CASES[2]], out=tmp_path / "s", backend="jax", chunk=2, progress=False)
    df = res.frame
    assert list(df.status) == ["solved", "error"] and df.verification[0] == "passed"
    assert "RuntimeError: injected failure of case 1's P1b" in df.error[1]


def test_a_bounce_lane_whose_least_distance_steps_give_no_start_gets_the_solvers_infeasible_options(monkeypatch):
    """strategies: where the least-distance steps give a P#b lane no start (its linearized rows
    inconsistent), the lane is solved from x0 with the solver's `infeasible_options` merged over its
    local_options (the IPM's begins in restoration); a lane the steps start is solved from that start
    with its own options, and a solver without the attribute gets its local_options alone."""
    pl = TaskPlanner("task1", movements=1, dry=True)
    pl.plan()
    posed = next(p for p in pl.posed if p.kind == "P#b")
    real = strategies.least_distance_start_many
    for started in (False, True):
        def steps(programs, xs, scales, started=started):
            out, tc = real(programs, xs, scales)
            return [(ldp, start if started else None) for ldp, start in out], tc

        monkeypatch.setattr(strategies, "least_distance_start_many", steps)
        for extra in ({"start_with_resto": "yes"}, None):
            solver = _Recording()
            if extra is not None:
                solver.infeasible_options = extra
            policy = strategies.SolvePolicy(known_optimum=False, screen=None, retries=0, other_starts=False)
            strategies.solve(policy, solver, posed)
            _, start, warm = solver.calls[0]
            if started:
                assert start is not None and warm == solver.local_options
            else:
                assert start is None and warm == {**solver.local_options, **(extra or {})}
