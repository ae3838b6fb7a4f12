"""EXR/PNG/JSON files (atomic writes, round trips) and the error metrics."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from jaxmcv import io, metrics
from jaxmcv.errors import RenderError


def test_exr_round_trip_is_exact_float32(tmp_path):
    img = np.random.default_rng(0).lognormal(size=(7, 5, 3)).astype(np.float32) * 1e3
    path = tmp_path / "a.exr"
    io.write_exr(path, img, channels={"variance": img[..., 0] ** 2})
    np.testing.assert_array_equal(io.read_exr(path), img)
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]  # no temporary left behind


def test_png_and_json(tmp_path):
    io.write_png(tmp_path / "a.png", np.full((4, 6, 3), 0.5))
    from PIL import Image

    px = np.asarray(Image.open(tmp_path / "a.png"))
    assert px.shape == (4, 6, 3) and px[0, 0, 0] == round(255 * (1.055 * 0.5 ** (1 / 2.4) - 0.055))
    io.write_json(tmp_path / "a.json", {"spp": 4})
    assert json.loads((tmp_path / "a.json").read_text()) == {"spp": 4}


def test_unwritable_path_is_a_clear_error(tmp_path):
    with pytest.raises(RenderError, match="does not exist"):
        io.write_exr(tmp_path / "missing" / "a.exr", np.zeros((2, 2, 3)))
    (tmp_path / "file").write_text("")
    with pytest.raises(RenderError, match="does not exist"):
        io.write_exr(tmp_path / "file" / "a.exr", np.zeros((2, 2, 3)))
    with pytest.raises(RenderError, match="cannot write"):  # even root cannot create files in /proc
        io.write_json("/proc/a.json", {})
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o500)
    try:
        if os.access(ro, os.W_OK):  # root ignores permissions
            pytest.skip("running as root: a read-only folder is still writable")
        with pytest.raises(RenderError, match="not writable"):
            io.write_png(ro / "a.png", np.zeros((2, 2, 3)))
    finally:
        os.chmod(ro, 0o700)


def test_interrupted_write_leaves_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.json"
    io.write_json(path, {"v": 1})

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(io.json, "dumps", boom)
    with pytest.raises(KeyboardInterrupt):
        io.write_json(path, {"v": 2})
    assert json.loads(path.read_text()) == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_bad_image_shape():
    with pytest.raises(RenderError, match=r"\(H, W, 3\)"):
        io._as_image(np.zeros((2, 2, 4)), "x.exr")


def test_relmse_definition():
    ref = np.array([[[0.0, 1.0, 2.0]]])
    test = np.array([[[0.1, 1.0, 1.0]]])
    expected = np.mean([0.01 / 0.01, 0.0, 1.0 / 4.01])
    np.testing.assert_allclose(metrics.relmse(test, ref), expected, rtol=1e-6)
    np.testing.assert_allclose(metrics.mse(test, ref), np.mean([0.01, 0, 1]), rtol=1e-6)
    np.testing.assert_allclose(metrics.efficiency(0.5, 4.0), 0.5)
    with pytest.raises(ValueError, match="shape"):
        metrics.relmse(np.zeros((2, 2, 3)), np.zeros((2, 3, 3)))
