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


def _write_set(folder, value, fail_after_stage=False):
    with io.OutputSet(folder / "a.json") as out:
        io.write_exr(out.stage(folder / "a.exr"), np.full((2, 3, 3), value, np.float32), atomic=False)
        io.write_png(out.stage(folder / "a.png"), np.full((2, 3, 3), value), atomic=False)
        if fail_after_stage:
            raise KeyboardInterrupt
        out.commit({"value": value})


def test_output_set_names_its_files_and_is_checked(tmp_path):
    _write_set(tmp_path, 0.25)
    meta = io.check_outputs(tmp_path / "a.json")
    assert meta["value"] == 0.25 and sorted(meta["files"]) == ["a.exr", "a.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.json", "a.png"]
    # An EXR from another render beside this JSON (what a kill between renames used to leave).
    io.write_exr(tmp_path / "a.exr", np.full((2, 3, 3), 0.5, np.float32))
    with pytest.raises(RenderError, match=r"a\.exr: does not match .*a\.json"):
        io.check_outputs(tmp_path / "a.json")
    _write_set(tmp_path, 0.25)
    (tmp_path / "a.png").unlink()
    with pytest.raises(RenderError, match=r"a\.png: missing"):
        io.check_outputs(tmp_path / "a.json")
    with pytest.raises(RenderError, match="no such sidecar"):
        io.check_outputs(tmp_path / "b.json")


def test_output_set_interrupted_before_commit_keeps_the_old_set(tmp_path):
    _write_set(tmp_path, 0.25)
    with pytest.raises(KeyboardInterrupt):
        _write_set(tmp_path, 0.75, fail_after_stage=True)
    assert io.check_outputs(tmp_path / "a.json")["value"] == 0.25
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.json", "a.png"]


def test_stale_temporaries_are_removed_and_modes_follow_the_umask(tmp_path):
    stale = tmp_path / f".a.exr{io.TMP_TAG}abc123.exr"  # what a SIGKILL mid-write leaves
    stale.write_bytes(b"")
    other = tmp_path / ".b.exr.unrelated"  # not ours: kept
    other.write_bytes(b"")
    old = os.umask(0o022)
    try:
        _write_set(tmp_path, 0.25)
        io.write_json(tmp_path / "b.json", {})
    finally:
        os.umask(old)
    assert not stale.exists() and other.exists()
    for name in ("a.exr", "a.png", "a.json", "b.json"):  # mkstemp's 0600 was the old mode
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name


_WRITER = r"""
import os, signal, sys, time, types, warnings
import numpy as np
warnings.filterwarnings("ignore", message="os.fork")  # the forked writers use no JAX threads
from jaxmcv import MC, cli   # imported once here; each forked writer starts with it loaded
out, seed = sys.argv[1], int(sys.argv[2])
rng = np.random.default_rng(seed)
for kill in range(20):
    pid = os.fork()
    if pid == 0:  # the writer: a render's write window, over and over, each set a different image
        os.dup2(os.open(os.devnull, os.O_WRONLY), 1)  # its "wrote ..." lines, cut by the kill, must not
                                                      # run into the server's "killed"
        cli._check_writable(out)  # as a render does first: removes a killed writer's temporaries
        scene = types.SimpleNamespace(resolution=(8, 4), tracer="jax",  # all diffuse: mis="auto" is "none"
                                      materials=types.SimpleNamespace(kinds=(0,)))
        for i in range(1_000_000):
            rgb = np.full((4, 8, 3), float(i), np.float32)
            report = types.SimpleNamespace(rgb=rgb, variance=rgb, stats={"num_clusters": rgb[..., 0]}, spp=i,
                                           passes=1, seconds=1.0, compile_seconds=0.0, state_bytes=0)
            cli._write_outputs(types.SimpleNamespace(out=out, scene="s", seed=0), scene, MC(), report)
    time.sleep(rng.uniform(0.2, 1.0))
    os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    print("killed", flush=True)
    sys.stdin.readline()  # the test has checked the files
"""


@pytest.mark.slow
def test_sigkill_in_the_write_window_never_leaves_a_mismatched_set(tmp_path):
    """20 SIGKILLs at random moments of the CLI's output writing: after each, a JSON that exists
    names the EXR, PNG and CV map beside it by hash, and describes the EXR's image."""
    import subprocess
    import sys

    out = tmp_path / "r.exr"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(out), "12"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    complete = 0
    try:
        for _ in range(20):
            line = proc.stdout.readline()
            assert line.strip() == "killed", f"the writer process ended early: {line!r}"
            if (tmp_path / "r.json").exists():
                meta = io.check_outputs(tmp_path / "r.json")
                assert sorted(meta["files"]) == ["r.cvs.png", "r.exr", "r.png"]
                assert io.read_exr(out)[0, 0, 0] == meta["spp"] == meta["mean_rgb"][0]
                complete += 1
            proc.stdin.write("\n")
            proc.stdin.flush()
    finally:
        proc.kill()
        proc.wait()
    # Between the old JSON's removal and the new one's rename no JSON exists (an incomplete set), and
    # the first set of each writer takes a while; at least some kills must find a set, or nothing ran.
    assert complete >= 5
    stale = [p.name for p in tmp_path.iterdir() if io.TMP_TAG in p.name]  # often the last kill's
    subprocess.run([sys.executable, "-c", "import sys; from jaxmcv import cli; cli._check_writable(sys.argv[1])",
                    str(out)], check=True)
    assert not [p.name for p in tmp_path.iterdir() if io.TMP_TAG in p.name], stale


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


