"""`jaxmcv compare`: specs, the API's numbers against a separate computation from the files it
wrote, the command end to end, its argument errors, and the HTML viewer in headless Chromium."""

from __future__ import annotations

import contextlib
import csv
import html
import io as io_text
import json
import math
import re
import shutil
import statistics
import subprocess

import numpy as np
import pytest

from jaxmcv import MC, MCV, RMC, io
from jaxmcv.cli import main
from jaxmcv.compare import (OUTLIER_COLUMNS, Reference, check_out_dir, compare, log_error_maps, parse_budgets,
                            parse_spec, parse_specs, relative_error_map, render_reference, summarize, write)
from jaxmcv.errors import RenderError
from jaxmcv.metrics import EPSILON, outliers
from jaxmcv.progressive import RenderReport

SCENE = "cornell-box:lights=32"
# MC tree shares its compiled programs with the reference (the same estimator and pass size)
SPECS = ["mc:tree", "mcv:stratified"]
# 8x8 pixels, two budgets, two repetitions, a 64-spp reference (two halves of 32). --no-compile-cache:
# JAX's persistent cache is process-wide, and the test process must not keep writing into a temporary folder.
TINY = ["--resolution", "8x8", "--budgets", "0.05,0.1", "--reps", "2", "--reference-spp", "64",
        "--no-compile-cache", "--quiet"]
# budget, label, spp, seconds, relMSE mean ± s.e., median, worst px (median share), trimmed (median), - floor, ratio
ROW = re.compile(r"^\s*([0-9.]+)s (\S+)\s+(\d+)\s+([0-9.]+)\s+([0-9.e+-]+) ± ([0-9.e+-]+)\s+([0-9.e+-]+)\s+"
                 r"([0-9.]+%|-)\s+([0-9.e+-]+|-)\s+(\S+)\s+(\S+)")


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def usage_error(capsys, *argv) -> str:
    with pytest.raises(SystemExit) as e:
        main(list(argv))
    assert e.value.code == 2
    return capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# specs and arguments (no rendering)


def test_spec_grammar_shorthands_and_labels():
    s = parse_spec("mc:tree,stratified")
    assert s.label == "mc:tree,stratified" and s.kind == "mc"
    assert s.options == {"light_sampler": "tree", "sampler": "stratified"}
    assert (s.estimator.light_sampler, s.estimator.sampler, s.estimator.mis) == ("tree", "stratified", "auto")
    long = parse_spec("mc:light_sampler=tree,sampler=stratified").estimator
    assert long == s.estimator   # (not their reprs: a repr leaves out a field holding its default object)
    m = parse_spec("fast=mcv:sampler=stratified,order=2,cross_fit,no_emission_cv,max_cut=8")
    assert m.label == "fast" and isinstance(m.estimator, MCV)
    e = m.estimator
    assert (e.sampler, e.order, e.cross_fit, e.emission_cv, e.max_cut) == ("stratified", 2, True, False, 8)
    r = parse_spec("rmc:order=3,tree").estimator
    assert isinstance(r, RMC) and r.order == 3 and r.light_sampler == "tree"
    assert parse_spec("mc").estimator.light_sampler == "power"  # the CLI's default, as `jaxmcv render`
    assert parse_spec("mcv:order=auto").namespace.order == "auto"  # resolved by a pilot once the scene is loaded


@pytest.mark.parametrize("spec, message", [
    ("xx:tree", "unknown estimator kind 'xx'; expected [LABEL=]KIND[:OPTIONS] with KIND one of mc, rmc, mcv"),
    ("mc:foo=1", "mc takes no option 'foo'; accepted keys: light_sampler, sampler, mis"),
    ("mcv:tree", "mcv takes no option 'light_sampler' (the shorthand 'tree'); accepted keys: order,"),
    ("mc:bogus", "'bogus' is neither key=value nor a shorthand"),
    ("mc:light_sampler=bogus", "light_sampler: invalid choice: 'bogus'"),
    ("mcv:order=9", "order: expected an integer 0..6 or 'auto', got '9'"),
    ("mcv:lr=-1", "lr: expected a positive float"),
    ("mc:tree,uniform", "light_sampler is given twice"),
    ("mcv:cross_fit=maybe", "cross_fit='maybe'; expected true or false"),
    ("mcv:alpha=optimal", "mcv takes a numeric --alpha"),
    ("rmc:solver=sgd,passes=3", "cannot render to a time budget in passes"),
    ("rmc:lr=0.5", "--lr: applies to --solver sgd only; this rmc uses --solver ls"),
    ("mcv:solver=ls,sgd_init=zero", "--sgd-init: applies to --solver sgd only; this mcv uses --solver ls"),
    ("=mc", "empty label"),
])
def test_bad_specs_name_the_argument_and_what_is_accepted(capsys, spec, message):
    with pytest.raises(RenderError, match=re.escape(message)):
        parse_spec(spec)
    err = usage_error(capsys, "compare", SCENE, "--estimators", spec)
    assert "argument --estimators" in err and message in err and "Traceback" not in err


