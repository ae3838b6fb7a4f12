"""Faults and bad input of issue 29 outside the loaders and the distributed runtime: checkpoints
that would delete an output, options that cannot be honoured, crafted checkpoints, a full disk,
signals at any moment, long paths. Where the defect is in the command line, through the installed
`jaxmcv` script (subprocesses); a checkpoint's contents through `render_passes`."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxmcv
from jaxmcv import io
from jaxmcv.errors import RenderError
from jaxmcv.progressive import render_passes

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

SCENE = ["cornell-box", "--resolution", "8x8"]


def _command() -> list[str]:
    script = Path(sys.executable).with_name("jaxmcv")
    return [str(script)] if script.exists() else [sys.executable, "-m", "jaxmcv.cli"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One compilation cache for the module's subprocesses: each configuration compiles once."""
    return tmp_path_factory.mktemp("xla")


def _env(cache) -> dict:
    return {**os.environ, "PYTHONUNBUFFERED": "1", "JAXMCV_COMPILE_CACHE": str(cache)}


def jaxmcv_cli(cache, cwd, *args, timeout=300):
    """The installed script, run in `cwd`."""
    return subprocess.run(_command() + [str(a) for a in args], capture_output=True, text=True, env=_env(cache),
                          timeout=timeout, cwd=cwd)


class Result:
    def __init__(self, returncode, stderr):
        self.returncode, self.stderr = returncode, stderr


def jaxmcv_main(capsys, cwd, *args):
    """`jaxmcv.cli.main` in this process (for the variants of a case the script runs once):
    argparse's usage errors exit with 2 as the script does."""
    from jaxmcv import cli

    old = os.getcwd()
    os.chdir(cwd)
    try:
        code = cli.main([str(a) for a in args])
    except SystemExit as e:
        code = e.code
    finally:
        os.chdir(old)
    return Result(code, capsys.readouterr().err)


def one_error(r, *fragments, code=2):
    """The run failed with `code` and one `jaxmcv: error:` line (or argparse's usage and one error
    line), containing every fragment, and no traceback."""
    assert r.returncode == code, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(("jaxmcv: error:", "jaxmcv render: error:", "jaxmcv demo: error:")), r.stderr
    for f in fragments:
        assert f in last, last
    return last


# ------------------------------------------------------------------------------------------------
# Defect 3: --checkpoint equal to an output (or the scene) is refused, and deletes nothing
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["a.exr", "a.png", "a.json", "a.cvs.png", "./sub/../a.exr", "scene.obj"])
def test_a_checkpoint_that_is_an_output_or_the_scene_is_refused(tmp_path, cache, capsys, name):
    (tmp_path / "sub").mkdir()
    kept = {p: f"old {p}" for p in ("a.exr", "a.png", "a.json", "a.cvs.png", "scene.obj")}
    for p, text in kept.items():
        (tmp_path / p).write_text(text)
    scene = "scene.obj" if name == "scene.obj" else "cornell-box"
    run = (lambda *a: jaxmcv_cli(cache, tmp_path, *a)) if name == "a.exr" else (
        lambda *a: jaxmcv_main(capsys, tmp_path, *a))   # the script once, the variants in-process
    r = run("render", scene, "--resolution", "8x8", "--spp", "4", "--out", "a.exr", "--checkpoint", name, "--quiet")
    one_error(r, "--checkpoint", "overwrite and then delete", "a.exr.partial.npz")
    for p, text in kept.items():
        assert (tmp_path / p).read_text() == text


def test_a_hard_link_to_an_output_is_the_same_file(tmp_path, capsys):
    (tmp_path / "a.png").write_text("old")
    os.link(tmp_path / "a.png", tmp_path / "link.npz")
    r = jaxmcv_main(capsys, tmp_path, "render", *SCENE, "--spp", "4", "--out", "a.exr", "--checkpoint", "link.npz")
    one_error(r, "--checkpoint", "one of the render's outputs")
    assert (tmp_path / "a.png").read_text() == "old"


