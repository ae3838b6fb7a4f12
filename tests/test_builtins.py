"""Tests of jaxmcv.scene._builtins: cornell-box, veach-mis, lit-plane and the spec parser."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxmcv.errors import SceneError
from jaxmcv.scene._builtins import (
    BUILTINS, CORNELL_L, CORNELL_POWER, MAX_LIGHTS, load_builtin, luminance, parse_spec, triangle_power,
)


def from_spec(spec: str):
    name, options = parse_spec(spec)
    return load_builtin(name, **options)


def emitters(scene):
    """(tris (N, 3, 3), L (N, 3)) of all emissive triangles."""
    tris, L = [], []
    for m in scene.meshes:
        if m.emission is not None:
            t = np.asarray(m.positions)[np.asarray(m.indices)]
            tris.append(t)
            L.append(np.broadcast_to(m.emission, (len(t), 3)))
    if not tris:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.concatenate(tris), np.concatenate(L)


def n_lights(scene) -> int:
    return len(emitters(scene)[0]) + sum(s.emission is not None for s in scene.spheres + scene.disks)


def unit_normals(tris):
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def to_camera(cam, p):
    w2c = np.linalg.inv(cam.camera_to_world)
    return np.asarray(p, float) @ w2c[:3, :3].T + w2c[:3, 3]


def in_view(cam, p) -> np.ndarray:
    """Whether world points p (N, 3) are inside the camera frustum (fov on the shorter axis)."""
    pc = to_camera(cam, p)
    W, H = cam.resolution
    t = math.tan(math.radians(cam.fov) / 2)
    tx, ty = (t * W / H, t) if W >= H else (t, t * H / W)
    return (pc[:, 2] > 0) & (np.abs(pc[:, 0] / pc[:, 2]) <= tx) & (np.abs(pc[:, 1] / pc[:, 2]) <= ty)


# ------------------------------------------------------------------------------- light counts


def test_classic_cornell_box():
    s = load_builtin("cornell-box")
    tris, L = emitters(s)
    assert n_lights(s) == 2 and s.spheres == [] and s.disks == []
    np.testing.assert_array_equal(L, [CORNELL_L] * 2)
    np.testing.assert_allclose(unit_normals(tris), [[0, -1, 0]] * 2, atol=1e-12)
    np.testing.assert_allclose(tris[..., 1], 1.98)
    np.testing.assert_allclose(triangle_power(tris, L).sum(), CORNELL_POWER)
    np.testing.assert_allclose(CORNELL_POWER, math.pi * 0.47 * 0.38 * luminance(CORNELL_L))
    assert s.camera.fov == 19.5 and s.camera.resolution == (256, 256)
    by_name = {s.materials[m.material].name: m for m in s.meshes}
    assert by_name["LeftWall"].positions[:, 0].tolist() == [-1] * 4
    assert s.materials[by_name["LeftWall"].material].reflectance == (0.63, 0.065, 0.05)
    for box, h in (("ShortBox", 0.6), ("TallBox", 1.2)):
        m = by_name[box]
        t = m.positions[m.indices]
        assert len(m.indices) == 12 and m.positions[:, 1].max() == h
        outward = (t.mean(axis=1) - m.positions.mean(axis=0))
        assert np.all(np.einsum("ij,ij->i", unit_normals(t), outward) > 0)


def test_cornell_camera_is_the_files_and_not_mirrored():
    cam = load_builtin("cornell-box").camera
    np.testing.assert_allclose(cam.camera_to_world[:3, 3], [0, 1, 6.8])
    # the file's world-to-camera Transform, column-major
    w2c = np.array([1, -0, -0, -0, -0, 1, -0, -0, -0, -0, -1, -0, -0, -1, 6.8, 1.0]).reshape(4, 4).T
    np.testing.assert_allclose(np.linalg.inv(cam.camera_to_world), w2c, atol=1e-12)
    red, green = to_camera(cam, [[-1, 1, 0], [1, 1, 0]])
    assert red[0] < 0 < green[0]  # red wall on the left of the image
    assert in_view(cam, [[x, y, -1] for x in (-1, 1) for y in (0, 2)]).all()  # back wall corners


@pytest.mark.parametrize("n", [2, 3, 50, 1494])
def test_cornell_many_lights(n):
    s = load_builtin("cornell-box", lights=n, seed=7)
    tris, L = emitters(s)
    assert n_lights(s) == n == len(tris)
    np.testing.assert_allclose(triangle_power(tris, L).sum(), CORNELL_POWER, rtol=1e-12)
    assert np.all(L >= 0) and np.all(np.isfinite(L))
    # inside the box, on the ceiling or the upper halves of the walls
    assert np.all(np.abs(tris[..., 0]) < 1) and np.all(np.abs(tris[..., 2]) < 1)
    assert np.all(tris[..., 1] >= 1) and np.all(tris[..., 1] < 2)
    # the boxes are kept (they cast shadows)
    names = {s.materials[m.material].name for m in s.meshes}
    assert {"ShortBox", "TallBox", "Ceiling", "LeftWall"} <= names


def test_cornell_emitters_face_into_the_box_and_sit_off_the_walls():
    tris, _ = emitters(load_builtin("cornell-box", lights=1494, seed=3))
    n = unit_normals(tris)
    c = tris.mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", n, np.array([0, 1, 0]) - c) > 0)  # towards the box centre
    axis = np.argmax(np.abs(n), axis=1)
    np.testing.assert_allclose(np.abs(n[np.arange(len(n)), axis]), 1, atol=1e-12)  # axis-aligned
    # the wall plane each emitter lies on: distance 1e-3 (no z-fighting), not 0
    wall = np.where(axis == 1, 2.0, 1.0)
    dist = wall - np.abs(c[np.arange(len(c)), axis])
    np.testing.assert_allclose(dist, 1e-3, atol=1e-12)
    counts = np.bincount(axis * 2 + (c[np.arange(len(c)), axis] > 0), minlength=6)
    assert counts[3] > counts[0] > 0 and counts[1] > 0 and counts[4] > 0  # ceiling, both walls, back wall
    # no two emitters on the same wall overlap: their circumcircles are disjoint
    r = np.linalg.norm(tris[:, 0] - c, axis=1)
    group = axis * 2 + (c[np.arange(len(c)), axis] > 0)
    for g in np.unique(group):
        cg, rg = c[group == g], r[group == g]
        d, _ = cKDTree(cg).query(cg, k=2)
        assert np.all(d[:, 1] >= rg + rg.max() - 1e-12)


def test_cornell_colours_and_powers_spread():
    tris, L = emitters(load_builtin("cornell-box", lights=1494, seed=1))
    p = triangle_power(tris, L)
    assert 30 < p.max() / p.min() <= 100.0 + 1e-9  # two decades, log-uniform
    chroma = (L.max(axis=1) - L.min(axis=1)) / L.max(axis=1)  # HSV saturation
    assert chroma.min() >= 0.5 - 1e-12 and chroma.max() <= 0.9 + 1e-12
    assert len(np.unique(np.argmax(L, axis=1))) == 3  # every hue family occurs


def test_veach_mis():
    s = load_builtin("veach-mis")
    assert n_lights(s) == 5 and len(s.spheres) == 5 and len(emitters(s)[0]) == 0
    rad = sorted(s.spheres, key=lambda sp: sp.center[0])
    assert [sp.radius for sp in rad] == [0.03333, 0.1, 0.3, 0.9, 0.5]
    assert rad[-1].emission == (800.0,) * 3
    plates = [m for m in s.materials if m.name.startswith("plate")]
    assert [m.kind for m in plates] == ["coateddiffuse"] * 4
    assert [m.alpha[0] for m in plates] == [0.005, 0.02, 0.05, 0.1]
    assert all(m.eta == (2.0,) * 3 and m.reflectance == (0.07, 0.09, 0.13) for m in plates)
    assert [m.reflectance for m in s.materials if m.name == "floor"] == [(0.4, 0.4, 0.4)]
    cam = s.camera
    assert cam.fov == 28.0 and cam.resolution == (384, 256)
    np.testing.assert_allclose(cam.camera_to_world[:3, 3], [0, 2, 15])
    # the big dim light at x = +3.75 on the right of the image, the tiny bright one on the left
    big, tiny = to_camera(cam, [[3.75, 0, 0], [-3.75, 0, 0]])
    assert big[0] > 0 > tiny[0]
    assert in_view(cam, [sp.center for sp in s.spheres[1:]]).all()
    plate_meshes = [m for m in s.meshes if s.materials[m.material].name.startswith("plate")]
    assert len(plate_meshes) == 4 and all(in_view(cam, m.positions.mean(axis=0, keepdims=True)) for m in plate_meshes)


@pytest.mark.parametrize("n", [1, 7, 1000, 100_000])
def test_lit_plane_counts_and_power(n):
    t0 = time.perf_counter()
    s = load_builtin("lit-plane", lights=n, seed=5, power=12.5)
    assert time.perf_counter() - t0 < 5.0
    tris, L = emitters(s)
    assert n_lights(s) == n
    np.testing.assert_allclose(triangle_power(tris, L).sum(), 12.5, rtol=1e-9)
    np.testing.assert_allclose(unit_normals(tris), np.broadcast_to([0, -1, 0], (n, 3)), atol=1e-9)  # face down
    np.testing.assert_allclose(tris[..., 1], 2.0)
    assert np.all(np.abs(tris[..., [0, 2]]) <= 1)
    c = tris.mean(axis=1)
    if n > 1:
        r = np.linalg.norm(tris[:, 0] - c, axis=1).max()
        d, _ = cKDTree(c).query(c, k=2)
        assert d[:, 1].min() >= 2 * r - 1e-9  # no overlaps


@pytest.mark.parametrize("n", [1, 64, 201])
def test_lamp_panel_touches_its_receivers(n):
    """lamp-panel: n triangle emitters tiling one panel (no gaps, no overlaps: their areas sum to
    the panel's), facing +z, the given power; the shelf touches its lower edge, the side wall its
    right edge, and the back wall lies 1e-3 behind it (its plane)."""
    from jaxmcv.scene._builtins import LAMP_PANEL_GAP, PANEL_X, PANEL_Y0, PANEL_Y1

    s = load_builtin("lamp-panel", lights=n, power=7.0)
    tris, L = emitters(s)
    assert n_lights(s) == n
    # float64 sums of a few hundred terms: rounding near 1e-14, so 1e-9 only absorbs the order of summation
    np.testing.assert_allclose(triangle_power(tris, L).sum(), 7.0, rtol=1e-9)
    np.testing.assert_allclose(unit_normals(tris), np.broadcast_to([0, 0, 1], (n, 3)), atol=1e-9)
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1).sum()
    if n % 2 == 0 and n > 1:   # whole cells: the panel exactly
        np.testing.assert_allclose(area, 2 * PANEL_X * (PANEL_Y1 - PANEL_Y0), rtol=1e-9)   # float64, as above
    np.testing.assert_allclose(tris[..., 2], -1 + LAMP_PANEL_GAP)
    assert tris[..., 1].min() == pytest.approx(PANEL_Y0) and tris[..., 0].max() <= PANEL_X + 1e-12
    names = {s.materials[m.material].name: m for m in s.meshes}
    shelf, side = names["shelf"].positions, s.meshes[2].positions
    np.testing.assert_allclose(shelf[:, 1], PANEL_Y0)          # the shelf's plane holds the lower edge
    np.testing.assert_allclose(side[:, 0], PANEL_X)            # the side wall's plane holds the right edge
    assert in_view(s.camera, tris.mean(axis=1)).any()


@pytest.mark.parametrize("W, H", [(64, 48), (48, 64), (256, 256)])
def test_lit_plane_camera_sees_only_the_plane(W, H):
    cam = load_builtin("lit-plane", resolution=(W, H)).camera
    assert cam.resolution == (W, H)
    t = math.tan(math.radians(cam.fov) / 2)
    tx, ty = (t * W / H, t) if W >= H else (t, t * H / W)
    M = cam.camera_to_world
    eye = M[:3, 3]
    for sx in (-1, 1):
        for sy in (-1, 1):
            d = M[:3, :3] @ np.array([sx * tx, sy * ty, 1.0])
            assert d[1] < 0  # every ray goes down, below the lights
            hit = eye + d * (-eye[1] / d[1])
            assert np.all(np.abs(hit[[0, 2]]) < 1)
    assert eye[1] < 2.0
    np.testing.assert_allclose(M[:3, 0], [1, 0, 0], atol=1e-12)


# ------------------------------------------------------------------------------- seeds


@pytest.mark.parametrize("name, n", [("cornell-box", 200), ("lit-plane", 300)])
def test_seed_determinism(name, n):
    a, b = (emitters(load_builtin(name, lights=n, seed=11)) for _ in range(2))
    c = emitters(load_builtin(name, lights=n, seed=12))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[0], c[0])


def test_every_builtin_takes_resolution_and_seed():
    for name in BUILTINS:
        s = load_builtin(name, resolution=(40, 30), seed=2)
        assert s.camera.resolution == (40, 30) and s.name == name and s.source.startswith(name)


# ------------------------------------------------------------------------------- specs, errors


def test_parse_spec():
    assert parse_spec("cornell-box:lights=1494,seed=3") == ("cornell-box", {"lights": 1494, "seed": 3})
    assert parse_spec("veach-mis") == ("veach-mis", {})
    name, o = parse_spec("x:a=2.5,b=true,c=512x256,d=(1,2),e=abc,f=-3,g=1e5")
    assert name == "x" and o == {"a": 2.5, "b": True, "c": (512, 256), "d": (1, 2), "e": "abc", "f": -3, "g": 1e5}
    with pytest.raises(SceneError, match="key=value"):
        parse_spec("cornell-box:lights")
    with pytest.raises(SceneError, match="twice"):
        parse_spec("cornell-box:lights=2,lights=3")


def test_options_from_strings():
    s = from_spec("cornell-box:lights=1494,seed=3,resolution=128x96")
    assert n_lights(s) == 1494 and s.camera.resolution == (128, 96)
    s2 = load_builtin("cornell-box", lights="1494", seed="3", resolution="128x96")
    np.testing.assert_array_equal(emitters(s)[0], emitters(s2)[0])
    assert n_lights(load_builtin("lit-plane", lights=1e3)) == 1000


def test_unknown_builtin_lists_choices():
    with pytest.raises(SceneError) as e:
        load_builtin("cornel-box")
    assert all(name in str(e.value) for name in BUILTINS)


@pytest.mark.parametrize(
    "name, options, match",
    [
        ("cornell-box", dict(lights=0), r"lights=0: expected an integer in \[1, 100000\]"),
        ("cornell-box", dict(lights=-3), r"lights=-3: expected an integer in \[1, 100000\]"),
        ("cornell-box", dict(lights="abc"), r"lights='abc': expected an integer"),
        ("cornell-box", dict(lights=2.5), r"lights=2.5"),
        ("lit-plane", dict(lights=MAX_LIGHTS + 1), r"lights=100001: expected an integer in \[1, 100000\]"),
        ("lit-plane", dict(lights="1e6"), r"lights=1000000: expected an integer"),
        ("lit-plane", dict(power=0), r"power=0: expected a number"),
        ("cornell-box", dict(seed=-1), r"seed=-1"),
        ("veach-mis", dict(resolution=(0, 10)), r"resolution=\(0, 10\): expected \(W, H\)"),
        ("veach-mis", dict(resolution="big"), r"resolution='big'"),
        ("cornell-box", dict(light=3), r"unknown option 'light'; cornell-box accepts emission_scale, lights, resolution, seed"),
        ("veach-mis", dict(lights=3), r"unknown option 'lights'"),
    ],
)
def test_bad_options(name, options, match):
    with pytest.raises(SceneError, match=match) as e:
        load_builtin(name, **options)
    assert e.value.where == name


def test_build_scene_accepts_builtins():
    """The built-ins pass build_scene's validation, with the expected light counts."""
    from jaxmcv.scene import build_scene

    for spec, n in (("cornell-box", 2), ("cornell-box:lights=64", 64), ("veach-mis", 5), ("lit-plane:lights=100", 100)):
        scene = build_scene(from_spec(spec))
        assert scene.lights.area.shape[0] == n, spec
