"""A render over two processes on this host (`jaxmcv render --distributed`, `jax.distributed` with
gloo CPU collectives): each process renders its share of the tiles, process 0 writes the outputs,
and the image is bit-identical to one process's render of the same key."""

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxmcv import io
from jaxmcv.cli import main
from conftest import fast_compile_env

ARGS = ["render", "cornell-box:lights=40", "--resolution", "6x6", "--spp", "24", "--pass-spp", "8",
        "--estimator", "mcv", "--seed", "5", "--quiet"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_render_the_one_process_image(tmp_path, capsys):
    (tmp_path / "p0").mkdir()
    (tmp_path / "p1").mkdir()
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-m", "jaxmcv", *ARGS, "--out", str(tmp_path / f"p{i}" / "x.exr"),
                               "--distributed", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                               "--process-id", str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    assert "rendering on 2 cpu devices of 2 processes" in outs[0][1]
    assert (tmp_path / "p0" / "x.exr").exists() and not (tmp_path / "p1" / "x.exr").exists()  # process 0 writes

    assert main([*ARGS, "--out", str(tmp_path / "one.exr")]) == 0
    np.testing.assert_array_equal(io.read_exr(tmp_path / "p0" / "x.exr"), io.read_exr(tmp_path / "one.exr"))


def test_distributed_options_need_distributed(tmp_path, capsys):
    assert main([*ARGS, "--out", str(tmp_path / "x.exr"), "--process-id", "1"]) == 2
    assert "need --distributed" in capsys.readouterr().err
    assert main([*ARGS, "--order", "auto", "--out", str(tmp_path / "x.exr"), "--distributed"]) == 2
    assert "--order" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [["--num-processes", "0"]])
def test_bad_process_counts_are_argparse_errors(bad, tmp_path):
    with pytest.raises(SystemExit):
        main([*ARGS, "--out", str(tmp_path / "x.exr"), "--distributed", *bad])


