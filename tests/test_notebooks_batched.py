"""Notebook 2 with its full t_b × T grid (25 cases of Task 2's reach-to-grasp) on the batched JAX
backend (a file of its own: pytest-xdist runs it beside the other notebooks)."""

import json
from pathlib import Path

import pandas as pd

from test_notebooks import ROOT, check_ran, run_notebook


def test_notebook_02_runs_its_full_grid_on_the_batched_backend(tmp_path):
    nb = run_notebook(ROOT / "notebooks" / "02_sweep_tb_T.ipynb", tmp_path / "out", FULL_GRID=True, SOLVER="ipm")
    check_ran(nb)
    out = Path(str(tmp_path / "out") + "-full-ipm")
    spec = json.loads((out / "sweep.json").read_text())
    assert spec["backend"] == "jax" and len(spec["cases"]) == 25
    df = pd.read_csv(out / "results.csv")
    assert len(df) == 25 and (df.status == "solved").all() and (df.verification == "passed").all()