@pytest.mark.parametrize("budgets, bad", [("0.5,0", "'0'"), ("1,-2", "'-2'"), ("1,inf", "'inf'"), ("nan", "'nan'"),
                                          ("1,,2", "''"), ("fast", "'fast'")])
def test_bad_budgets_are_usage_errors_naming_budgets(capsys, budgets, bad):
    err = usage_error(capsys, "compare", SCENE, "--estimators", "mc", "--budgets", budgets)
    assert "argument --budgets" in err and f"got {bad}" in err
    assert parse_budgets("0.5,1,2") == [0.5, 1.0, 2.0]


def test_other_argument_errors(capsys, tmp_path):
    assert "argument --reps: expected a positive int, got '0'" in usage_error(
        capsys, "compare", SCENE, "--estimators", "mc", "--reps", "0")
    assert "argument --reference-spp: expected an even integer" in usage_error(
        capsys, "compare", SCENE, "--estimators", "mc", "--reference-spp", "63")
    code, out, err = run(capsys, "compare", SCENE, "--estimators", "mc", "mc:tree", "--baseline", "mc:uniform",
                         "--out", str(tmp_path / "o"))
    assert code == 2 and "--baseline 'mc:uniform': not one of the labels of --estimators: 'mc', 'mc:tree'" in err
    assert not (tmp_path / "o").exists() and not out  # refused before anything is written or rendered
    taken = tmp_path / "taken"
    taken.write_text("")
    code, _, err = run(capsys, "compare", SCENE, "--estimators", "mc", "--out", str(taken))
    assert code == 2 and f"--out {taken}: exists and is not a folder" in err and "Traceback" not in err
    code, _, err = run(capsys, "compare", SCENE, "--estimators", "mc", "mc", "--out", str(tmp_path / "o"))
    assert code == 2 and "--estimators: the label 'mc' is used twice" in err
    with pytest.raises(RenderError, match="label 'a' is used twice"):
        parse_specs(["a=mc", "a=mcv"])
    with pytest.raises(RenderError, match=f"out_dir {taken}: exists and is not a folder"):
        check_out_dir(taken, "out_dir")


@pytest.mark.parametrize("kwargs, message", [
    ({"budgets": [0.1, 0]}, "budgets must be positive, finite numbers of seconds, got 0"),
    ({"budgets": [math.inf]}, "budgets must be positive, finite numbers of seconds, got inf"),
    ({"budgets": [math.nan]}, "budgets must be positive, finite numbers of seconds, got nan"),
    ({"budgets": []}, "budgets must name at least one"),
    ({"reps": 0}, "reps must be an integer >= 1, got 0"),
    ({"reps": 1.5}, "reps must be an integer >= 1, got 1.5"),
    ({"baseline": "zz"}, "baseline 'zz' is not one of the estimators' labels: 'a'"),
    ({"reference": 63}, "reference spp must be even"),
    ({"pass_spp": 0}, "pass_spp must be an integer >= 1"),
    ({"seed": -1}, "seed must be an integer 0 .. 2^32 - 1"),
])
def test_api_arguments_are_checked_before_anything_is_loaded(kwargs, message):
    with pytest.raises(RenderError, match=re.escape(message)):
        compare("no-such-scene", {"a": MC(sampler="independent")}, **kwargs)
    with pytest.raises(RenderError, match="must be a jaxmcv estimator"):
        compare("no-such-scene", {"a": "mc"})
    with pytest.raises(RenderError, match="non-empty dict"):
        compare("no-such-scene", {})


