"""Sweeps: cases from grids, validation before solving, rows on disk as cases finish, resume."""

import pandas as pd
import pytest

from jaxplan.cli import main
from jaxplan.sweeps import (TIME_SUFFIX, IpoptBackend, SweepMismatch, grid_cases, parse_target,
                            sweep)

# Task 1's first movement (reach-to-grasp); the middle case moves the right hand's grasp target
# 3 m away, which no arm reaches: a case that cannot be solved
CASES = [{"T": 1.2}, {"T": 1.5, "offset.GreenColumn_targetRight.x": 3000.0}, {"T": 1.8}]


def test_grid_is_the_full_product_last_name_fastest():
    cases = grid_cases({"t_b": [0.3, 0.5], "T": [1.0, 1.5, 2.0]})
    assert len(cases) == 6
    assert cases[:2] == [{"t_b": 0.3, "T": 1.0}, {"t_b": 0.3, "T": 1.5}]
    assert cases[-1] == {"t_b": 0.5, "T": 2.0}


@pytest.mark.parametrize("kwargs,msg", [
    (dict(grid={"zeta_obs": [5.0, -1.0]}), r"zeta_obs = -1.0: expected a number in \[0, 500\]"),
    (dict(grid={"nope": [1.0]}), "'nope': unknown"),
    (dict(grid={"m1.t_b": [1.5]}), r"t_b = 1.5: expected a number in \[0.01, 0.99\]"),
    (dict(grid={"N_t": [1]}), r"N_t = 1: expected an integer in \[2, 200\]"),
    (dict(grid={"T": [1e6]}), r"T = 1000000.0: expected a number in \(0, 60\]"),
    (dict(cases=[{"T\n": 1.0}]), "printable, no spaces"),
    (dict(cases=[{"T": 1.0}], max_cases=-1), "max_cases = -1: expected an integer >= 0"),
    (dict(cases=[{"T": 1.0}], bounce="sine"), "bounce: expected one of"),
    (dict(cases=[{"T": 1.0}], collision="sphere"), "collision: expected one of"),
    (dict(cases=[{"T": 1.0}], ellipsoid="inscribed"), r"unknown options \['ellipsoid'\]"),
    (dict(cases=[{"T": 1.0}], screen=float("nan")), "screen = nan: expected a finite threshold"),
    (dict(grid={"offset.Nowhere.x": [1.0]}), "'Nowhere': no such object or target"),
    (dict(grid={"offset.BlueColumn.w": [1.0]}), "offset.NAME.x"),
    (dict(grid={"t_b": []}), "non-empty list"),
    (dict(grid={"t_b": [0.5]}, cases=[{}]), "exactly one of grid"),
    (dict(cases=[{"T": 1.0}], scope="hand"), "scope"),
])
def test_bad_sweeps_are_rejected_before_solving(tmp_path, kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        sweep("task2:m1", out=tmp_path / "s", progress=False, **kwargs)
    assert not (tmp_path / "s").exists()


def test_bad_targets():
    with pytest.raises(ValueError, match="m9 does not exist"):
        parse_target("task2:m9")
    with pytest.raises(ValueError, match="task7"):
        parse_target("task7")
    assert parse_target("task1:m2").problem_names == ["P1a1", "P1a2", "P1b", "P2a1", "P2a2", "P2b"]


class Interrupting:
    """A backend that raises KeyboardInterrupt (Ctrl-C) after `after` finished cases."""

    def __init__(self, inner, after):
        self.inner, self.after, self.name = inner, after, inner.name

    def options(self):
        return self.inner.options()

    def run(self, target, cases, scope):
        for n, item in enumerate(self.inner.run(target, cases, scope)):
            yield item
            if n + 1 == self.after:
                raise KeyboardInterrupt


def _deterministic(df):
    return df[[c for c in df.columns if not c.endswith(TIME_SUFFIX)]]


def test_interrupted_sweep_resumes_to_the_same_table(tmp_path):
    whole = sweep("task1:m1", cases=CASES, out=tmp_path / "whole", progress=False)
    df = whole.frame
    assert list(df.case) == [0, 1, 2] and whole.ran == 3
    assert list(df.status) == ["solved", "error", "solved"]
    assert "UnreachableTarget" in df.error[1] and "right arm" in df.error[1]
    assert pd.isna(df["P1b.objective"][1]) and df["P1b.status"][0] == 0
    assert df["verification"][0] == "passed" and df["min_true_distance_mm"][0] > 0
    assert 0.0 < df["m1.right.time_to_peak_ratio"][2] < 1.0
    assert pd.isna(df["offset.GreenColumn_targetRight.x"][0])

    backend = Interrupting(IpoptBackend(), after=1)
    with pytest.raises(KeyboardInterrupt):
        sweep("task1:m1", cases=CASES, out=tmp_path / "cut", backend=backend, progress=False)
    lines = (tmp_path / "cut" / "results.csv").read_text().splitlines()
    assert len(lines) == 2  # header and the one finished case
    resumed = sweep("task1:m1", cases=CASES, out=tmp_path / "cut", progress=False)
    assert (resumed.ran, resumed.skipped) == (2, 1)
    pd.testing.assert_frame_equal(_deterministic(resumed.frame), _deterministic(df))
    # the CSV journal holds the same rows too (timing columns apart)
    read = [pd.read_csv(p / "results.csv") for p in (tmp_path / "whole", tmp_path / "cut")]
    pd.testing.assert_frame_equal(_deterministic(read[0]), _deterministic(read[1]))

    # a line cut by a crash is not a finished case; the rest is kept; nothing is redone
    with open(tmp_path / "whole" / "results.csv", "a") as f:
        f.write("3,1.9,,solv")
    again = sweep("task1:m1", cases=CASES, out=tmp_path / "whole", progress=False)
    assert (again.ran, again.skipped) == (0, 3)
    assert (tmp_path / "whole" / "results.csv").read_text().endswith("\n")
    # the same directory with another sweep is an error naming what differs
    with pytest.raises(SweepMismatch, match="'cases'"):
        sweep("task1:m1", cases=CASES[:1], out=tmp_path / "whole", progress=False)


def test_sweep_cli(tmp_path, capsys):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text('target = "task1:m1"\n[grid]\nT = [1.5]\n"m1.t_b" = [0.4]\n[options]\nverify = false\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 cases" in out and "solved 1" in out
    df = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert df["m1.t_b"][0] == 0.4 and df["verification"].isna().all()
    bad = tmp_path / "bad.toml"
    bad.write_text('target = "task1"\n')
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o2")]) == 2
    assert "exactly one of [grid] or [[cases]]" in capsys.readouterr().err


class Quick:
    """A backend that 'solves' each case at once (a row of the case's own numbers), to test the
    store without planning."""

    name = "quick"

    def __init__(self, hook=None):
        self.hook = hook

    def options(self):
        return {}

    def run(self, target, cases, scope):
        for index, case in cases:
            if self.hook is not None:
                self.hook(index)
            yield index, {"status": "error", "error": f"T was {case['T']}", "plan_time_s": 0.0}


QUICK = [{"T": 1.0}, {"T": 1.2}, {"T": 1.4}]


def _quick(out, **kw):
    return sweep("task1:m1", cases=QUICK, out=out, backend=Quick(kw.pop("hook", None)), progress=False, **kw)


def test_a_kill_during_a_parquet_write_never_breaks_reading_the_table(tmp_path, monkeypatch):
    import pyarrow.parquet as pq

    _quick(tmp_path / "s", max_cases=1)
    real = pq.write_table
    written = []

    def killed(table, where, *a, **k):  # the process dies with a 0-byte file where it was writing
        written.append(where)
        open(where, "wb").close()
        raise KeyboardInterrupt

    monkeypatch.setattr(pq, "write_table", killed)
    with pytest.raises(KeyboardInterrupt):
        _quick(tmp_path / "s")
    assert written and (tmp_path / "s" / "results.parquet") not in written[0].parents
    assert len(pd.read_parquet(tmp_path / "s" / "results.parquet")) == 1  # readable before resuming
    monkeypatch.setattr(pq, "write_table", real)
    res = _quick(tmp_path / "s")
    assert (res.ran, res.skipped) == (2, 1) and list(res.frame.case) == [0, 1, 2]
    assert not list((tmp_path / "s" / ".staging").iterdir())


def test_lost_parts_run_again_and_an_empty_journal_is_rebuilt(tmp_path):
    whole = _quick(tmp_path / "s")
    (tmp_path / "s" / "results.parquet" / "part-000001.parquet").unlink()  # its CSV line is there
    res = _quick(tmp_path / "s")
    assert (res.ran, res.skipped) == (1, 2)
    pd.testing.assert_frame_equal(res.frame, whole.frame)
    assert len((tmp_path / "s" / "results.csv").read_text().splitlines()) == 4  # no doubled line
    (tmp_path / "s" / "results.csv").write_text("")  # emptied by a crash; every part is intact
    res = _quick(tmp_path / "s")
    assert (res.ran, res.skipped) == (0, 3)
    journal = pd.read_csv(tmp_path / "s" / "results.csv")
    assert list(journal.case) == [0, 1, 2] and list(journal.error) == list(whole.frame.error)


def test_two_sweeps_in_one_directory_are_refused_while_one_runs(tmp_path):
    seen = []

    def second(index):
        if index == 1:
            with pytest.raises(SweepMismatch, match="another sweep is running"):
                _quick(tmp_path / "s")
            seen.append(index)

    res = _quick(tmp_path / "s", hook=second)
    assert seen == [1] and res.ran == 3
    assert _quick(tmp_path / "s").skipped == 3  # the lock is released when the sweep ends
