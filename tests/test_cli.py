"""The command line: info, render, reference, and its errors (exit code 2 and one clear line)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_scene
from jaxmcv import io
from jaxmcv.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_info_builtin_text_and_json(capsys):
    code, out, _ = run(capsys, "info", "cornell-box:lights=1494", "--resolution", "32x24")
    assert code == 0 and "lights     1494" in out and "32x24" in out
    code, out, _ = run(capsys, "info", "veach-mis", "--json")
    s = json.loads(out)
    assert s["lights"] == 5 and s["lights_by_kind"]["sphere"] == 5 and s["analytic_shapes"] == 5


@pytest.mark.scenes
def test_info_pbrt_prints_ignored_directive_warnings(capsys):
    path = shared_scene("veach-mis", "pbrt-v4", "scene-v4.pbrt")
    code, out, _ = run(capsys, "info", str(path))
    assert code == 0 and "lights     3" in out
    assert "Integrator" in out and "warning" in out


def test_info_scene_without_lights_says_so(capsys, tmp_path):
    obj = tmp_path / "dark.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    code, out, _ = run(capsys, "info", str(obj))
    assert code == 0 and "no lights" in out


@pytest.mark.parametrize("argv, message", [
    (["info", "no-such-scene"], "no-such-scene"),
    (["info", "/nonexistent/scene.pbrt"], "no such file"),
    (["info", "cornell-box:lights=0"], "lights"),
    (["render", "cornell-box", "--spp", "1", "--out", "x.png"], "expected a path ending in .exr"),
    (["render", "cornell-box", "--spp", "1", "--out", "/nonexistent/dir/x.exr"], "does not exist"),
    (["render", "cornell-box", "--spp", "1", "--out", "/tmp"], "expected a path ending in .exr"),
])
def test_errors_are_one_clear_line(capsys, argv, message):
    code, _, err = run(capsys, *argv)
    assert code == 2 and message in err and "Traceback" not in err


@pytest.mark.parametrize("argv, option", [
    (["render", "cornell-box", "--spp", "0", "--out", "a.exr"], "--spp"),
    (["render", "cornell-box", "--spp", "4", "--time", "1", "--out", "a.exr"], "--time"),
    (["render", "cornell-box", "--resolution", "0x4", "--spp", "1", "--out", "a.exr"], "--resolution"),
    (["render", "cornell-box", "--light-sampler", "magic", "--spp", "1", "--out", "a.exr"], "--light-sampler"),
    (["render", "cornell-box", "--look-at", "1,2,3", "--spp", "1", "--out", "a.exr"], "--look-at"),
    (["render", "cornell-box", "--seed", "99999999999999999999", "--spp", "1", "--out", "a.exr"], "--seed"),
    (["render", "cornell-box", "--seed", "-1", "--spp", "1", "--out", "a.exr"], "--seed"),
    (["render", "cornell-box", "--estimator", "rmc", "--alpha", "abc", "--spp", "1", "--out", "a.exr"], "--alpha"),
    (["render", "cornell-box", "--time", "inf", "--out", "a.exr"], "--time"),
    (["render", "cornell-box", "--time", "nan", "--out", "a.exr"], "--time"),
])
def test_bad_arguments_are_usage_errors(capsys, argv, option):
    """Exit 2 with argparse's usage error, which names the option."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and option in err and "Traceback" not in err, err


def test_outputs_are_checked_before_rendering(capsys, tmp_path, monkeypatch):
    """A folder at an output path fails at once, naming it, before anything is loaded or compiled."""
    import jaxmcv.cli as cli

    (tmp_path / "x.exr").mkdir()
    (tmp_path / "y.png").mkdir()
    monkeypatch.setattr(cli, "_load", lambda args: pytest.fail("loaded the scene before checking the outputs"))
    for out, folder in ((tmp_path / "x.exr", "x.exr"), (tmp_path / "y.exr", "y.png")):
        code, _, err = run(capsys, "render", "cornell-box", "--spp", "1", "--out", str(out))
        assert code == 2 and f"{folder} is a folder" in err and "Traceback" not in err