# ------------------------------------------------------------------------------------------------
# Defects 4, 11, 15, 17: options validated before anything is rendered
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("args, fragment", [
    (["--spp", "64", "--checkpoint-every", "nan"], "--checkpoint-every: expected a finite number of seconds >= 0"),
    (["--spp", "64", "--checkpoint-every", "inf"], "--checkpoint-every: expected a finite number of seconds >= 0"),
    (["--spp", "64", "--checkpoint-every", "-5"], "--checkpoint-every: expected a finite number of seconds >= 0"),
    (["--spp", "2147483648"], "--spp: expected at most 1073741824 (2^30"),
    (["--spp", "64", "--pass-spp", str(2**40)], "--pass-spp: expected at most 1073741824"),
])
def test_render_options_are_validated(tmp_path, cache, capsys, args, fragment):
    run = (lambda *a: jaxmcv_cli(cache, tmp_path, *a)) if "nan" in args or "2147483648" in args else (
        lambda *a: jaxmcv_main(capsys, tmp_path, *a))
    r = run("render", *SCENE, *args, "--out", "a.exr")
    one_error(r, fragment)


def test_spp_beyond_int32_is_refused_in_python():
    scene = jaxmcv.load_scene("lit-plane:lights=4", resolution=(4, 4))
    for spp in (2**31, 2**30 + 1):
        with pytest.raises(RenderError, match=r"at most 1073741824 \(2\^30\) samples per pixel"):
            jaxmcv.render(scene, jaxmcv.MC(sampler="independent"), spp=spp, key=jax.random.key(0))
    with pytest.raises(RenderError, match="checkpoint_every must be a finite number"):
        render_passes(scene, jaxmcv.MC(sampler="independent"), key=jax.random.key(0), spp=4, checkpoint_every=float("nan"))


@pytest.mark.parametrize("out", ["a" * 251 + ".exr", "a" * 240 + ".exr", "d/" * 2100 + "a.exr"],
                         ids=["255 characters", "244 characters", "over PATH_MAX"])
def test_long_output_paths_are_one_line(tmp_path, cache, capsys, out):
    run = (lambda *a: jaxmcv_cli(cache, tmp_path, *a)) if len(out) == 255 else (
        lambda *a: jaxmcv_main(capsys, tmp_path, *a))
    r = run("render", *SCENE, "--spp", "4", "--out", out)
    one_error(r, "--out", "cannot write")


def test_demo_refuses_infinite_seconds_at_once(tmp_path, cache):
    t = time.monotonic()
    r = jaxmcv_cli(cache, tmp_path, "demo", "--seconds", "inf", "--out", tmp_path / "demo")
    one_error(r, "--seconds: expected a positive, finite number of seconds")
    assert not (tmp_path / "demo").exists() and time.monotonic() - t < 60


# ------------------------------------------------------------------------------------------------
# Defects 6 and 14: a checkpoint's contents are checked, not trusted
# ------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def small():
    return jaxmcv.load_scene("lit-plane:lights=4", resolution=(4, 4))


def _kw(ckpt):
    return dict(key=jax.random.key(0), spp=32, pass_spp=8, progress=False, checkpoint=ckpt, checkpoint_every=0.0,
                config={"scene": "small"})


def _rewrite(ckpt: Path, meta=None, leaf=None) -> None:
    """The checkpoint with its metadata (a function of the old dict) or its first leaf replaced."""
    with np.load(ckpt) as z:
        arrays = {k: z[k] for k in z.files}
    old = json.loads(str(arrays["meta"]))
    if meta is not None:
        arrays["meta"] = np.asarray(json.dumps(meta(old)))
    if leaf is not None:
        arrays["leaf0"] = leaf(arrays["leaf0"])
    with open(ckpt, "wb") as f:
        np.savez(f, **arrays)


CRAFTED = {
    "samples 1e9": (dict(meta=lambda m: {**m, "samples": 10**9}), "sample count 1000000000 is not one"),
    "samples -64": (dict(meta=lambda m: {**m, "samples": -64}), "sample count -64 is not one"),
    "samples 12 (not a pass)": (dict(meta=lambda m: {**m, "samples": 12}), "sample count 12 is not one"),
    "samples missing": (dict(meta=lambda m: {k: v for k, v in m.items() if k != "samples"}),
                        "sample count None is not one"),
    "seconds x": (dict(meta=lambda m: {**m, "seconds": "x"}), "rendering time 'x' is not a finite number"),
    "seconds nan": (dict(meta=lambda m: {**m, "seconds": float("nan")}), "rendering time nan is not"),
    "meta a list": (dict(meta=lambda m: [1, 2]), "metadata is not a JSON object"),
    "nan leaf": (dict(leaf=lambda a: np.full_like(a, np.nan) if a.dtype.kind == "f" else a), None),
}


