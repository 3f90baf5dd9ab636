"""The notebooks in notebooks/ run top to bottom and are stored clean, so they cannot rot.

Each notebook is executed in a fresh kernel with ``JAXCDPR_NOTEBOOK_SMALL=1`` (short motions,
few draws, few tuning steps) and with a temporary working directory, so nothing is written into
the repository. Needs the ``test`` extra (nbclient, nbformat, ipykernel); skipped without it.
"""

import json
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
CELL_TIMEOUT_S = 300  # a cell compiles a few programs on 2 CPU cores; ~30 s is typical


def test_notebooks_are_found():
    assert len(NOTEBOOKS) >= 4, f"expected the notebooks in {NOTEBOOK_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_is_stored_clean(path):
    """No outputs or execution counts; the first code cell picks float64 and reads SMALL."""
    nb = json.loads(path.read_text())
    code = [cell for cell in nb["cells"] if cell["cell_type"] == "code"]
    for i, cell in enumerate(code):
        assert cell.get("outputs") == [], f"{path.name}: code cell {i} has stored outputs"
        assert cell.get("execution_count") is None, f"{path.name}: code cell {i} has a count"
    first = "".join(code[0]["source"])
    assert 'jax.config.update("jax_enable_x64", True)' in first
    assert 'os.environ.get("JAXCDPR_NOTEBOOK_SMALL") == "1"' in first


#: Run by default; the others (the paper's study and tuning, which tests/test_paper.py and
#: tests/test_tuning.py exercise through the same calls, and "your robot", ~50 s, whose
#: calls tests/test_any_robot.py makes) with ``--slow``, for CI time.
DEFAULT_RUNS = ()  # every notebook with --slow (CI time); docs/*.md code blocks run by default


@pytest.mark.parametrize(
    "path",
    [p if p.stem in DEFAULT_RUNS else pytest.param(p, marks=pytest.mark.slow) for p in NOTEBOOKS],
    ids=lambda p: p.stem,
)
def test_notebook_runs(path, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("JAXCDPR_NOTEBOOK_SMALL", "1")
    before = sorted(p.name for p in NOTEBOOK_DIR.iterdir())

    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(tmp_path)}},  # the kernel's working directory
    )
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on failure

    assert sorted(p.name for p in NOTEBOOK_DIR.iterdir()) == before, "wrote into notebooks/"
