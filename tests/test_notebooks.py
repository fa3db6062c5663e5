"""The notebooks run top to bottom without error, and match their source.

Each notebook is a jupytext pair (notebooks/jupytext.toml): `NN_name.py` in percent
format is the source, `NN_name.ipynb` is generated from it (`jupytext --sync`) and
committed without outputs; a pair out of sync fails here. Each .ipynb is executed in
a fresh kernel running *this* interpreter
(`sys.executable`), whatever kernels Jupyter has installed: a kernelspec pointing at
it is written to a temporary JUPYTER_PATH. The notebooks assert the claims they make
(against SVD, PCA, eigenvector and finite-difference oracles), so an error in any
cell fails the test. Deselect these with `-k "not notebook"`.
"""

import json
import pathlib
import sys
import time

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
jupytext = pytest.importorskip("jupytext")

NOTEBOOK_DIR = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))
KERNEL_NAME = "manifold-jax-tests"

# A hang guard for a whole notebook (kernel start included), not a benchmark: each
# notebook takes seconds on 2 CPU cores, and a slow CI machine must not turn that
# into a failure.
NOTEBOOK_TIMEOUT_S = 300

# The notebooks that must draw at least one matplotlib figure.
PLOTTING = {
    "01_quickstart",
    "02_paper_example",
    "03_euler_vs_charts",
    "04_related_manifolds",
    "05_batch_and_differentiate",
    "06_pose_graph",
}


@pytest.fixture
def this_interpreter_kernel(tmp_path, monkeypatch):
    """A kernelspec that runs ipykernel in this interpreter, found first on JUPYTER_PATH."""
    pytest.importorskip("ipykernel")
    spec_dir = tmp_path / "kernels" / KERNEL_NAME
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "manifold_jax tests",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    return KERNEL_NAME


def test_there_are_six_notebooks():
    assert [p.stem[:2] for p in NOTEBOOKS] == ["01", "02", "03", "04", "05", "06"]
    sources = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.py"))
    assert [p.stem for p in sources] == [p.stem for p in NOTEBOOKS], "every notebook is a .py/.ipynb pair"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_matches_its_source(path):
    """The committed .ipynb has the cells of its .py source, and no outputs."""
    committed = nbformat.read(path, as_version=4)
    source = jupytext.read(path.with_suffix(".py"), fmt="py:percent")
    assert [(c.cell_type, c.source) for c in committed.cells] == [(c.cell_type, c.source) for c in source.cells], (
        f"{path.name} is out of sync with {path.stem}.py: run `jupytext --sync notebooks/{path.stem}.py`."
    )
    for cell in committed.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{path.name} is committed with outputs."


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, this_interpreter_kernel):
    notebook = nbformat.read(path, as_version=4)
    deadline = time.monotonic() + NOTEBOOK_TIMEOUT_S
    client = nbclient.NotebookClient(
        notebook,
        kernel_name=this_interpreter_kernel,
        # The budget is for the whole notebook: each cell may use what is left of it.
        timeout_func=lambda cell: max(1, int(deadline - time.monotonic())),
        resources={"metadata": {"path": str(NOTEBOOK_DIR)}},
    )
    start = time.monotonic()
    client.execute()  # raises CellExecutionError on the first failing cell
    elapsed = time.monotonic() - start
    print(f"{path.name}: {elapsed:.1f} s")
    if path.stem in PLOTTING:
        images = [
            output
            for cell in notebook.cells
            if cell.cell_type == "code"
            for output in cell.outputs
            if "image/png" in output.get("data", {})
        ]
        assert images, f"{path.name} drew no figure."