@pytest.mark.parametrize("case", list(CRAFTED))
def test_a_crafted_checkpoint_is_refused_naming_the_file(small, tmp_path, case):
    ckpt = tmp_path / "c.partial.npz"
    render_passes(small, jaxmcv.MC(sampler="independent"), **_kw(ckpt))
    with np.load(ckpt) as z:
        first = z["leaf0"]
    changes, fragment = CRAFTED[case]
    if case == "nan leaf" and first.dtype.kind != "f":
        pytest.skip("the state's first leaf is not a float array")
    _rewrite(ckpt, **changes)
    with pytest.raises(RenderError) as e:
        render_passes(small, jaxmcv.MC(sampler="independent"), **_kw(ckpt))
    msg = str(e.value)
    assert msg.startswith(f"{ckpt}: ") and "delete it" in msg, msg
    assert fragment is None or fragment in msg, msg
    if case == "nan leaf":
        assert "NaN or infinite" in msg, msg


def test_another_estimators_checkpoint_is_another_render(small, tmp_path):
    """An MC checkpoint resumed as MCV (whose state has other arrays) names what differs, instead
    of calling the file truncated or corrupt."""
    ckpt = tmp_path / "c.partial.npz"
    render_passes(small, jaxmcv.MC(sampler="independent"), **_kw(ckpt))
    with pytest.raises(RenderError, match=r"belongs to another render \(the estimator or its options differ\)"):
        render_passes(small, jaxmcv.MCV(sampler="independent"), **_kw(ckpt))
    with pytest.raises(RenderError, match=r"another render \(the seed differ"):
        render_passes(small, jaxmcv.MC(sampler="independent"), **{**_kw(ckpt), "config": {"scene": "small", "seed": 3}})


# ------------------------------------------------------------------------------------------------
# Defect 12: a full disk is one line, and the old output set stays intact
# ------------------------------------------------------------------------------------------------

@contextlib.contextmanager
def full_tmpfs(folder: Path):
    """A 256 KiB tmpfs at `folder` (root and mount(2) needed, else the test skips), filled up."""
    folder.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(folder)], capture_output=True,
                       text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a small tmpfs here to fill it ({r.stderr.strip() or 'mount failed'})")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def _fill(folder: Path) -> None:
    with contextlib.suppress(OSError):   # the last write, or closing the file, finds the disk full
        with open(folder / "filler", "wb", buffering=0) as f:
            while True:
                f.write(b"\0" * 4096)


@pytest.mark.slow
def test_full_disk_outputs_and_checkpoints(tmp_path, cache):
    with full_tmpfs(tmp_path / "full") as full:
        out = full / "a.exr"
        r = jaxmcv_cli(cache, tmp_path, "render", *SCENE, "--spp", "4", "--out", out, "--quiet")
        assert r.returncode == 0, r.stderr
        before = io.check_outputs(full / "a.json")
        _fill(full)
        # the outputs on the full disk: one line; the earlier set is intact
        r = jaxmcv_cli(cache, tmp_path, "render", *SCENE, "--spp", "4", "--seed", "1", "--out", out, "--quiet")
        one_error(r, f"{out}: the outputs could not be written (No space left on device)",
                  "earlier output set there is intact")
        assert io.check_outputs(full / "a.json") == before
        # the checkpoint on the full disk, the outputs elsewhere: a warning, the render completes
        r = jaxmcv_cli(cache, tmp_path, "render", *SCENE, "--spp", "32", "--pass-spp", "8", "--checkpoint-every", "0",
                       "--checkpoint", full / "c.npz", "--out", tmp_path / "b.exr", "--quiet")
        assert r.returncode == 0, r.stderr
        assert r.stderr.count("the checkpoint could not be written (No space left on device)") == 1, r.stderr
        assert "Traceback" not in r.stderr
        assert io.check_outputs(tmp_path / "b.json")["spp"] == 32