def test_checkpoint_path_is_checked_before_rendering(capsys, tmp_path, monkeypatch):
    """A --checkpoint in a missing folder, or at a folder, fails at once naming it, before the
    scene is loaded (it failed after compiling and the first pass)."""
    import jaxmcv.cli as cli

    monkeypatch.setattr(cli, "_load", lambda args: pytest.fail("loaded the scene before checking the checkpoint"))
    (tmp_path / "c.npz").mkdir()
    for cmd in ("render", "reference"):
        for ckpt, message in ((tmp_path / "nodir" / "c.npz", "folder"), (tmp_path / "c.npz", "is a folder")):
            code, _, err = run(capsys, cmd, "cornell-box", "--spp", "64", "--out", str(tmp_path / "x.exr"),
                               "--checkpoint", str(ckpt))
            assert code == 2 and str(ckpt) in err and message in err and "Traceback" not in err, err


def test_render_writes_exr_png_json(capsys, tmp_path):
    out = tmp_path / "cb.exr"
    code, stdout, err = run(capsys, "render", "cornell-box", "--resolution", "8x8", "--spp", "4",
                            "--out", str(out), "--quiet")
    assert code == 0, err
    img = io.read_exr(out)
    assert img.shape == (8, 8, 3) and np.isfinite(img).all() and img.mean() > 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["spp"] == 4 and meta["seed"] == 0 and meta["estimator"] == "MC"
    assert {"render_seconds", "compile_seconds", "jax_version", "device"} <= set(meta)
    assert out.with_suffix(".png").exists()
    assert sorted(io.check_outputs(out.with_suffix(".json"))["files"]) == ["cb.exr", "cb.png"]  # one set


def test_stats_and_demo_refuse_what_they_cannot_do(capsys, tmp_path):
    """stats on a scene without lights used to print zeros; demo --out at a file: FileExistsError."""
    obj = tmp_path / "dark.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    code, out, err = run(capsys, "stats", str(obj))
    assert code == 2 and "dark.obj: the scene has no lights" in err and not out
    (tmp_path / "taken").write_text("keep")
    code, out, err = run(capsys, "demo", "--out", str(tmp_path / "taken"), "--quiet")
    assert code == 2 and "taken: exists and is not a folder" in err and "Traceback" not in err
    assert (tmp_path / "taken").read_text() == "keep"


def test_render_prints_the_loaders_warnings(capsys, tmp_path):
    """A zero-area triangle is dropped with a warning; `render` used to print none of them."""
    (tmp_path / "lit.mtl").write_text("newmtl lamp\nKd 0 0 0\nKe 5 5 5\nnewmtl wall\nKd 0.5 0.5 0.5\n")
    (tmp_path / "lit.obj").write_text(
        "mtllib lit.mtl\nv -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nv -0.2 -0.2 1\nv 0.2 -0.2 1\nv 0 0.2 1\n"
        "usemtl wall\nf 1 2 3\nf 1 3 4\nf 1 1 2\nusemtl lamp\nf 7 6 5\n")
    code, _, err = run(capsys, "render", str(tmp_path / "lit.obj"), "--resolution", "4x4", "--spp", "1",
                       "--look-at", "0,0,3,0,0,0,0,1,0", "--out", str(tmp_path / "lit.exr"), "--quiet")
    assert code == 0, err
    assert "jaxmcv: warning:" in err and "zero-area" in err


def test_merged_clusters_are_reported(capsys, tmp_path):
    """A --max-clusters below what the pixels need merges clusters: the user is told how many."""
    out = tmp_path / "m.exr"
    code, _, err = run(capsys, "render", "cornell-box:lights=40", "--resolution", "4x4", "--spp", "2",
                       "--estimator", "mcv", "--max-clusters", "2", "--out", str(out), "--quiet")
    assert code == 0, err
    merged = io.read_exr_layers(out)["stats.merged"]
    assert merged.sum() > 0 and f"{int(np.count_nonzero(merged))} pixels had more clusters" in err


