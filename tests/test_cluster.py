"""Sweeps on a Dask LocalCluster of 2 worker processes: the serial table, a worker killed with SIGKILL
mid-case, the driver killed with SIGKILL and the sweep run again."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cloudpickle
import pandas as pd
import pytest

from jaxplan.cluster import parse_cluster
from jaxplan.sweeps import sweep
from test_sweeps import _deterministic

ROOT = Path(__file__).resolve().parent.parent
CASES = [{"T": 1.2}, {"T": 1.5, "offset.GreenColumn_targetRight.x": 3000.0}, {"T": 1.8}]
cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test backends travel to the workers


def test_a_cluster_sweep_equals_the_serial_sweep(tmp_path):
    serial = sweep("task1:m1", cases=CASES, out=tmp_path / "serial", progress=False).frame
    spread = sweep("task1:m1", cases=CASES, out=tmp_path / "cluster", progress=False, cluster="local:2")
    assert (spread.ran, spread.skipped) == (3, 0)
    pd.testing.assert_frame_equal(_deterministic(spread.frame), _deterministic(serial))
    # the same spec: a sweep begun serially resumes on a cluster and the other way round
    assert (tmp_path / "serial" / "sweep.json").read_text() == (tmp_path / "cluster" / "sweep.json").read_text()


class KillsItsWorkerOnce:
    """A quick backend (a row of the case's own numbers) that SIGKILLs its worker process in the
    middle of case 2 the first time it meets it (a marker file says it did)."""

    name = "quick"

    def __init__(self, marker, delay=0.0, always=False):
        self.marker, self.delay, self.always = str(marker), delay, always

    def options(self):
        return {}

    def run(self, target, cases, scope):
        for index, case in cases:
            time.sleep(self.delay)
            if index == 2 and (self.always or not os.path.exists(self.marker)):
                Path(self.marker).write_text(str(os.getpid()))
                os.kill(os.getpid(), signal.SIGKILL)
            yield index, {"status": "error", "error": f"T was {case['T']} in process {os.getpid()}",
                          "plan_time_s": 0.0}


QUICK = [{"T": 1.0 + 0.1 * k} for k in range(6)]
MORE = [{"T": 1.0 + 0.05 * k} for k in range(12)]


def test_a_worker_killed_mid_case_loses_no_row_and_doubles_none(tmp_path):
    marker = tmp_path / "killed"
    res = sweep("task1:m1", cases=QUICK, out=tmp_path / "s", backend=KillsItsWorkerOnce(marker), progress=False,
                cluster="local:2")
    assert marker.exists()  # a worker did die in the middle of case 2
    df = res.frame
    assert list(df.case) == list(range(6)) and res.ran == 6
    text, pid = df.error[2].split(" in process ")
    assert text == "T was 1.2" and int(pid) != int(marker.read_text())  # run again by another worker
    lines = (tmp_path / "s" / "results.csv").read_text().splitlines()
    assert len(lines) == 1 + 6 and len({line.split(",")[0] for line in lines[1:]}) == 6
    again = sweep("task1:m1", cases=QUICK, out=tmp_path / "s", backend=KillsItsWorkerOnce(marker), progress=False,
                  cluster="local:2")
    assert (again.ran, again.skipped) == (0, 6)


DRIVER = """
import sys, time
sys.path.insert(0, {tests!r})
from test_cluster import KillsItsWorkerOnce, MORE
from jaxplan.sweeps import sweep
if __name__ == "__main__":  # the LocalCluster's worker processes import this file again
    sweep("task1:m1", cases=MORE, out={out!r}, backend=KillsItsWorkerOnce({marker!r}, delay=0.5),
          progress=False, cluster="local:2")
"""


def test_the_driver_killed_with_sigkill_and_run_again_resumes(tmp_path):
    out, marker = tmp_path / "s", tmp_path / "never"
    marker.write_text("0")  # no worker dies here: only the driver
    script = tmp_path / "driver.py"
    script.write_text(textwrap.dedent(DRIVER.format(tests=str(ROOT / "tests"), out=str(out), marker=str(marker))))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, start_new_session=True)
    csv = out / "results.csv"
    deadline = time.time() + 120
    while time.time() < deadline and (not csv.exists() or len(csv.read_text().splitlines()) < 4):
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its LocalCluster, at once
    proc.wait()
    done = len(csv.read_text().splitlines()) - 1
    assert 3 <= done < 12
    res = sweep("task1:m1", cases=MORE, out=out, backend=KillsItsWorkerOnce(marker), progress=False,
                cluster="local:2")
    assert res.skipped >= done and res.ran == 12 - res.skipped
    assert list(res.frame.case) == list(range(12))
    lines = csv.read_text().splitlines()
    assert len(lines) == 13 and len({line.split(",")[0] for line in lines[1:]}) == 12


def test_a_case_whose_workers_keep_dying_is_a_failed_row(tmp_path):
    backend = KillsItsWorkerOnce(tmp_path / "m", always=True)
    res = sweep("task1:m1", cases=QUICK[:4], out=tmp_path / "s", backend=backend, progress=False, cluster="local:2")
    df = res.frame
    assert list(df.case) == [0, 1, 2, 3] and list(df.status) == ["error"] * 4
    assert "KilledWorker" in df.error[2] and df.error[3].startswith("T was 1.3 in process")


@pytest.mark.parametrize("value, msg", [("local:0", "local:N"), ("local:x", "local:N"), ("", "expected 'local'"),
                                        (3, "expected 'local'")])
def test_bad_cluster_values_are_refused(value, msg, tmp_path):
    with pytest.raises(ValueError, match=msg):
        parse_cluster(value)
    with pytest.raises(ValueError, match=msg):
        sweep("task1:m1", cases=CASES[:1], out=tmp_path / "s", progress=False, cluster=value)


def test_the_cli_takes_a_cluster(tmp_path, capsys):
    from jaxplan.cli import main

    cfg = tmp_path / "sweep.toml"
    cfg.write_text('target = "task1:m1"\n[grid]\nT = [1.5]\n[options]\nverify = false\n')
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--no-progress", "--cluster", "local:1"]) == 0
    assert "1 of 1 cases" in capsys.readouterr().out
    # --cluster alone means local (one worker per core); the finished sweep resumes with nothing to run
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o"), "--no-progress", "--cluster"]) == 0
    assert "ran 0 now, 1 were done" in capsys.readouterr().out
    assert main(["sweep", str(cfg), "--out", str(tmp_path / "o2"), "--cluster", "local:none"]) == 2
    assert "local:N" in capsys.readouterr().err