def test_summarize_floor_and_ratios():
    rows = [{"label": lab, "budget": 1.0, "rep": r, "seconds": s, "spp": 32, "relmse": e}
            for lab, r, s, e in [("a", 0, 1.0, 0.30), ("a", 1, 1.0, 0.50), ("b", 0, 2.0, 0.11), ("b", 1, 2.0, 0.13)]]
    a, b = summarize(rows, floor=0.02, baseline="a")
    assert a["relmse_mean"] == pytest.approx(0.4) and a["relmse_se"] == pytest.approx(0.1)
    assert a["relmse_minus_floor"] == pytest.approx(0.38) and a["efficiency_ratio"] == 1.0
    assert b["efficiency_ratio"] == pytest.approx(0.38 * 1.0 / (0.10 * 2.0))
    assert b["efficiency_ratio_raw"] == pytest.approx(0.4 / (0.12 * 2.0))
    rel = math.hypot(0.01 / 0.10, 0.1 / 0.38)
    assert b["efficiency_ratio_se"] == pytest.approx(b["efficiency_ratio"] * rel)
    (c,) = [s for s in summarize(rows, floor=0.07, baseline="a") if s["label"] == "b"]
    assert math.isnan(c["relmse_minus_floor"]) and math.isnan(c["efficiency_ratio"])  # within twice the floor
    assert math.isnan(a["worst_pixel_share_median"]) and math.isnan(a["trimmed_relmse_mean"])  # rows without them
    for r, (share, trim) in zip(rows, [(0.9, 0.01), (0.1, 0.03), (0.5, 0.02), (0.5, 0.04)]):
        r.update(worst_pixel_share=share, worst_share=share, trimmed_relmse=trim)
    rows.append({**rows[0], "rep": 2, "worst_pixel_share": 0.2, "worst_share": 0.3, "trimmed_relmse": 0.05})
    a, b = summarize(rows, floor=0.02, baseline="a")
    assert a["reps"] == 3 and a["worst_pixel_share_median"] == pytest.approx(0.2)  # of 0.9, 0.1, 0.2
    assert a["worst_pixel_share_mean"] == pytest.approx(0.4) and a["worst_share_median"] == pytest.approx(0.3)
    assert a["trimmed_relmse_median"] == pytest.approx(0.03) and a["trimmed_relmse_se"] == pytest.approx(0.02 / 3**0.5)
    assert b["worst_pixel_share_median"] == 0.5 and b["trimmed_relmse_median"] == pytest.approx(0.03)


# --------------------------------------------------------------------------------------------
# the command end to end, and its numbers recomputed from the files


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "out"
    buf = io_text.StringIO()  # capsys is function-scoped, so the module fixture redirects stdout itself
    with contextlib.redirect_stdout(buf):
        code = main(["compare", SCENE, "--estimators", *SPECS, *TINY, "--out", str(out)])
    return code, buf.getvalue(), out