# --------------------------------------------------------------------------------------------
# what sees outliers


def test_relative_squared_error_is_the_relmse_per_pixel():
    ref = np.array([[[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]]])
    test = np.array([[[0.1, 1.0, 1.0], [1.0, 1.0, 1.0]]])
    e = metrics.relative_squared_error(test, ref)
    assert e.shape == (1, 2) and e.dtype == np.float64
    np.testing.assert_allclose(e, [[np.mean([0.01 / 0.01, 0.0, 1.0 / 4.01]), 0.0]], rtol=1e-12)
    assert e.mean() == pytest.approx(float(metrics.relmse(test, ref)), rel=1e-6)
    with pytest.raises(ValueError, match="shape"):
        metrics.relative_squared_error(np.zeros((2, 2, 3)), np.zeros((2, 3, 3)))


@pytest.mark.parametrize("n, k", [(1, 1), (16, 1), (999, 1), (1000, 1), (1001, 2), (2304, 3), (128 * 128, 17),
                                  (10**6, 1000), (10**6 + 1, 1001)])
def test_worst_count_is_the_ceiling_of_a_thousandth(n, k):
    assert metrics.worst_count(n) == k


def test_a_single_outlier_holds_a_known_share():
    """99 pixels with e = 1 and one with e = 101: the worst holds 101 / 200; 0.1% of 100 pixels is
    one pixel, so the worst 0.1% holds the same, and the trimmed relMSE is the other pixels' 1."""
    e = np.ones((10, 10))
    e[3, 4] = 101.0
    o = metrics.outliers_of_map(e)
    assert o == (2.0, 101 / 200, 101 / 200, 1.0, 1)
    assert o.as_dict() == {"relmse": 2.0, "worst_pixel_share": 0.505, "worst_share": 0.505, "trimmed_relmse": 1.0,
                           "worst_count": 1}
    assert metrics.worst_pixel_share(e) == metrics.worst_share(e) == 0.505 and metrics.trimmed_relmse(e) == 1.0
    assert metrics.worst_pixels(e, 2) == [(4, 3, 101.0, 0.505), (0, 0, 1.0, 0.005)]  # (x, y, e, share)
    # the same through images: one channel off by 10 where the reference is 1 (e = 100 / 3 / (1 + ε))
    ref = np.full((10, 10, 3), 1.0)
    test = ref.copy()
    test[3, 4, 0] += 10.0
    o = metrics.outliers(test, ref)
    assert o.worst_pixel_share == 1.0 and o.trimmed_relmse == 0.0
    assert o.relmse == pytest.approx(float(metrics.relmse(test, ref)), rel=1e-6)
    assert o.relmse == pytest.approx(100 / 3 / (1 + metrics.EPSILON) / 100)


def test_ties_and_a_larger_image():
    # two pixels tie for the worst: the worst pixel holds one of them, not both
    e = np.array([[4.0, 4.0], [1.0, 1.0]])
    o = metrics.outliers_of_map(e)
    assert o.worst_pixel_share == 0.4 and o.worst_share == 0.4 and o.trimmed_relmse == pytest.approx(2.0)
    assert [p[:2] for p in metrics.worst_pixels(e, 2)] == [(0, 0), (1, 0)]  # ties in row-major order
    # 2304 pixels (48 x 48): k = 3; the three worst 10, 9, 9 (a tie at the cut), the rest 0.5
    e = np.full((48, 48), 0.5)
    e[0, 0], e[5, 7], e[40, 2], e[47, 47] = 10.0, 9.0, 9.0, 0.5
    total = 10 + 9 + 9 + 0.5 * (2304 - 3)
    o = metrics.outliers_of_map(e)
    assert o.worst_count == 3 and o.relmse == pytest.approx(total / 2304)
    assert o.worst_pixel_share == pytest.approx(10 / total) and o.worst_share == pytest.approx(28 / total)
    assert o.trimmed_relmse == pytest.approx(0.5)
    e[47, 47] = 9.0  # now three pixels tie at 9 for two places: the same figures whichever is dropped
    o2 = metrics.outliers_of_map(e)
    assert o2.worst_share == pytest.approx(28 / (total + 8.5))
    assert o2.trimmed_relmse == pytest.approx((0.5 * 2300 + 9) / 2301)


def test_outliers_of_degenerate_maps():
    assert all(np.isnan(x) for x in metrics.outliers_of_map(np.zeros((3, 3)))[1:3])  # a perfect image: no shares
    assert metrics.outliers_of_map(np.zeros((3, 3))).trimmed_relmse == 0.0
    one = metrics.outliers_of_map(np.array([[2.0]]))
    assert one.worst_pixel_share == 1.0 and np.isnan(one.trimmed_relmse)  # N = k: nothing left
    e = np.ones((4, 4))
    e[1, 1] = np.nan  # a non-finite pixel counts as the worst: no shares, the trimmed figure is finite
    o = metrics.outliers_of_map(e)
    assert np.isnan(o.relmse) and np.isnan(o.worst_pixel_share) and o.trimmed_relmse == 1.0
    assert metrics.worst_pixels(e, 1)[0][:2] == (1, 1)
    with pytest.raises(ValueError, match="no pixels"):
        metrics.outliers_of_map(np.zeros((0, 3)))
