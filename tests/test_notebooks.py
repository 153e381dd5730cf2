"""The notebooks run top to bottom (small grids) and their outputs are stripped in git."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
# Task 2's reproduction is the slow half of notebook 1 and is covered by test_tasks; the by-hand
# default plans both tasks. Notebook 2 (its full grid on the batched backend) runs in
# test_notebooks_batched.py, a file of its own, so that the two notebook files share the workers.
# Notebook 4 calibrates movement 1 only (each further movement re-plans the ones before it).
PARAMS = {"01_reproduce_tasks": {"TASKS": ["task1"]},
          "04_gradients": {"MOVEMENTS": [1], "TB_GRID": [0.4, 0.5, 0.6], "PLANS": 3}}
IN_OWN_FILE = ("02_sweep_tb_T",)


def test_there_are_four_notebooks():
    assert [p.stem for p in NOTEBOOKS] == ["01_reproduce_tasks", "02_sweep_tb_T", "03_sweep_clearances",
                                           "04_gradients"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_outputs_are_stripped(path):
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, path.name


def run_notebook(path, out_dir, **params):
    """Execute a notebook with its parameters cell overridden (papermill style), in the repo root."""
    nb = nbformat.read(path, as_version=4)
    idx = next(i for i, c in enumerate(nb.cells) if "parameters" in c.metadata.get("tags", []))
    lines = [f"OUT = {str(out_dir)!r}"] + [f"{k} = {v!r}" for k, v in params.items()]
    nb.cells.insert(idx + 1, nbformat.v4.new_code_cell("\n".join(lines)))
    NotebookClient(nb, timeout=1200, kernel_name="python3",
                   resources={"metadata": {"path": str(ROOT)}}).execute()
    return nb


def check_ran(nb):
    """No error output, and the figures shown."""
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if "image/png" in o.get("data", {})]
    assert images, "the notebook shows its figures"


@pytest.mark.parametrize("path", [p for p in NOTEBOOKS if p.stem not in IN_OWN_FILE], ids=lambda p: p.stem)
def test_notebook_runs(path, tmp_path):
    check_ran(run_notebook(path, tmp_path / "out", **PARAMS.get(path.stem, {})))
