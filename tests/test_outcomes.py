"""Honest outcomes and the defects found by probing: exit codes, errors before work, one-line errors."""

import types

import numpy as onp
import pytest

import jaxplan
import jaxplan.tasks
from jaxplan.cli import main
from jaxplan.least_distance import ldp_step
from jaxplan.scene import rigid_move


def _fake_plan(passed: bool, solved: bool = True):
    report = {"stages": [], "factor": 10, "passed": passed, "failures": [] if passed else ["a failure"]}
    return types.SimpleNamespace(task="task1", problems=[], verification=report, all_solved=solved, times={})


@pytest.mark.parametrize("passed,solved,code", [(True, True, 0), (False, True, 1), (True, False, 1)])
def test_plan_exit_code_follows_solve_and_verification(monkeypatch, capsys, passed, solved, code):
    monkeypatch.setattr(jaxplan.tasks, "plan_task", lambda *a, **k: _fake_plan(passed, solved))
    assert main(["plan", "task1"]) == code
    assert ("FAILED" in capsys.readouterr().out) == (not passed)


def test_ctrl_c_during_plan_is_one_line_and_130(monkeypatch, capsys):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(jaxplan.tasks, "plan_task", interrupted)
    assert main(["plan", "task1"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "jaxplan plan: interrupted"


def _never(*a, **k):
    raise AssertionError("planning started before the input was checked")


@pytest.mark.parametrize("argv,msg", [
    (["plan", "task1", "--out", "/proc/jaxplan-out"], "--out /proc/jaxplan-out: cannot write there"),
    (["plan", "task1", "--screen", "nan"], "screen = nan: expected a finite threshold"),
    (["plan", "task1", "--screen", "-1"], "screen = -1.0: expected a finite threshold"),
    (["plan", "task1", "--set", "T=1e300"], r"T = 1e+300: expected a number in (0, 60]"),
    (["plan", "task1", "--set", "m1.N_t=100000"], "N_t = 100000: expected an integer in [2, 200]"),
])
def test_bad_plan_input_is_refused_before_any_work(monkeypatch, capsys, argv, msg):
    monkeypatch.setattr(jaxplan.tasks.TaskPlanner, "plan", _never)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1, err


def test_metrics_and_sweep_errors_are_one_line_naming_the_file(tmp_path, capsys):
    d = tmp_path / "plan"
    d.mkdir()
    (d / "results.json").write_text('{"stages": []}')
    (d / "trajectory.npz").write_bytes(b"PK\x03\x04 truncated")
    assert main(["metrics", str(d)]) == 2
    err = capsys.readouterr().err
    assert "trajectory.npz: not a readable trajectory" in err and err.count("\n") == 1
    (d / "results.json").write_text("{not json")
    assert main(["metrics", str(d)]) == 2
    assert "results.json: not a results file" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path), "--out", str(tmp_path / "o")]) == 2  # a directory as config
    assert "is a directory" in capsys.readouterr().err
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('target = "task1"\n# caf\xe9\n'.encode("latin-1"))
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "not UTF-8" in err
    cfg = tmp_path / "opts.toml"
    cfg.write_text('target = "task1:m1"\n[grid]\nT = [1.5]\n[options]\nellipsoid = "inscribed"\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o3"), "--no-progress"]) == 2
    assert "unknown options ['ellipsoid']" in capsys.readouterr().err
    assert not (tmp_path / "o3").exists()


def test_ldp_step_without_any_row_or_finite_bound_returns_the_target():
    """The case that aborted scipy's nnls (an empty matrix; the steps used it until session 22) is
    answered: x̄, no multiplier."""
    n = 18
    xbar = onp.linspace(-1.0, 1.0, n)
    s = ldp_step(onp.zeros(0), onp.zeros((0, n)), onp.zeros(n), onp.ones(n), xbar,
                 onp.full(n, -onp.inf), onp.full(n, onp.inf))
    assert s.ok and onp.array_equal(onp.asarray(s.x), xbar) and s.mult_g.shape == (0,) and not onp.any(s.mult_lo)


def test_violated_rows_make_a_status_0_result_a_failure():
    from jaxplan.plan import ProblemResult

    base = dict(name="P1a1", kind="P#a", N=14, N_t=None, added_samples=0, M=10, objective=1.0, status=0,
                message="Solve_Succeeded", iterations=3, solve_time=0.1, compile_time=0.0,
                max_violation=0.0, eval_time=0.0, x=onp.zeros(14))
    ok = ProblemResult(min_slack={"hand_position": 0.5}, **base)
    bad = ProblemResult(min_slack={"hand_position": -99.0}, violated={"hand_position": 99.0}, **base)
    assert ok.success and not bad.success
    from jaxplan.problems import violations

    assert violations({"hand_position": -99.0, "obstacles": -1e-7}, True) == {"hand_position": 99.0}
    assert violations({"obstacles": -1e-4}, True) == {"obstacles": 1e-4}  # mm rows: 1e-5 mm
    assert violations({"obstacles": -1e-4}, False) == {"obstacles": 1e-4}


def test_rigid_move_keeps_a_column_and_its_target_together(task2):
    obj, tgt = "MagentaColumn", "MagentaColumn_targetRight"
    moved = rigid_move(task2, [obj, tgt], (10.0, -20.0, 5.0), onp.radians(8.0))
    a, b = task2.object(obj), moved.object(obj)
    ta, tb = task2.targets[tgt], moved.targets[tgt]
    assert onp.allclose(b.position, a.position + [10.0, -20.0, 5.0])
    # the target's pose relative to the column is unchanged
    assert onp.allclose(b.rotation.T @ (tb.position - b.position), a.rotation.T @ (ta.position - a.position))
    assert onp.allclose(b.rotation.T @ tb.rotation, a.rotation.T @ ta.rotation, atol=1e-12)
    Rz = b.rotation @ a.rotation.T
    assert abs(onp.degrees(onp.arctan2(Rz[1, 0], Rz[0, 0])) - 8.0) < 1e-9 and abs(Rz[2, 2] - 1) < 1e-12
    with pytest.raises(ValueError, match="no object or target 'Teapot'"):
        rigid_move(task2, ["Teapot"], (0.0, 0.0, 0.0))


def test_own_target_rows_at_every_sample_the_last_at_zero_margin():
    """ε_own: ζ, then ζ/100, then 0 near the object; no sample is left without rows (HUMP leaves the
    last 10 % free, which let fingers into the column just released); retreat mirrors approach."""
    from jaxplan.problems import own_margin

    taus = onp.arange(1, 20) / 20
    eps = own_margin(taus, 20, 10.0, "approach")
    assert onp.all(onp.isfinite(eps)) and eps[0] == 10.0 and eps[-1] == 0.0
    assert set(onp.unique(eps)) == {0.0, 0.1, 10.0} and onp.all(onp.diff(eps) <= 0)
    assert onp.array_equal(own_margin(1.0 - taus, 20, 10.0, "retreat"), eps)


def test_the_screen_default_is_the_solvers_own_and_a_given_one_is_kept():
    """screen="auto" (the default): IPOPT screens at 10, the IPM carries every row (it computes the
    masked rows anyway); a threshold or None given is used on either solver."""
    from jaxplan.tasks import TaskPlanner

    assert TaskPlanner("task1").policy.screen == 10.0
    assert TaskPlanner("task1", solver="ipm").policy.screen is None
    assert TaskPlanner("task1", solver="ipm", screen=3.0).policy.screen == 3.0
    assert TaskPlanner("task1", screen=None).policy.screen is None
    with pytest.raises(ValueError, match="screen = 'often': expected a finite threshold"):
        TaskPlanner("task1", screen="often")


def test_the_cli_screen_is_auto_a_number_or_0(monkeypatch, capsys):
    seen = []

    def plan_task(*a, **k):  # records the screen, then stops the command (as Ctrl-C)
        seen.append(k["screen"])
        raise KeyboardInterrupt

    monkeypatch.setattr(jaxplan.tasks, "plan_task", plan_task)
    for arg, want in ((None, "auto"), ("auto", "auto"), ("3", 3.0), ("0", None)):
        assert main(["plan", "task1", *(["--screen", arg] if arg else [])]) == 130
        assert seen[-1] == want, arg
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        main(["plan", "task1", "--screen", "often"])
    assert err.value.code == 2 and "'often': expected 'auto' or a number (0: none)" in capsys.readouterr().err


class _Unsolving:
    """A solver whose every solve ends unsolved at its start (status 3, stalled), solving nothing."""

    exact_hessian = True
    warm_options = local_options = {}
    retry_options = ()

    def __init__(self):
        self.calls = 0

    def solve(self, program, x0, start=None, warm=None):
        import dataclasses

        from jaxplan.strategies import _unsolved

        self.calls += 1
        sol, stats = _unsolved(program, x0 if start is None else start.x, "stalled (a test's solver)")
        return dataclasses.replace(sol, status=3), stats


def test_a_plan_with_stop_at_failure_ends_at_its_first_unsolved_problem():
    """stop_at_failure=True (the sweep backends' default): P1a1 fails, so nothing after it is posed or
    solved; the row says which problem failed and leaves the later problems' columns empty. False
    (TaskPlanner's default) plans every problem; a dry run ignores the option."""
    import dataclasses

    from jaxplan.sweeps import JaxBackend, Target, case_planner, plan_row
    from jaxplan.tasks import TaskPlanner
    from jaxplan.verify import verify_plan

    plans = {}
    for stop in (True, False):
        pl = TaskPlanner("task1", movements=1, start="previous", known_optimum=False, least_distance=False,
                         screen=None, stop_at_failure=stop)
        pl.solver = _Unsolving()
        plans[stop] = (pl.plan(), pl)
    stopped, pl = plans[True]
    assert [r.name for r in stopped.problems] == ["P1a1"] and stopped.stages == [] and not stopped.all_solved
    assert [p.name for p in pl.posed] == ["P1a1"] and pl.solver.calls == 3  # the solve, the reach, again
    assert stopped.problems[0].status == 3
    row = plan_row(pl.robot, dataclasses.replace(stopped, verification=verify_plan(pl.robot, stopped)))
    assert row["status"] == "solver-failed" and (row["problems"], row["problems_solved"]) == (1, 0)
    assert row["P1a1.status"] == 3 and "P1b.status" not in row and row["min_true_distance_mm"] is None
    assert [r.name for r in plans[False][0].problems] == ["P1a1", "P1a2", "P1b"]
    dry = TaskPlanner("task1", movements=1, dry=True, stop_at_failure=True).plan()
    assert [r.name for r in dry.problems] == ["P1a1", "P1a2", "P1b"]
    # the backends' default, and what their planners get
    assert JaxBackend().options()["stop_at_failure"] is True
    target = Target(jaxplan.load_scene("task1"), movements=1)
    for stop in (True, False):
        opts = JaxBackend(stop_at_failure=stop).options()
        assert case_planner(pl.robot, target, {}, opts, "ipm").stop_at_failure is stop
    with pytest.raises(ValueError, match="stop_at_failure = 'yes': expected True or False"):
        TaskPlanner("task1", stop_at_failure="yes")