@pytest.mark.slow
def test_cli_prints_the_table_and_writes_the_folder(cli_run):
    code, text, out = cli_run
    assert code == 0, text
    rows = [m.groups() for m in map(ROW.match, text.splitlines()) if m]
    assert [(float(r[0]), r[1]) for r in rows] == [(b, s) for b in (0.05, 0.1) for s in SPECS], text
    assert all(r[10] == "1x" for r in rows if r[1] == SPECS[0])  # the baseline against itself
    assert "worst px" in text and "trimmed" in text
    data = json.loads((out / "results.json").read_text())
    summ = {(s["budget"], s["label"]): s for s in data["summary"]}
    for r in rows:  # the printed worst-pixel share and trimmed relMSE are the summary's medians
        s = summ[(float(r[0]), r[1])]
        assert float(r[7].rstrip("%")) == pytest.approx(100 * s["worst_pixel_share_median"], abs=0.051)
        assert float(r[8]) == pytest.approx(s["trimmed_relmse_median"], rel=1e-3)
    assert "reference: MC tree, 64 spp in two halves, rendered" in text
    data = io.check_outputs(out / "results.json")  # every file it names, by SHA-256
    for name in ("results.csv", "summary.csv", "convergence.png", "efficiency.png", "index.html",
                 "images/reference.exr", "images/reference.png", "images/mc_tree.exr",
                 "images/mc_tree.png", "images/mc_tree.relerr.png", "images/mc_tree.logerr.png",
                 "images/mcv_stratified.exr", "images/mcv_stratified.relerr.png", "images/mcv_stratified.logerr.png",
                 "images/mcv_stratified.cvs.png"):
        assert name in data["files"], name
    assert "images/mc_tree.cvs.png" not in data["files"]  # MC has no CVs
    assert data["baseline"] == SPECS[0] and data["budgets"] == [0.05, 0.1] and data["reps"] == 2
    assert len(data["rows"]) == 2 * 2 * 2 and len(data["summary"]) == 2 * 2
    for r in data["rows"]:
        assert r["spp"] >= 32 and r["spp"] % 32 == 0  # whole passes of --pass-spp, at least one
        assert r["seconds"] >= r["budget"] - 0.5 * r["seconds"] / r["passes"] - 1e-9  # render_passes' stopping rule
    for name in ("convergence.png", "efficiency.png", "images/mcv_stratified.cvs.png",
                 "images/mcv_stratified.logerr.png"):
        import matplotlib.image

        img = matplotlib.image.imread(out / name)
        assert img.ndim == 3 and img.shape[0] > 0 and np.ptp(img) > 0, name
    assert not list(out.rglob("*.partial.npz")) and not list(out.rglob("*.jaxmcv-tmp.*"))
    assert not (out / "cache" / "xla").exists()


