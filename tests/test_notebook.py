"""notebooks/quickstart.ipynb: stored without outputs, and runs top to bottom (nbclient, Agg backend)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def _read():
    nbformat = pytest.importorskip("nbformat")
    return nbformat.read(NOTEBOOK, as_version=4)


def test_quickstart_is_stored_without_outputs():
    nb = _read()
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "the notebook has no code cells"
    for c in code:
        assert c.outputs == [] and c.execution_count is None, f"cell with outputs:\n{c.source[:200]}"


@pytest.mark.slow
def test_quickstart_runs(monkeypatch):
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("MPLBACKEND", "Agg")  # the kernel inherits it: no windows, no inline backend
    nb = _read()
    # Raises CellExecutionError, with the failing cell and its traceback, if any cell fails.
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOK.parent)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    err = {m[0]: float(m[1]) for m in re.findall(r"MC (\w+)\s+relMSE ([0-9.eE+-]+)", text)}
    assert set(err) == {"uniform", "tree"}, text
    # Fixed keys; measured 0.138 vs 0.061 (a 1024-spp reference; over 8 keys against 4096 spp the
    # means were 0.141 vs 0.049), so the light tree must win by a wide margin.
    assert 0 < err["tree"] < 0.5 * err["uniform"], err
