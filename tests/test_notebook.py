"""notebooks/quickstart.ipynb and notebooks/tuning.ipynb: stored without outputs, and run top to bottom
(nbclient, Agg backend)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"
TUNING = NOTEBOOK.with_name("tuning.ipynb")


def _read(path=NOTEBOOK):
    nbformat = pytest.importorskip("nbformat")
    return nbformat.read(path, as_version=4)


def _assert_no_outputs(nb):
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "the notebook has no code cells"
    for c in code:
        assert c.outputs == [] and c.execution_count is None, f"cell with outputs:\n{c.source[:200]}"


def test_quickstart_is_stored_without_outputs():
    _assert_no_outputs(_read())


def test_tuning_is_stored_without_outputs():
    _assert_no_outputs(_read(TUNING))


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


@pytest.mark.slow
def test_tuning_runs(monkeypatch):
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = _read(TUNING)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(TUNING.parent)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    num = r"([0-9.eE+-]+)"
    err = {m[0]: float(m[1]) for m in re.findall(rf"(default|tuned) MCV\s+relMSE {num}", text)}
    model = re.search(rf"model held_out default {num}\s+tuned {num}\s+Neyman limit {num}", text)
    assert set(err) == {"default", "tuned"} and model, text
    default, tuned, neyman = map(float, model.groups())
    # The model on held-out keys (fixed keys; measured 1.206e-5 -> 1.199e-5, limit 1.011e-5): the
    # tuned weights must lower it (the model sees a small gain; the renders below a larger one), no
    # weighting beats the limit, and the tuned objective lies within 1.5x of it (1.19x).
    assert neyman <= tuned < default and tuned < 1.5 * neyman, (default, tuned, neyman)
    # Renders at 64 spp, mean relMSE over 8 fresh keys against a 4096-spp reference whose floor
    # (7.6e-8) is under 1% of either: measured 1.911e-5 -> 1.289e-5 (0.67x), each mean with a
    # standard error of about 5%, so a ratio's about 7%: requiring 0.85x is 2.5 of those from the
    # measured ratio, and the defaults' error is what tuning must beat.
    assert 0 < err["tuned"] < 0.85 * err["default"], err