@pytest.mark.slow
def test_numbers_agree_with_a_computation_from_the_written_exrs(cli_run):
    _, _, out = cli_run
    data = json.loads((out / "results.json").read_text())
    layers = io.read_exr_layers(out / "images" / "reference.exr")
    ref, a, b = (layers[k].astype(np.float64) for k in ("RGB", "half_a", "half_b"))
    np.testing.assert_allclose(ref, (a + b) / 2, rtol=1e-6, atol=1e-7)
    floor = np.mean((a - b) ** 2 / (ref**2 + EPSILON)) / 4
    assert data["reference"]["noise_floor"] == pytest.approx(floor, rel=1e-5)
    assert data["reference"]["noise_floor_variance"] > 0
    # the cached halves are the reference's layers
    for half, path in zip((a, b), data["reference"]["halves"]):
        np.testing.assert_array_equal(io.read_exr(path), half.astype(np.float32))
    top = max(data["budgets"])
    for label, entry in data["images"].items():
        lay = io.read_exr_layers(out / entry["exr"])
        img = lay["RGB"].astype(np.float64)
        relmse = np.mean((img - ref) ** 2 / (ref**2 + EPSILON))
        (row,) = [r for r in data["rows"] if r["label"] == label and r["budget"] == top and r["rep"] == 0]
        assert row["relmse"] == pytest.approx(relmse, rel=1e-4) and entry["relmse"] == row["relmse"]
        # the outlier figures, by hand: e_p per pixel, the k = ceil(N / 1000) = 1 worst of 64 pixels
        e = np.sort(np.mean((img - ref) ** 2 / (ref**2 + EPSILON), -1).ravel())
        assert row["worst_pixel_share"] == pytest.approx(e[-1] / e.sum(), rel=1e-4)
        assert row["worst_share"] == pytest.approx(e[-1] / e.sum(), rel=1e-4)  # 0.1% of 64 pixels: one
        assert row["trimmed_relmse"] == pytest.approx(e[:-1].mean(), rel=1e-4)
        assert entry["outliers"]["worst_count"] == 1
        assert {k: entry["outliers"][k] for k in OUTLIER_COLUMNS} == {k: row[k] for k in OUTLIER_COLUMNS}
        full = np.mean((img - ref) ** 2 / (ref**2 + EPSILON), -1)
        (wy, wx) = np.unravel_index(np.argmax(full), full.shape)
        worst = entry["worst_pixels"]
        assert len(worst) == 5 and (worst[0]["x"], worst[0]["y"]) == (wx, wy)
        assert worst[0]["share"] == pytest.approx(row["worst_pixel_share"], rel=1e-6)
        assert [w["error"] for w in worst] == sorted((w["error"] for w in worst), reverse=True)
        np.testing.assert_allclose(lay["relerr"] ** 2, np.mean((img - ref) ** 2 / (ref**2 + EPSILON), -1),
                                   rtol=1e-4, atol=1e-7)
        assert entry["spp"] == row["spp"] and (lay["variance"] >= 0).all()
        if label.startswith("mcv"):
            n = lay["stats.num_clusters"]
            assert entry["cvs"]["mean"] == pytest.approx(float(n.mean())) and entry["cvs"]["max"] == float(n.max())
            assert data["colour_scales"]["cvs"]["vmax"] >= n.max()
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(data["rows"])
    with open(out / "summary.csv") as f:
        header = next(csv.reader(f))
    assert {f"{k}_{m}" for k in OUTLIER_COLUMNS for m in ("mean", "se", "median")} <= set(header)
    for c, r in zip(rows, data["rows"]):
        assert c["label"] == r["label"] and float(c["relmse"]) == pytest.approx(r["relmse"], rel=1e-12)
        assert r["relmse_minus_floor"] == pytest.approx(r["relmse"] - floor, rel=1e-4, abs=1e-9)
        assert r["efficiency"] == pytest.approx(1 / (r["relmse"] * r["seconds"]))
        for k in OUTLIER_COLUMNS:
            assert float(c[k]) == pytest.approx(r[k], rel=1e-12)
        # bounds that hold for any 64-pixel image: the worst pixel holds at least the mean share 1/64 (1e-9:
        # float rounding of the quotient), and removing it leaves a mean of 63 pixels <= 64/63 of the total's
        assert 1 / 64 - 1e-9 <= r["worst_pixel_share"] <= 1 and r["trimmed_relmse"] <= r["relmse"] * 64 / 63
    base = data["baseline"]
    summ = {(s["label"], s["budget"]): s for s in data["summary"]}
    for (label, budget), s in summ.items():
        group = [r for r in data["rows"] if r["label"] == label and r["budget"] == budget]
        err = [r["relmse"] for r in group]
        assert s["reps"] == len(group) == 2
        assert s["relmse_mean"] == pytest.approx(statistics.fmean(err))
        assert s["relmse_median"] == pytest.approx(statistics.median(err))
        assert s["relmse_se"] == pytest.approx(statistics.stdev(err) / math.sqrt(len(err)))
        assert s["seconds"] == pytest.approx(statistics.fmean(r["seconds"] for r in group))
        for k in OUTLIER_COLUMNS:
            v = [r[k] for r in group]
            assert s[f"{k}_median"] == pytest.approx(statistics.median(v))
            assert s[f"{k}_mean"] == pytest.approx(statistics.fmean(v))
            assert s[f"{k}_se"] == pytest.approx(statistics.stdev(v) / math.sqrt(len(v)))
        sb = summ[(base, budget)]
        x, xb = s["relmse_mean"] - floor, sb["relmse_mean"] - floor
        if s["relmse_mean"] > 2 * floor and sb["relmse_mean"] > 2 * floor:
            assert s["efficiency_ratio"] == pytest.approx(xb * sb["seconds"] / (x * s["seconds"]), rel=1e-4)
        else:
            assert s["efficiency_ratio"] is None  # NaN in JSON: within twice the floor
        if label == base:
            assert s["efficiency_ratio"] in (1.0, None)


@pytest.mark.slow
def test_the_reference_is_cached(cli_run):
    import jaxmcv

    _, _, out = cli_run
    scene = jaxmcv.load_scene(SCENE, resolution=(8, 8))
    ref = render_reference(scene, spp=64, seed=0, cache_dir=out, progress=False)  # no render: from the cache
    data = json.loads((out / "results.json").read_text())
    assert ref.reused and list(ref.paths) == data["reference"]["halves"]
    assert ref.noise_floor == pytest.approx(data["reference"]["noise_floor"], rel=1e-6)