def test_stats_prints_table1_and_writes_the_cv_map(capsys, tmp_path):
    out = tmp_path / "cvs.exr"
    code, stdout, err = run(capsys, "stats", "cornell-box:lights=40", "--resolution", "6x6", "--json",
                            "--out", str(out))
    assert code == 0, err
    st = json.loads(stdout)
    assert st["lights"] == 40 and st["regime"] == "light tree" and st["pixels"] == 36
    lo, hi = st["cv_range"]
    # Every pixel of the box sees a wall, so each has at least one cut node; the resolved cap is
    # the largest count and cannot exceed the worst case min(M (max_cut - 1) + 1, N) = 40.
    assert 1 <= lo <= st["mean_cvs"] <= hi == st["max_clusters"] <= st["max_clusters_bound"] == 40
    # Cut sizes are ordered min <= mean <= max, at least 1 (a cut holds the root or more) and at most
    # max_cut = 16 (the default); exact bounds, not tolerances.
    assert 1 <= st["cut_size_range"][0] <= st["mean_cut_size"] <= st["cut_size_range"][1] <= 16
    assert st["coefficient_bytes_per_pixel"] == hi * 4 * 4  # order 1 over (u_light, u_pos): K = 4
    img = io.read_exr(out)
    assert img.shape == (6, 6, 3) and img[..., 0].max() == hi and out.with_suffix(".png").exists()
    code, stdout, _ = run(capsys, "stats", "veach-mis", "--resolution", "4x4")
    assert code == 0 and "per-light regime" in stdout and "mean 5.00, range 5–5" in stdout


def test_render_mcv_writes_the_cv_map_and_stats(capsys, tmp_path):
    out = tmp_path / "mcv.exr"
    code, stdout, err = run(capsys, "render", "cornell-box:lights=40", "--resolution", "6x6", "--spp", "8",
                            "--estimator", "mcv", "--out", str(out), "--quiet")
    assert code == 0, err
    assert np.isfinite(io.read_exr(out)).all() and out.with_suffix(".cvs.png").exists()
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["estimator"] == "MCV" and meta["estimator_config"]["solver"] == "sgd"
    assert meta["estimator_config"]["emission_cv"] is True
    # the default mis="auto" and what it chose for this all-diffuse box
    assert (meta["estimator_config"]["mis"], meta["estimator_config"]["mis_resolved"]) == ("auto", "none")
    from jaxmcv.cli import build_parser, make_estimator

    args = build_parser().parse_args(["render", "cornell-box", "--spp", "1", "--out", "x.exr", "--estimator", "mcv",
                                      "--no-emission-cv"])
    assert make_estimator(args).emission_cv is False
    args = build_parser().parse_args(["render", "cornell-box", "--spp", "1", "--out", "x.exr", "--estimator", "mcv",
                                      "--mis", "balance"])
    assert make_estimator(args).mis == "balance"
    args = build_parser().parse_args(["render", "cornell-box", "--spp", "1", "--out", "x.exr", "--estimator", "rmc",
                                      "--mis", "power"])
    assert make_estimator(args).mis == "power"   # RMC fits its CV to the MIS-combined samples
    n = meta["stats"]["num_clusters"]
    # The CLI resolves max_clusters by the pre-pass, so no pixel merges and the map's maximum is
    # the resolved cap itself.
    assert meta["estimator_config"]["max_clusters"] == n["max"] and meta["stats"]["merged"]["max"] == 0
    code, _, err = run(capsys, "render", "cornell-box", "--spp", "1", "--estimator", "mcv", "--alpha", "optimal",
                       "--out", str(tmp_path / "x.exr"))
    assert code == 2 and "--alpha" in err and "Traceback" not in err


def test_render_mcv_order_auto_runs_the_pilot(capsys, tmp_path):
    out = tmp_path / "auto.exr"
    code, stdout, err = run(capsys, "render", "lit-plane:lights=2", "--resolution", "4x4", "--spp", "32",
                            "--estimator", "mcv", "--order", "auto", "--out", str(out), "--quiet")
    assert code == 0, err
    assert stdout.count("pilot order") == 3 and stdout.count("<- chosen") == 1
    chosen = int(next(l for l in stdout.splitlines() if "<- chosen" in l).split()[2].rstrip(":"))
    assert json.loads(out.with_suffix(".json").read_text())["estimator_config"]["order"] == chosen
    code, _, err = run(capsys, "render", "cornell-box", "--spp", "1", "--estimator", "rmc", "--order", "auto",
                       "--out", str(tmp_path / "x.exr"))
    assert code == 2 and "'auto' is only available with --estimator mcv" in err