def test_output_write_failure_in_process_keeps_the_checkpoint(tmp_path, monkeypatch, capsys):
    """The same without a tmpfs: the EXR writer fails as OpenEXR does on a full disk."""
    from jaxmcv import cli

    def full(*a, **k):
        raise RuntimeError("Failed to write pixel data to file a.exr: No space left on device")

    monkeypatch.setattr(io, "write_exr", full)
    out = tmp_path / "a.exr"
    code = cli.main(["render", "lit-plane:lights=4", "--resolution", "4x4", "--spp", "16", "--out", str(out),
                     "--quiet", "--no-compile-cache"])
    err = capsys.readouterr().err
    assert code == 2 and "the outputs could not be written (No space left on device)" in err, err
    assert not out.exists() and not out.with_suffix(".json").exists()


# ------------------------------------------------------------------------------------------------
# Defect 13: SIGTERM checkpoints and says so; a signal after the outputs is no traceback
# ------------------------------------------------------------------------------------------------

LONG = ["render", "lit-plane:lights=4", "--resolution", "4x4", "--spp", str(1 << 18), "--pass-spp", "16",
        "--checkpoint-every", "3", "--quiet"]


def _samples(ckpt: Path) -> int:
    with np.load(ckpt) as z:
        return json.loads(str(z["meta"]))["samples"]


def test_sigterm_saves_the_checkpoint_first(tmp_path, cache):
    """SIGTERM mid-render, right after its first periodic checkpoint (every 3 s; passes of a few
    ms): exit 143, one line naming the checkpoint, which now holds more passes than that one (it
    was written on the signal, not 3 s later)."""
    out = tmp_path / "a.exr"
    ckpt = Path(str(out) + ".partial.npz")
    proc = subprocess.Popen(_command() + LONG + ["--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env(cache))
    deadline = time.monotonic() + 240
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    first = _samples(ckpt)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, (proc.returncode, err)
    assert "Traceback" not in err and err.strip().count("\n") == 0, err
    assert err.startswith(f"jaxmcv: terminated (SIGTERM); re-run the same command to resume from its "
                          f"checkpoint {ckpt}"), err
    assert _samples(ckpt) > first and _samples(ckpt) % 16 == 0
    assert not out.exists()


@pytest.mark.parametrize("delay", [0.0, 0.3])
def test_a_signal_after_the_outputs_are_written_is_no_traceback(tmp_path, cache, delay):
    out = tmp_path / "a.exr"
    proc = subprocess.Popen(_command() + ["render", *SCENE, "--spp", "4", "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(cache))
    line = proc.stdout.readline()
    assert line.startswith("wrote "), line
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    rest, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, (proc.returncode, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    io.check_outputs(out.with_suffix(".json"))


@pytest.mark.parametrize("at", [0, 8])
def test_a_signal_during_a_pass_saves_or_finishes(small, tmp_path, monkeypatch, at):
    """SIGTERM inside the pass that starts at sample `at` (of 16, passes of 8), in-process under
    the CLI's handling: during the first pass the render stops after saving its checkpoint (8
    samples); during the last one it finishes (16 samples) instead of throwing the render away."""
    from jaxmcv import interrupt
    from jaxmcv.progressive import Passes

    step = Passes.step

    def step_then_signal(self, state, seed, start, total):
        out = step(self, state, seed, start, total)
        if start == at:
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(Passes, "step", step_then_signal)
    ckpt = tmp_path / "c.partial.npz"
    kw = dict(key=jax.random.key(0), spp=16, pass_spp=8, progress=False, checkpoint=ckpt, checkpoint_every=1000.0)
    with interrupt.handled():
        if at == 0:
            with pytest.raises(KeyboardInterrupt):
                render_passes(small, jaxmcv.MC(sampler="independent"), **kw)
            assert interrupt.signal_number() == signal.SIGTERM and _samples(ckpt) == 8
        else:
            assert render_passes(small, jaxmcv.MC(sampler="independent"), **kw).spp == 16
