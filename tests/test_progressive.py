"""Renders in passes (jaxmcv.progressive): the fits see every sample whatever the passes, any
sample count works, and a killed render resumes to the bit-identical image.

Oracles: one `jaxmcv.render` call of N samples (the same stream of samples, the state
accumulated in one go) for P passes of N/P; an uninterrupted CLI run for a killed and resumed
one (subprocesses, SIGKILL)."""

from __future__ import annotations

import json
import re
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import io
from jaxmcv.cli import main
from jaxmcv.errors import RenderError
from jaxmcv.progressive import Passes, pass_schedule, render_passes
from conftest import fast_compile_env

N = 48  # samples per pixel: passes of 20, 20 and 8 (the last one masked: 8 of 20 valid)


@pytest.fixture(scope="module")
def many():
    return jaxmcv.load_scene("cornell-box:lights=40,seed=5", resolution=(4, 4))


@pytest.fixture(scope="module")
def few():
    return jaxmcv.load_scene("cornell-box:lights=4,seed=1", resolution=(4, 4))


CONFIGS = {
    "mc tree": (lambda: jaxmcv.MC(light_sampler="tree", sampler="independent"), "many"),
    "rmc ls": (lambda: jaxmcv.RMC(order=1, sampler="independent"), "few"),
    "rmc sgd mis": (lambda: jaxmcv.RMC(order=1, solver="sgd", lr=0.05, mis="balance", sampler="independent"), "few"),
    "mcv sgd": (lambda: jaxmcv.MCV(min_samples_factor=1, sampler="independent"), "many"),
    "mcv ls cross-fit random strat.": (lambda: jaxmcv.MCV(solver="ls", cross_fit=True, allocation="random",
                                                          sampler="stratified", min_samples_factor=1), "many"),
    # the paper's SGD from zero and the plain emission mean ride along here (one compile fewer):
    # the state they carry is the same in either regime
    "mcv per-light sgd zero cross-fit mis, no emission cv": (
        lambda: jaxmcv.MCV(cross_fit=True, mis="power", lr=0.05, sgd_init="zero", emission_cv=False,
                           min_samples_factor=1, sampler="independent"), "few"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONFIGS))