@pytest.mark.slow
def test_render_keeps_its_compiled_programs_in_the_persistent_cache(tmp_path):
    """A fresh process (JAX reads the cache setting at its first compile): --compile-cache DIR
    fills DIR, MCV's pass program included, compiled and exported (JAX skips programs with host
    callbacks; MCV's parameter checks are host-side when its parameters are concrete,
    `Estimator.needs_guard`); --no-compile-cache leaves its folder empty. (How much a warm cache saves is measured in
    benchmarks, not asserted here.)"""
    import subprocess
    import sys

    from conftest import fast_compile_env  # what is checked is the cache's files, not an image

    def render(*extra):
        return subprocess.run([sys.executable, "-m", "jaxmcv", "render", "cornell-box", "--resolution", "2x2",
                               "--spp", "2", "--out", str(tmp_path / "a.exr"), "--quiet", *extra],
                              capture_output=True, text=True, timeout=600, env=fast_compile_env())

    cache = tmp_path / "xla"
    r = render("--compile-cache", str(cache), "--estimator", "mcv")
    assert r.returncode == 0, r.stderr
    names = [p.name for p in cache.iterdir()]
    assert any(n.startswith("jit__pass_image") for n in names), names
    kept = [p.name for p in (cache / "jaxmcv-export").iterdir()]   # and the program itself (jaxmcv._exported)
    assert any(n.startswith("pass-") and n.endswith(".exp") for n in kept), kept
    off = tmp_path / "off"
    r = subprocess.run([sys.executable, "-m", "jaxmcv", "render", "cornell-box", "--resolution", "2x2", "--spp", "2",
                        "--out", str(tmp_path / "b.exr"), "--quiet", "--no-compile-cache"], capture_output=True,
                       text=True, timeout=600, env=fast_compile_env(JAXMCV_COMPILE_CACHE=str(off)))
    assert r.returncode == 0, r.stderr
    assert not off.exists() or not any(off.iterdir())


def test_an_unwritable_compile_cache_is_a_warning_not_an_error(tmp_path):
    from jaxmcv import compile_cache

    blocker = tmp_path / "file"
    blocker.write_text("x")
    why = compile_cache.enable(blocker / "xla")   # a folder under a file cannot be made
    assert why is not None and "is off" in why and str(blocker / "xla") in why


@pytest.mark.parametrize("extra, flag, says", [
    (["--estimator", "mcv", "--light-sampler", "uniform"], "--light-sampler", "descends the light tree"),
    (["--estimator", "mcv", "--light-s", "tree"], "--light-sampler", "does not apply to --estimator mcv"),
    (["--estimator", "mcv", "--solver", "ls", "--lr", "0.1"], "--lr", "--solver sgd only"),
    (["--estimator", "rmc", "--passes", "2"], "--passes", "--solver sgd only"),
    (["--estimator", "mc", "--order", "2"], "--order", "does not apply to --estimator mc"),
    (["--estimator", "mc", "--no-emission-cv"], "--emission-cv", "does not apply to --estimator mc"),
    (["--estimator", "rmc", "--rep-points", "4"], "--rep-points", "does not apply to --estimator rmc"),
])
def test_an_option_the_estimator_does_not_take_is_an_error(capsys, tmp_path, extra, flag, says):
    """Given explicitly (even at its default value, or abbreviated), an option of another estimator
    or solver is refused before anything is loaded, naming it; it used to be ignored silently."""
    code, _, err = run(capsys, "render", "cornell-box", "--spp", "1", *extra, "--out", str(tmp_path / "x.exr"))
    assert code == 2 and f"jaxmcv: error: {flag}: " in err and says in err and "Traceback" not in err
    assert not (tmp_path / "x.exr").exists()