def test_importing_jaxmcv_starts_no_backend():
    """`jax.distributed.initialize` must come before any JAX backend starts, so no jaxmcv module may
    make a device array when it is imported (the luminance weights once did)."""
    code = ("import jaxmcv.cli, jaxmcv.estimators, jaxmcv.progressive, jaxmcv.scene, jaxmcv.tuning, jaxmcv.compare\n"
            "from jax._src import xla_bridge\n"
            "print('started' if xla_bridge._backends else 'none')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "none", r.stderr[-2000:]


# -- waits and failures (issue 29, defects 7-9): one line on stderr, never a native stack ----------

_SCRIPT = Path(sys.executable).parent / "jaxmcv"   # the console script beside this interpreter
_JAXMCV = str(_SCRIPT) if _SCRIPT.exists() else shutil.which("jaxmcv")
SMALL = ["render", "cornell-box", "--resolution", "8x8", "--estimator", "mc", "--quiet"]
NATIVE = ("Traceback", "Check failure", "*** ", "SIGABRT", "terminate called")
FATAL_LOG = re.compile(r"^F\d{4} \d\d:\d\d", re.M)   # absl's LOG(FATAL) line, before its stack


def _jaxmcv(*args, **kw):
    """The installed console script, as a user runs it."""
    if _JAXMCV is None:
        pytest.skip("the jaxmcv console script is not installed")
    # fault tests: their checks are messages and exit codes, so the faster-compiling emitters do
    return subprocess.Popen([_JAXMCV, *args], env=fast_compile_env(JAX_PLATFORMS="cpu"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def _one_error_line(err: str) -> str:
    assert not [s for s in NATIVE if s in err] and not FATAL_LOG.search(err), err[-3000:]
    lines = [line for line in err.splitlines() if line.startswith("jaxmcv: error:")]
    assert len(lines) == 1, err[-3000:]
    return lines[0]


@pytest.mark.parametrize("process_id", [1, 0])
def test_a_process_left_alone_says_what_it_waits_for_and_stops_at_the_timeout(process_id, tmp_path):
    """Defect 7: process 1 whose coordinator never comes (and process 0 whose peer never comes)
    waited 300 s in silence and died by SIGABRT with a C++ stack."""
    port = _free_port()
    t = time.perf_counter()
    p = _jaxmcv(*SMALL, "--spp", "8", "--out", str(tmp_path / "x.exr"), "--distributed", "--coordinator",
                f"localhost:{port}", "--num-processes", "2", "--process-id", str(process_id),
                "--distributed-timeout", "3")
    _, err = p.communicate(timeout=300)
    took = time.perf_counter() - t
    assert p.returncode == 2, err[-3000:]
    line = _one_error_line(err)
    if process_id == 1:
        assert (f"jaxmcv: process 1 of 2 waiting for the coordinator at localhost:{port} (up to 3 s, "
                "--distributed-timeout)") in err
        assert f"process 1 of 2: no coordinator answered at localhost:{port} within 3 s" in line
    else:
        assert f"jaxmcv: process 0 of 2 waiting for the other 1 process to join at localhost:{port}" in err
        assert f"process 0 of 2: not every process joined at localhost:{port} within 3 s" in line
    assert took < 120   # start-up, then 3 s (not JAX's 300)


@pytest.mark.slow
def test_a_killed_process_stops_the_other_with_one_line_naming_it_and_the_checkpoint(tmp_path):
    """Defect 8: when one process died, the other stalled about 86 s and aborted with a native stack
    ("Task 1 heartbeat timeout")."""
    port, out = _free_port(), tmp_path / "x.exr"
    ckpt = Path(str(out) + ".partial.npz")
    procs = [_jaxmcv(*SMALL, "--time", "600", "--pass-spp", "8", "--checkpoint-every", "0", "--out", str(out),
                     "--distributed", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                     "--process-id", str(i), "--distributed-timeout", "20") for i in range(2)]
    try:
        deadline = time.monotonic() + 300
        while not ckpt.exists():   # a pass or more rendered by both, a checkpoint written
            assert time.monotonic() < deadline and procs[0].poll() is None and procs[1].poll() is None, \
                procs[0].stderr.read() if procs[0].poll() is not None else "no checkpoint"
            time.sleep(0.2)
        time.sleep(1.0)
        procs[1].kill()
        killed = time.perf_counter()
        _, err = procs[0].communicate(timeout=120)
        took = time.perf_counter() - killed
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert procs[0].returncode == 2, err[-3000:]
    line = _one_error_line(err)
    assert line.startswith("jaxmcv: error: process 0 of 2: ") and "process 1" in line.removeprefix(
        "jaxmcv: error: process 0 of 2: "), line
    assert f"resume from the checkpoint {ckpt}" in line and ckpt.exists()
    assert took < 20 + 30   # at once (gloo reports the closed connection) or at --distributed-timeout


@pytest.mark.parametrize("bad", ["garbage", "localhost:99999", "localhost:0", "localhost:", ":1234"])
def test_coordinator_must_be_host_and_port(bad, tmp_path):
    """Defect 9: `--coordinator garbage` gave an IndexError traceback from inside jax.distributed,
    and port 99999 was accepted."""
    p = _jaxmcv(*SMALL, "--spp", "8", "--out", str(tmp_path / "x.exr"), "--distributed", "--coordinator", bad,
                "--num-processes", "2", "--process-id", "1")
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2 and "Traceback" not in err, err[-3000:]
    assert f"argument --coordinator: expected HOST:PORT with a PORT 1 .. 65535, e.g. localhost:1234, got {bad!r}" in err


def test_initialize_checks_its_arguments_before_jax(monkeypatch):
    """The same for Python callers (a RenderError), before anything reaches jax.distributed."""
    from jaxmcv import distributed
    from jaxmcv.errors import RenderError

    with pytest.raises(RenderError, match=r"--coordinator: expected HOST:PORT .* got 'garbage'"):
        distributed.initialize("garbage", 2, 1)
    with pytest.raises(RenderError, match=r"--coordinator: .* got 'localhost:99999'"):
        distributed.initialize("localhost:99999", 2, 1)
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "nohost")
    with pytest.raises(RenderError, match=r"JAX_COORDINATOR_ADDRESS: .* got 'nohost'"):
        distributed.initialize(None, 2, 1)
    for bad in (0, -1, float("inf"), float("nan"), "10", 1e6):
        with pytest.raises(RenderError, match=r"--distributed-timeout"):
            distributed.initialize("localhost:1234", 2, 1, timeout=bad)