def test_passes_give_the_one_call_image(name, many, few):
    """P passes of N/P samples give the image, variance and stats of one N-sample call (passes of
    20, 20 and 8: the last one masked). Tolerance: float32 rounding of the
    statistics merged in another grouping (Chan's pairwise update), 2e-5 relative to the image's
    largest value, 1e-4 for the variance; SGD and the counts are the same operations in the same
    order. At least one CV is fitted, so the test covers the fits."""
    make, which = CONFIGS[name]
    scene = {"many": many, "few": few}[which]
    est = make().prepare(scene)
    key = jax.random.key(7)
    one = jaxmcv.render(scene, est, spp=N, key=key)
    rgb, var = np.asarray(one.rgb), np.asarray(one.variance)
    assert np.isfinite(rgb).all() and rgb.max() > 0
    if "fitted_clusters" in one.stats:
        assert np.asarray(one.stats["fitted_clusters"]).sum() > 0
    for pass_spp in (20,):
        rep = render_passes(scene, est, key=key, spp=N, pass_spp=pass_spp, progress=False)
        assert rep.spp == N and rep.passes == -(-N // pass_spp)
        # float32 sums merged in another grouping (docstring): absolute, scaled by the image's maximum
        np.testing.assert_allclose(rep.rgb, rgb, rtol=0, atol=2e-5 * rgb.max(), err_msg=name)
        np.testing.assert_allclose(rep.variance, var, rtol=0, atol=1e-4 * var.max(), err_msg=name)
        for k, v in one.stats.items():
            # counts are exact; mean_cut_size is the same float32 mean computed in another program
            np.testing.assert_allclose(rep.stats[k], np.asarray(v), rtol=1e-6, err_msg=f"{name}: {k}")


def test_pass_schedule():
    assert pass_schedule(4099, 32) == (32, 129)          # a prime: full passes, the last one masked
    assert pass_schedule(100, 64) == (50, 2)
    assert pass_schedule(16, 64) == (16, 1)
    assert pass_schedule(10, 4, block=4) == (4, 3)       # a multiple of the SGD batch


def test_time_budget_spends_the_budget_and_refuses_infinity(few):
    est = jaxmcv.MC(sampler="independent")
    rep = render_passes(few, est, key=jax.random.key(0), seconds=0.3, pass_spp=8, progress=False)
    assert rep.passes >= 1 and rep.spp == 8 * rep.passes and np.isfinite(rep.rgb).all()
    # it stops once the time plus half a mean pass reaches the budget (1e-9: rounding)
    assert rep.seconds >= 0.3 - 0.5 * rep.seconds / rep.passes - 1e-9
    for bad in (float("inf"), float("nan"), 0.0, -1.0):
        with pytest.raises(RenderError, match="finite"):
            render_passes(few, est, key=jax.random.key(0), seconds=bad, progress=False)


def test_multi_epoch_sgd_is_refused_in_passes(few):
    with pytest.raises(RenderError, match="one call"):
        render_passes(few, jaxmcv.RMC(solver="sgd", passes=3, sampler="independent"), key=jax.random.key(0), spp=32, pass_spp=16,
                      progress=False)


def test_memory_is_checked_before_compiling(few, monkeypatch):
    import jaxmcv.progressive as prog

    monkeypatch.setattr(prog, "machine_memory", lambda: 1000)
    with pytest.raises(RenderError, match=r"needs .* GB .* B per pixel"):
        Passes(few, jaxmcv.MCV(sampler="independent"), pass_spp=8)


def test_a_memory_budget_sizes_the_tile_or_refuses_with_the_estimate(capsys, tmp_path):
    """`memory`: a budget under the default tile's state + working set shrinks the tile (the same
    image: tiles do not change it), one under the state alone is refused naming the budget and the
    bytes per pixel, on the API and through the CLI's --memory."""
    scene = jaxmcv.load_scene("cornell-box", resolution=(16, 16))
    est = jaxmcv.MC(light_sampler="tree", sampler="independent")
    full = Passes(scene, est, pass_spp=16)
    assert full.tile == 256 and full.work_bytes > 0
    budget = full.state_bytes + full.work_bytes // 2
    small = Passes(scene, est, pass_spp=16, memory=budget)
    assert small.tile < full.tile and small.state_bytes + small.work_bytes <= budget
    key = jax.random.key(4)
    a = render_passes(scene, est, key=key, spp=16, pass_spp=16, progress=False, programs=full)
    b = render_passes(scene, est, key=key, spp=16, pass_spp=16, progress=False, programs=small)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    with pytest.raises(RenderError, match=r"state of MC at 16x16 needs .* B per pixel\), more than --memory"):
        Passes(scene, est, pass_spp=16, memory=full.state_bytes // 2)
    code = main(["render", "cornell-box", "--resolution", "16x16", "--spp", "16", "--memory", "1KB",
                 "--out", str(tmp_path / "x.exr"), "--quiet"])
    assert code == 2 and "more than --memory" in capsys.readouterr().err
    # MCV: refused before its cluster pre-pass, from a lower bound (one cluster per pixel)
    code = main(["render", "cornell-box:lights=40", "--resolution", "16x16", "--spp", "16", "--estimator", "mcv",
                 "--memory", "1KB", "--out", str(tmp_path / "x.exr"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "needs at least" in err and "with one cluster per pixel), more than --memory" in err


def test_mcv_is_refused_from_a_sample_of_its_pixels_before_its_pre_pass():
    """On an image larger than the sample (96x96 > 8192 pixels) MCV's state is bounded from below by
    the most clusters any of 8192 random pixels needs (a lower bound of the full pre-pass's cap), and
    a budget under that bound is refused before the pre-pass; one over it goes on."""
    from jaxmcv.progressive import SAMPLED_PIXELS, refuse_early
    from jaxmcv.estimators import resolve_max_clusters
    from jaxmcv.estimators._prepass import sampled_max_clusters
    from jaxmcv.progressive import state_bytes

    scene = jaxmcv.load_scene("cornell-box:lights=40", resolution=(96, 96))
    mcv = jaxmcv.MCV(sampler="independent")
    k = sampled_max_clusters(scene, mcv, SAMPLED_PIXELS)
    one, many = state_bytes(scene, mcv.with_max_clusters(1)), state_bytes(scene, mcv.with_max_clusters(k))
    assert 1 < k <= resolve_max_clusters(scene, mcv) and one < many
    with pytest.raises(RenderError, match=f"needs at least .* with the {k} clusters a pixel of {SAMPLED_PIXELS} "
                                          "sampled ones needs\\), more than --memory"):
        refuse_early(mcv, scene, memory=(one + many) // 2)
    refuse_early(mcv, scene, memory=many + 1)


def test_large_and_long_renders_say_so_before_committing(few, monkeypatch):
    """A render that needs much memory prints its estimate (state and a pass's working set) before
    the first pass, and one expected to take long prints its expected time after it, with how to
    stop it (thresholds lowered so that a small render crosses them)."""
    import jaxmcv.progressive as prog

    monkeypatch.setattr(prog, "MEMORY_NOTE", 0)
    monkeypatch.setattr(prog, "LONG_RENDER", 0.0)
    lines = []
    render_passes(few, jaxmcv.MC(sampler="independent"), key=jax.random.key(0), spp=16, pass_spp=8, progress=False, log=lines.append)
    assert len(lines) == 2, lines
    assert re.search(r"needs about .*B of memory \(state .*B, a pass's working set .*B; this machine has", lines[0])
    assert re.search(r"expected to take .* hours \(.* s per pass of 8 spp\); Ctrl-C stops it", lines[1])


def test_checkpoint_refusals(few, tmp_path):
    """A checkpoint from another render is refused, and a corrupt or truncated one gets one line
    naming the file and saying to delete it; nothing is mixed in."""
    est = jaxmcv.MC(sampler="independent")
    ckpt = tmp_path / "x.partial.npz"
    kw = dict(key=jax.random.key(0), pass_spp=8, progress=False, checkpoint=ckpt, checkpoint_every=0.0)
    render_passes(few, est, spp=32, config={"scene": "few"}, **kw)
    assert ckpt.exists()                       # written after every pass but the last
    for other in (dict(spp=64, config={"scene": "few"}), dict(spp=32, config={"scene": "other"})):
        with pytest.raises(RenderError, match="another render"):
            render_passes(few, est, **{**kw, **other})
    data = ckpt.read_bytes()
    for broken in (data[: len(data) // 2], b"garbage" * 10):
        ckpt.write_bytes(broken)
        with pytest.raises(RenderError, match=f"{ckpt}.*delete it"):
            render_passes(few, est, spp=32, config={"scene": "few"}, **kw)


def _cli(*argv, env):
    return subprocess.Popen([sys.executable, "-m", "jaxmcv.cli", *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _layers(path):
    return io.read_exr_layers(path)


@pytest.mark.slow
@pytest.mark.parametrize("command, spp, extra", [
    ("render", 4096, ["--estimator", "mcv", "--pass-spp", "16", "--checkpoint-every", "0"]),
    ("reference", 16384, ["--estimator", "mc", "--light-sampler", "tree"]),
])
def test_sigkill_and_resume_is_bit_identical(tmp_path, command, spp, extra):
    """Kill the CLI with SIGKILL once its checkpoint exists, re-run the same command: every EXR
    layer (RGB, variance, stats.*) equals an uninterrupted run's bit for bit, and the JSON counts
    the rendering time of both runs (at least what the checkpoint held). The three processes share
    a compilation cache. MCV's stats layers and JSON stats come through the checkpoint too (the
    code path of `render` and `reference` alike: `render_passes`)."""
    # the same program in all three processes, so XLA's faster-compiling legacy emitters keep the
    # comparison bit for bit (conftest.fast_compile_env)
    env = fast_compile_env(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla"), JAX_PLATFORMS="cpu")
    common = ["cornell-box:lights=40,seed=5", "--resolution", "6x6", "--spp", str(spp), "--quiet", *extra]
    killed, clean = tmp_path / "killed.exr", tmp_path / "clean.exr"
    ckpt = tmp_path / "killed.exr.partial.npz"
    proc = _cli(command, *common, "--out", str(killed), env=env)
    t0 = time.time()
    while not ckpt.exists() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    time.sleep(0.3)                                    # a few passes further, mid-render
    assert proc.poll() is None, f"the render ended before it could be killed: {proc.communicate()[1][-2000:]}"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt.exists() and not killed.exists()
    meta = json.loads(str(np.load(ckpt)["meta"]))
    done_before, seconds_before = meta["samples"], meta["seconds"]
    assert 0 < done_before < spp
    for out in (killed, clean):
        p = _cli(command, *common, "--out", str(out), env=env)
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    assert not ckpt.exists()
    a, b = _layers(killed), _layers(clean)
    assert set(a) == set(b) and len(a) >= (7 if command == "render" else 2)   # MCV: + 5 stats layers
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    ma, mb = (json.loads(p.with_suffix(".json").read_text()) for p in (killed, clean))
    assert ma["stats"] == mb["stats"] and ma["spp"] == mb["spp"] == spp
    assert ma["render_seconds"] >= seconds_before > 0


def test_cli_spp_not_a_multiple_and_interrupt_is_one_line(tmp_path, capsys, monkeypatch):
    out = tmp_path / "p.exr"
    assert main(["render", "cornell-box", "--resolution", "4x4", "--spp", "37", "--pass-spp", "16",
                 "--out", str(out), "--quiet"]) == 0
    assert json.loads(out.with_suffix(".json").read_text())["spp"] == 37 and io.read_exr(out).shape == (4, 4, 3)
    import jaxmcv.progressive as prog

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(prog, "render_passes", interrupt)
    capsys.readouterr()
    assert main(["render", "cornell-box", "--resolution", "4x4", "--spp", "4", "--out", str(out), "--quiet"]) == 130
    err = capsys.readouterr().err
    # no checkpoint was written, so the line does not promise a resume (tests/test_interrupt.py: one that does)
    assert err.count("\n") == 1 and "interrupted" in err and "resume" not in err and "Traceback" not in err
