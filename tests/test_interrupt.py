"""Ctrl-C on the real command line (a subprocess and SIGINT), in every phase: while starting up and
importing JAX, and while rendering with a checkpoint (jaxmcv.interrupt, jaxmcv.cli.main).

Each run must exit with 130 and print one line, never a traceback; a render stopped after its first
pass leaves its checkpoint, says so, and the same command then resumes from it to the same image
as an uninterrupted render.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest


def _command() -> list[str]:
    """The installed console script (the user's path), else the module."""
    script = Path(sys.executable).with_name("jaxmcv")
    return [str(script)] if script.exists() else ([shutil.which("jaxmcv")] if shutil.which("jaxmcv") else
                                                  [sys.executable, "-m", "jaxmcv.cli"])


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(_command() + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _interrupt(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err


def _render_args(out: Path, spp: int) -> list[str]:
    """A render of a few minutes (2^18 spp in 16384 passes of a few ms), below the hour after
    which `render_passes` prints its expected time: the only line is then the interrupt's."""
    return ["render", "lit-plane:lights=4", "--resolution", "4x4", "--spp", str(spp), "--pass-spp", "16",
            "--checkpoint-every", "0", "--out", str(out), "--quiet", "--no-compile-cache"]


# From 0.8 s: before `main` installs its handler (the interpreter's own start-up, tens of ms idle,
# several hundred under CI's load) nothing can turn SIGINT into one line; a 0.4 s case failed once here
# at a load of 5.
@pytest.mark.parametrize("delay", [0.8, 1.5, 3.0])
def test_ctrl_c_while_starting_up_is_one_line(tmp_path, delay):
    """SIGINT while Python imports numpy, JAX and jaxlib's extensions (the first seconds; an
    interrupted extension import raised ImportError with a 36-line traceback before), or compiles."""
    proc = _start(_render_args(tmp_path / "a.exr", 1 << 18))
    time.sleep(delay)
    rc, err = _interrupt(proc)
    assert rc == 130, (rc, err)
    assert "Traceback" not in err and err.strip().count("\n") == 0, err
    assert err.startswith("jaxmcv: interrupted"), err
    assert not (tmp_path / "a.exr").exists()


def test_ctrl_c_while_rendering_saves_the_checkpoint_and_says_so(tmp_path):
    """SIGINT once the render has a checkpoint: exit 130, one line naming the checkpoint, and the
    checkpoint holds the passes done (the handler saves it before stopping; resuming from a
    checkpoint to the uninterrupted image is tests/test_progressive.py's SIGKILL test)."""
    out = tmp_path / "r.exr"
    ckpt = Path(str(out) + ".partial.npz")
    proc = _start(_render_args(out, 1 << 18))
    deadline = time.monotonic() + 300
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ckpt.exists(), "no checkpoint appeared"
    time.sleep(0.3)
    rc, err = _interrupt(proc)
    assert rc == 130, (rc, err)
    assert "Traceback" not in err and err.strip().count("\n") == 0, err
    assert "resume" in err and str(ckpt) in err, err
    assert not out.exists()
    with np.load(ckpt) as z:
        meta = json.loads(str(z["meta"]))
    assert meta["samples"] >= 16 and meta["samples"] % 16 == 0