@pytest.mark.slow
def test_api_on_a_tiny_scene(cli_run, tmp_path):
    import jaxmcv

    _, _, out = cli_run
    layers = io.read_exr_layers(out / "images" / "reference.exr")
    ref = Reference.from_halves(layers["half_a"], layers["half_b"], spp=64)
    scene = jaxmcv.load_scene(SCENE, resolution=(8, 8))
    result = compare(scene, {"uniform": MC(light_sampler="uniform", sampler="independent"), "tree": MC(light_sampler="tree", sampler="independent")},
                     budgets=[0.1, 0.05], reps=2, seed=3, reference=ref, baseline="tree", progress=False)
    assert result.budgets == [0.05, 0.1] and result.baseline == "tree" and result.labels == ["uniform", "tree"]
    assert [(r["label"], r["budget"], r["rep"]) for r in result.rows] == [
        (lab, b, r) for lab in ("uniform", "tree") for b in (0.05, 0.1) for r in range(2)]
    assert {k for r in result.rows for k in r} == {"label", "budget", "rep", "seconds", "spp", "passes", "relmse",
                                                   "relmse_minus_floor", "efficiency", *OUTLIER_COLUMNS}
    assert len(result.summary) == 4 and set(result.images) == {"uniform", "tree"}
    assert all(result.compile_seconds[k] > 0 for k in result.labels)
    for label, rep in result.images.items():  # repetition 0 at the largest budget
        (row,) = [r for r in result.rows if r["label"] == label and r["budget"] == 0.1 and r["rep"] == 0]
        assert rep.spp == row["spp"] and rep.rgb.shape == (8, 8, 3)
        assert row["relmse"] == pytest.approx(float(np.mean((rep.rgb - ref.rgb) ** 2 / (ref.rgb**2 + EPSILON))),
                                              rel=1e-4)
        assert {k: row[k] for k in OUTLIER_COLUMNS} == {k: getattr(outliers(rep.rgb, ref.rgb), k)
                                                        for k in OUTLIER_COLUMNS}
    tree = [s for s in result.summary if s["label"] == "tree"]
    assert all(s["efficiency_ratio"] in (1.0,) or math.isnan(s["efficiency_ratio"]) for s in tree)
    table = result.table()
    assert len(table.splitlines()) == 2 + 4 + 1 and "uniform" in table  # head, rule, 4 rows, a blank between budgets
    data = write(result, tmp_path / "api")
    assert data["reference"]["halves"] == [] and data["summary"][0]["label"] == "uniform"
    io.check_outputs(tmp_path / "api" / "results.json")
    again = io.read_exr(tmp_path / "api" / "images" / "uniform.exr")
    np.testing.assert_array_equal(again, result.images["uniform"].rgb)


# --------------------------------------------------------------------------------------------
# the viewer in headless Chromium

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="headless Chromium not found (Debian: apt-get install chromium; .ci/run installs it)")
WINDOW = (1200, 900)


def chromium(url: str, *args: str) -> subprocess.CompletedProcess:
    # --no-sandbox: Chromium refuses to run as root with its sandbox (CI runs as root)
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--mute-audio",
           "--force-device-scale-factor=1", "--force-color-profile=srgb", f"--window-size={WINDOW[0]},{WINDOW[1]}",
           "--virtual-time-budget=5000", "--enable-logging=stderr", "--v=0", *args, url]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr[-2000:]
    console = [line for line in p.stderr.splitlines() if ":CONSOLE" in line or "Uncaught" in line]
    assert not console, "\n".join(console)  # the viewer logs nothing: any console line is an error
    return p


def selftest(index, query: str) -> tuple[str, dict]:
    dom = chromium(f"{index.as_uri()}?{query}", "--dump-dom").stdout
    m = re.search(r'<pre id="selftest" data-view="([^"]*)">([^<]*)</pre>', dom)
    assert m, dom[-2000:]
    return html.unescape(m.group(2)), json.loads(html.unescape(m.group(1)))


