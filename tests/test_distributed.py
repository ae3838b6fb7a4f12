"""A render over two processes on this host (`jaxmcv render --distributed`, `jax.distributed` with
gloo CPU collectives): each process renders its share of the tiles, process 0 writes the outputs,
and the image is bit-identical to one process's render of the same key."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxmcv import io
from jaxmcv.cli import main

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
