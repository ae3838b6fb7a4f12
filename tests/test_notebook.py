"""notebooks/quickstart.ipynb, notebooks/tuning.ipynb and notebooks/studies.ipynb: stored without
outputs, and run top to bottom (nbclient, Agg backend)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from conftest import fast_compile_env

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"
TUNING = NOTEBOOK.with_name("tuning.ipynb")


def _fast_compile(monkeypatch):
    """The kernel compiles with XLA's faster-compiling legacy emitters (conftest.fast_compile_env): the
    notebooks' checks are statistical margins, not bit-for-bit identities between programs."""
    monkeypatch.setenv("XLA_FLAGS", fast_compile_env()["XLA_FLAGS"])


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
    _fast_compile(monkeypatch)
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
    _fast_compile(monkeypatch)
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
    # (7.6e-8) is under 1% of either. Measured 1.911e-5 -> 1.289e-5 (0.67x) while the stratified
    # allocation interleaved its Horvitz-Thompson clusters with the others; the tuned weights then
    # mostly escaped that count noise. With the clusters laid out by weight (_allocation.allocation_order)
    # the defaults render 1.325e-5 and the tuned weights 1.222e-5 (0.92x; a ratio's standard error
    # is about 7%), as the model predicts a small gain. So: the tuned renders must beat the defaults
    # (this was 0.85x before the layout fix; the defaults' gain is why it is lowered).
    assert 0 < err["tuned"] < err["default"], err


STUDIES = NOTEBOOK.with_name("studies.ipynb")


@pytest.mark.slow
def test_studies_runs(monkeypatch):
    """notebooks/studies.ipynb: stored without outputs; run, its last cell's name=value figures must
    show what each study is about."""
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    _fast_compile(monkeypatch)
    nb = _read(STUDIES)
    _assert_no_outputs(nb)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(STUDIES.parent)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    got = {}
    for study in ("lr_study", "order_study", "clusters_study"):
        line = re.search(rf"^{study} (.*)$", text, re.M)
        assert line, f"no {study} line in the notebook's output:\n{text[-2000:]}"
        got[study] = {k: float(v) for k, v in re.findall(r"(\w+)=([0-9.eE+-]+)", line.group(1))}
    lr, order, cl = got["lr_study"], got["order_study"], got["clusters_study"]
    # Learning rate (one program over the grid): no fit diverges at the smallest lr, some do at the
    # largest (steps that big make noisy fits too), and the error rises there.
    assert lr["min_lr_diverged"] == 0 and lr["max_lr_diverged"] > 0.02, lr
    assert lr["max_lr_relmse"] > lr["best_relmse"] + 3 * lr["best_se"], lr
    # Orders at 32 spp, 4 samples per light: order 0 fits (3 samples), orders 1-3 (12, 30, 60) fit
    # nothing and so give order 0's estimate; only order 3 cannot fit even one cluster (the warning).
    assert order["fitted0"] > 0.5 and order["fitted1"] == order["fitted2"] == order["fitted3"] == 0, order
    assert abs(order["relmse3"] / order["relmse0"] - 1) < 1e-3, order
    assert order["warned3"] == 1 and order["warned0"] == 0, order
    # prepare(scene, spp=32): per light (8) at order 0, then floor(32 / (3 K)) clusters, at least 1.
    assert [order[f"budget{o}"] for o in range(4)] == [8, 2, 1, 1], order
    # Clusters x spp (order 1, 12 samples per fit): per light (8 clusters) the stratified allocation
    # gives each light exactly spp / 8 samples, so nothing is fitted up to 64 spp and everything at
    # 512; prepare(spp=32) makes 2 light-tree clusters, fitted from 32 spp on. Both converge.
    assert cl["need_clusters"] == 8 and cl["capped_clusters"] == 2, cl
    assert cl["need_fitted_32"] == cl["need_fitted_64"] == 0 and cl["need_fitted_512"] == 1, cl
    assert cl["capped_fitted_32"] > 0.5 and cl["capped_fitted_64"] > 0.95, cl
    for which in ("capped", "need"):
        assert 0 < cl[f"{which}_relmse_512"] < cl[f"{which}_relmse_16"] / 8, cl