def synthetic_result(W: int = 12, H: int = 8):
    """A CompareResult without rendering: a reference whose pixels all differ, three estimators (one
    with a CV map), a label that would end a script element if it were not escaped."""
    from jaxmcv.compare import CompareResult

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    base = np.stack([xx / (W - 1), yy / (H - 1), ((xx * 7 + yy * 3) % 11) / 10], -1).astype(np.float32) ** 2.2
    ref = Reference.from_halves(base * 0.98, base * 1.02 + 0.001, spp=64)
    labels = ["mc:tree", "</script><b>x", "mcv — ü"]
    images = {}
    for i, label in enumerate(labels):
        rgb = np.clip(ref.rgb + rng.normal(0, 0.05 * (i + 1), ref.rgb.shape), 0, None).astype(np.float32)
        stats = {"num_clusters": rng.integers(1, 9, (H, W)).astype(np.float32)} if i == 2 else {}
        images[label] = RenderReport(rgb, np.full_like(rgb, 1e-3), stats, 64, 2, 0.1, 1.0)
    rows = [{"label": lab, "budget": b, "rep": r, "seconds": b, "spp": 64, "passes": 2,
             "relmse": float(np.mean((images[lab].rgb - ref.rgb) ** 2 / (ref.rgb**2 + EPSILON))) * (1 + r) / b,
             "relmse_minus_floor": 0.0, "efficiency": 1.0} for lab in labels for b in (0.05, 0.1) for r in range(2)]
    return CompareResult(scene="synthetic", resolution=(W, H), lights=3, budgets=[0.05, 0.1], reps=2, seed=0,
                         pass_spp=32, baseline=labels[0], estimators={lab: lab for lab in labels}, rows=rows,
                         summary=summarize(rows, ref.noise_floor, labels[0]), reference=ref, images=images,
                         compile_seconds={lab: 1.0 for lab in labels}, total_seconds=1.0, device="cpu",
                         jax_version="-")


@pytest.fixture(scope="module")
def viewer_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("viewer")
    result = synthetic_result()
    write(result, out)
    return out, result


def test_viewer_is_one_self_contained_file(viewer_folder):
    out, result = viewer_folder
    page = (out / "index.html").read_text(encoding="utf-8")
    assert "http:" not in page and "https:" not in page and "file:" not in page  # no network, no other file
    assert not re.search(r"<(link|img|iframe)\b|<script[^>]*\bsrc=|@import|fetch\(|XMLHttpRequest", page)
    assert page.count("</script>") == 2  # the data script and the code; the label's "</script>" is escaped
    blob = re.search(r'<script id="jaxmcv-data" type="application/json">(.*?)</script>', page, re.S).group(1)
    data = json.loads(blob)
    assert [p["label"] for p in data["panels"]] == ["reference", "mc:tree", "</script><b>x", "mcv — ü"]
    assert sorted(data["panels"][3]["maps"]) == ["cvs", "logerr", "relerr"]
    assert data["width"] == 12 and data["height"] == 8
    assert "outliers" not in data["panels"][0]  # the reference
    for p, label in zip(data["panels"][1:], ["mc:tree", "</script><b>x", "mcv — ü"]):
        o = p["outliers"]
        assert o["count"] == 1 and len(o["pixels"]) == 5  # 0.1% of 96 pixels: one; five listed
        e = np.mean((result.images[label].rgb.astype(np.float64) - result.reference.rgb) ** 2
                    / (result.reference.rgb.astype(np.float64) ** 2 + EPSILON), -1)
        (y, x) = np.unravel_index(np.argmax(e), e.shape)
        assert (o["pixels"][0]["x"], o["pixels"][0]["y"]) == (x, y)
        assert o["pixels"][0]["share"] == pytest.approx(e.max() / e.sum())
        assert p["maps"]["logerr"]["log10"] is True


@needs_chromium
def test_viewer_selftest_in_headless_chromium(viewer_folder):
    out, _ = viewer_folder
    status, view = selftest(out / "index.html", "selftest=1")
    assert status.startswith("selftest: ok, 4 images loaded, 7 maps drawn, transforms in sync"), status
    assert status.endswith(", 15 outliers marked"), status  # five squares on each of three estimators
    assert view["zoom"] > 2 and len(view["viewports"]) == 4
    assert len({(v["width"], v["height"]) for v in view["viewports"]}) == 1


