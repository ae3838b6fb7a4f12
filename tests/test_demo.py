"""`jaxmcv demo`: a tiny equal-time run through the CLI, its table and files, the reference cache."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import fast_compile_env
from jaxmcv import io
from jaxmcv.cli import main
from jaxmcv.demo import DEFAULT_PASS_SPP, ESTIMATORS, format_table, reference_path, run_demo
from jaxmcv.errors import RenderError
from jaxmcv.metrics import EPSILON

LABELS = ["MC uniform", "MC power", "MC tree", "MC tree stratified", "RMC O1 (tree)", "RMC O3 (tree)", "MCV",
          "MCV stratified"]
# 8x8 pixels, 0.2 s per estimator, a 256-spp reference. --no-compile-cache: JAX's persistent cache
# is process-wide, and the test process must not keep writing into a temporary folder.
TINY = ["--seconds", "0.2", "--resolution", "8x8", "--reference-spp", "256", "--no-compile-cache", "--quiet"]
# label, spp, seconds, relMSE, worst px, worst 0.1%, trimmed, efficiency, speed-up
ROW = re.compile(r"^(.+?)\s+(\d+)\s+([0-9.]+)\s+([0-9.eE+-]+)\s+([0-9.]+%|-)\s+([0-9.]+%|-)\s+([0-9.eE+-]+|-)\s+"
                 r"([0-9.eE+-]+)\s+([0-9.]+)x$")


def _python(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a subprocess with XLA's faster-compiling legacy emitters
    (conftest.fast_compile_env): the demo compiles nine programs, and these tests check its table,
    files and their consistency, not bit-for-bit identities between programs."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=fast_compile_env(JAX_PLATFORMS="cpu"), timeout=900)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """`jaxmcv demo` (cli.main, as before in process) in a subprocess (`_python`): exit code, stdout."""
    out = tmp_path_factory.mktemp("demo")
    proc = _python(f"import sys; from jaxmcv.cli import main; sys.exit(main({['demo', '--out', str(out), *TINY]!r}))")
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return proc.returncode, proc.stdout, out


@pytest.mark.slow
def test_demo_prints_one_row_per_estimator(demo_run):
    code, text, _ = demo_run
    assert code == 0, text
    rows = [m.groups() for m in (ROW.match(line) for line in text.splitlines()) if m]
    assert [r[0].strip() for r in rows] == LABELS, text
    for label, spp, seconds, relmse, worst, worst01, trimmed, eff, speedup in rows:
        spp, seconds, relmse, eff = int(spp), float(seconds), float(relmse), float(eff)
        assert 100 / 64 - 0.05 <= float(worst.rstrip("%")) <= 100 and worst01 == worst  # 64 pixels: k = 1
        assert 0 < float(trimmed) <= relmse * 64 / 63 * 1.001, (label, trimmed, relmse)
        assert spp >= DEFAULT_PASS_SPP and spp % DEFAULT_PASS_SPP == 0, (label, spp)  # whole passes, >= 1
        # the budget is met to within half a mean pass (render_passes stops once time + half a mean pass is
        # over it); a pass takes about seconds / passes; 0.01: the printed rounding
        half_pass = 0.5 * seconds / (spp // DEFAULT_PASS_SPP)
        assert 0.2 - half_pass - 0.01 <= seconds < 10, (label, seconds)
        assert 0 < relmse < 10 and eff > 0, (label, relmse, eff)
        # the printed figures are rounded: seconds to 0.01 s (0.005 / seconds relative: 3.2% when the
        # budget stopped half a pass early, at 0.155 s), relMSE and efficiency to 4 digits (5e-4 each);
        # results.json is checked exactly below
        assert eff == pytest.approx(1 / (relmse * seconds), rel=0.005 / seconds + 1e-3)
    assert float(rows[0][8]) == 1.0
    assert "worst px, worst 0.1%: the shares of relMSE held by the worst pixel and the worst 1 (1.6%) of the 64" in text
    assert "reference: MC tree, 256 spp, rendered" in text


@pytest.mark.slow
def test_demo_writes_images_and_results(demo_run):
    code, _, out = demo_run
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert [r["name"] for r in results["rows"]] == list(ESTIMATORS)
    assert results["resolution"] == [8, 8] and results["seconds_per_estimator"] == 0.2
    ref = io.read_exr(results["reference"]["path"])
    assert ref.shape == (8, 8, 3) and np.all(np.isfinite(ref)) and ref.mean() > 0
    assert 0 < results["reference"]["noise_floor"] < 1
    for r in results["rows"]:
        img = io.read_exr(out / f"{r['name']}.exr")
        assert img.shape == (8, 8, 3) and np.all(np.isfinite(img))
        assert (out / f"{r['name']}.png").stat().st_size > 0
        assert r["relmse"] > 0 and r["compile_seconds"] >= 0
        # within half a mean pass of the budget, the rule render_passes stops by (1e-9: rounding)
        assert r["seconds"] >= 0.2 - 0.5 * r["seconds"] / r["passes"] - 1e-9
        assert r["efficiency"] == pytest.approx(1 / (r["relmse"] * r["seconds"]), rel=1e-5)
        # the outlier figures, recomputed from the written EXRs: e_p per pixel, k = ceil(64 / 1000) = 1
        e = np.sort(np.mean((img.astype(np.float64) - ref) ** 2 / (ref.astype(np.float64) ** 2 + EPSILON), -1).ravel())
        assert r["relmse"] == pytest.approx(e.mean(), rel=1e-5) and r["worst_count"] == 1
        assert r["worst_pixel_share"] == pytest.approx(e[-1] / e.sum(), rel=1e-5)
        assert r["worst_share"] == pytest.approx(e[-1] / e.sum(), rel=1e-5)
        assert r["trimmed_relmse"] == pytest.approx(e[:-1].mean(), rel=1e-5)
    assert (out / "reference.png").is_file()
    assert not list(out.rglob("*.partial.npz")), "the reference checkpoint is left behind"
    assert not (out / "cache" / "xla").exists()


@pytest.mark.slow
def test_demo_reuses_the_cached_reference(demo_run):
    _, _, out = demo_run
    exr = reference_path(out, "cornell-box:lights=1494", (8, 8), 256, 0)
    before = exr.stat().st_mtime_ns
    # run_demo in a subprocess too (`_python`; it compiles its two programs again): its rows as JSON
    proc = _python("import json; from jaxmcv.demo import run_demo; "
                   f"rows = run_demo({str(out)!r}, 0.2, (8, 8), progress=False, estimators=['mc-tree', 'rmc-o1'], "
                   "reference_spp=256); print(); print(json.dumps([{k: r[k] for k in ('name', 'speedup')} for r in rows]))")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads(proc.stdout.strip().splitlines()[-1])
    assert exr.stat().st_mtime_ns == before
    assert "reused" in proc.stdout
    assert [r["name"] for r in rows] == ["mc-tree", "rmc-o1"] and rows[0]["speedup"] == 1.0
    assert json.loads((out / "results.json").read_text())["reference"]["reused"] is True


def test_format_table_columns():
    rows = [{"label": "MC uniform", "spp": 128, "seconds": 2.0, "relmse": 0.5, "efficiency": 1.0,
             "worst_pixel_share": 0.5, "worst_share": 0.625, "trimmed_relmse": 0.01},
            {"label": "MC tree", "spp": 64, "seconds": 2.5, "relmse": 0.1, "efficiency": 4.0}]
    lines = format_table(rows).splitlines()
    assert lines[0].split() == ["estimator", "spp", "seconds", "relMSE", "worst", "px", "worst", "0.1%", "trimmed",
                                "efficiency", "speed-up"]
    assert ROW.match(lines[2]).groups()[4:7] == ("50.0%", "62.5%", "1.000e-02")
    assert ROW.match(lines[3]).groups()[4:] == ("-", "-", "-", "4.000e+00", "4.00")  # a row without them


@pytest.mark.parametrize("kwargs, message", [
    ({"seconds_per_estimator": 0}, "positive number of seconds"),
    ({"estimators": ["mcv-o9"]}, "unknown estimator"),
    ({"reference_spp": 0}, "positive integer"),
    ({"resolution": (0, 8)}, "resolution must be positive"),
])
def test_bad_arguments_fail_before_rendering(tmp_path, kwargs, message):
    with pytest.raises(RenderError, match=message):
        run_demo(tmp_path / "d", **{"resolution": (4, 4), "progress": False, **kwargs})
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("argv", [["demo", "--seconds", "0"], ["demo", "--resolution", "0x8"]])
def test_cli_rejects_bad_values(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and "Traceback" not in capsys.readouterr().err
