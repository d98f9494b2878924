"""The notebooks in ``notebooks/``: every one runs top to bottom at its small size, and is committed stripped."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("*.ipynb"))
#: Set for every notebook: the small sizes (each notebook reads them in its first code cell).
COMMON_ENV = {"GUIDER_NOTEBOOK_SMALL": "1"}
#: Extra environment per notebook file name (e.g. a checkpoint a notebook should load instead of training);
#: ``{out}`` in a value stands for the test's ``GUIDER_NOTEBOOK_OUT`` folder.
NOTEBOOK_ENV: dict[str, dict[str, str]] = {
    # An empty results folder: the notebook runs its tiny `guider reproduce` preset there, then reads it back.
    "reproduce.ipynb": {"GUIDER_REPRODUCE_RESULTS": "{out}/run", "GUIDER_REPRODUCE_RUN_IF_MISSING": "1"},
}
#: Files (or folders) a notebook must have written under its ``GUIDER_NOTEBOOK_OUT``.
EXPECTED_OUTPUTS: dict[str, list[str]] = {
    "quickstart.ipynb": ["iqn_quickstart.zip", "fig5_metrics.png", "fig7_trajectories.png", "tb/IQN_1"],
    "reproduce.ipynb": [
        "run/report.json",
        "run/maritime/train/pgm_iqn_s0/final_model.zip",
        "maritime_table3_vs_paper.md",
        "maritime_fig4_training.png",
    ],
}
#: Seconds allowed per cell, per notebook (default below).
CELL_TIMEOUT: dict[str, int] = {"reproduce.ipynb": 120}
DEFAULT_CELL_TIMEOUT = 300


def test_the_notebooks_folder_holds_the_quickstart_and_the_reproduction():
    assert NOTEBOOKS_DIR / "quickstart.ipynb" in NOTEBOOKS and NOTEBOOKS_DIR / "reproduce.ipynb" in NOTEBOOKS
    unknown = (set(NOTEBOOK_ENV) | set(CELL_TIMEOUT) | set(EXPECTED_OUTPUTS)) - {path.name for path in NOTEBOOKS}
    assert not unknown, f"settings for notebooks that do not exist: {sorted(unknown)}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.name)
def test_notebook_is_committed_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{path.name} cell {index} has outputs: strip them before committing"
            assert cell.execution_count is None, f"{path.name} cell {index} has an execution count"
        assert "execution" not in cell.metadata, f"{path.name} cell {index} has execution timings in its metadata"
    assert notebook.metadata.get("kernelspec", {}).get("name") == "python3", path.name
    assert "widgets" not in notebook.metadata, f"{path.name} holds widget state"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda path: path.name)
def test_notebook_runs_at_small_size(path, tmp_path, monkeypatch):
    # The kernel is a child process: it inherits this environment (one thread, as the rest of the suite runs).
    out = str(tmp_path / "out")
    extra = {name: value.replace("{out}", out) for name, value in NOTEBOOK_ENV.get(path.name, {}).items()}
    env = {**COMMON_ENV, "GUIDER_NOTEBOOK_OUT": out, **extra}
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    committed = path.read_bytes()
    notebook = nbformat.reads(committed.decode(), as_version=4)
    client = NotebookClient(
        notebook,
        timeout=CELL_TIMEOUT.get(path.name, DEFAULT_CELL_TIMEOUT),
        kernel_name="python3",
        # Run from notebooks/ like Jupyter does, so relative paths behave as for a user.
        resources={"metadata": {"path": str(NOTEBOOKS_DIR)}},
    )
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on the first failing cell
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert all(cell.execution_count is not None for cell in code), "a code cell did not run"
    missing = [name for name in EXPECTED_OUTPUTS.get(path.name, []) if not (tmp_path / "out" / name).exists()]
    assert not missing, f"{path.name} did not write {missing} under GUIDER_NOTEBOOK_OUT"
    assert path.read_bytes() == committed  # executed in memory: the committed file stays stripped