@needs_chromium
def test_viewer_screenshot_panels_show_the_same_zoomed_region(viewer_folder, tmp_path):
    """With every panel showing the reference (?mirror=1), the self-test's wheel zoom on panel 1 and
    drag on panel 4 must leave all panels showing the same region: their pixels in a screenshot are
    equal, and equal to the reference's PNG colours magnified by the reported transform."""
    import matplotlib.image

    out, result = viewer_folder
    url = (out / "index.html").as_uri() + "?selftest=1&mirror=1"
    status, view = selftest(out / "index.html", "selftest=1&mirror=1")
    assert status.startswith("selftest: ok, 4 images loaded"), status
    shot = tmp_path / "shot.png"
    chromium(url, f"--screenshot={shot}")
    img = np.round(matplotlib.image.imread(shot)[..., :3] * 255).astype(int)
    assert img.shape[:2] == (WINDOW[1], WINDOW[0])
    crops = []
    for v in view["viewports"]:
        top, left = math.ceil(v["top"]), math.ceil(v["left"])
        h, w = int(v["height"]) - 2, int(v["width"]) - 2
        assert top + h <= WINDOW[1] and left + w <= WINDOW[0], v
        crops.append((img[top:top + h, left:left + w], top - v["top"], left - v["left"]))
    first = crops[0][0]
    for crop, _, _ in crops[1:]:
        assert np.abs(crop - first).max() <= 1  # the same region at the same zoom in every panel
    # the expected picture: the reference's sRGB pixels (jaxmcv.io.write_png's mapping), magnified
    W, H = result.resolution
    expected_rgb = np.round(io.srgb_encode(np.clip(result.reference.rgb, 0, 1)) * 255).astype(int)
    crop, dy, dx = crops[0]
    ys = (np.arange(crop.shape[0]) + 0.5 + dy - view["ty"]) / view["s"]
    xs = (np.arange(crop.shape[1]) + 0.5 + dx - view["tx"]) / view["s"]
    iy, ix = np.floor(ys).astype(int), np.floor(xs).astype(int)
    inside = ((iy >= 0) & (iy < H))[:, None] & ((ix >= 0) & (ix < W))[None, :]
    away = ((np.abs(ys - np.round(ys)) > 0.03)[:, None] & (np.abs(xs - np.round(xs)) > 0.03)[None, :])
    mask = inside & away
    shown = {(y, x) for y, x in zip(*np.nonzero(mask))}
    assert 4 <= len({(iy[y], ix[x]) for y, x in shown}) < W * H  # zoomed in: some pixels, not all
    want = expected_rgb[np.clip(iy, 0, H - 1)][:, np.clip(ix, 0, W - 1)]
    diff = np.abs(crop - want).max(-1)[mask]
    assert np.mean(diff <= 2) > 0.99, np.percentile(diff, [50, 99, 100])


@pytest.mark.slow
@needs_chromium
def test_viewer_of_a_real_run_loads_every_image(cli_run):
    _, _, out = cli_run
    status, view = selftest(out / "index.html", "selftest=1")
    assert status.startswith("selftest: ok, 3 images loaded, 5 maps drawn, transforms in sync"), status
    assert status.endswith(", 10 outliers marked"), status
    assert [v["label"] for v in view["viewports"]] == ["reference", *SPECS]


def test_relative_error_map_squares_to_relmse():
    rng = np.random.default_rng(1)
    ref = rng.random((4, 5, 3)).astype(np.float32)
    img = ref + rng.normal(0, 0.1, ref.shape).astype(np.float32)
    m = relative_error_map(img, ref)
    assert m.shape == (4, 5)
    assert np.mean(m.astype(np.float64) ** 2) == pytest.approx(
        float(np.mean((img - ref) ** 2 / (ref**2 + EPSILON))), rel=1e-5)


def test_log_error_maps_share_one_scale():
    a = np.array([[1e-9, 0.0], [1e-2, 10.0]])
    b = np.array([[1e-1, np.nan], [np.inf, 1e-4]])
    maps, lo, hi = log_error_maps({"a": a, "b": b})
    assert hi == pytest.approx(1.0) and lo == pytest.approx(1.0 - 6)  # the largest finite error, six decades
    # below 10^lo (0 too): at lo; rtol 1e-6: log10 of float64 values, exact to rounding
    np.testing.assert_allclose(maps["a"], [[-5, -5], [-2, 1]], rtol=1e-6)
    assert maps["b"][0, 0] == pytest.approx(-1) and np.isnan(maps["b"][0, 1]) and np.isposinf(maps["b"][1, 0])
