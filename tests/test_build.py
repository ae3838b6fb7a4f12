"""build_scene: validation, culling, the light table and camera overrides."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxmcv.errors import SceneError
from jaxmcv.scene import RawCamera, RawDisk, RawMaterial, RawMesh, RawScene, RawSphere, build_scene, look_at


def _quad(y=0.0, emission=None, material=0, source="quad"):
    P = np.array([[-1, y, -1], [1, y, -1], [1, y, 1], [-1, y, 1]], float)
    F = np.array([[0, 2, 1], [0, 3, 2]])  # winding: normal +y
    return RawMesh(P, F, material, emission=emission, source=source)


def _raw(meshes, spheres=(), disks=(), camera=None):
    cam = camera or RawCamera(look_at((0, 5, 5), (0, 0, 0), (0, 1, 0)), 40.0, (8, 6))
    return RawScene(meshes=list(meshes), materials=[RawMaterial("diffuse", name="white")], camera=cam,
                    spheres=list(spheres), disks=list(disks), source="test-scene")


def test_counts_and_light_table():
    scene = build_scene(_raw([_quad(), _quad(2.0, emission=(1.0, 2.0, 3.0))],
                             spheres=[RawSphere((0, 1, 0), 0.5, 0, emission=(4.0, 4.0, 4.0))],
                             disks=[RawDisk((0, 1.5, 0), (0, -1, 0), 0.25, 0, emission=(1.0, 1.0, 1.0))]))
    assert (scene.num_triangles, scene.num_shapes, scene.num_lights, scene.num_materials) == (4, 2, 4, 1)
    L = scene.lights
    np.testing.assert_allclose(L.area, [2, 2, 4 * math.pi * 0.25, math.pi * 0.0625], rtol=1e-6)
    # Phi = pi * mean(L) * area, one-sided.
    np.testing.assert_allclose(L.power[:2], math.pi * 2.0 * 2.0, rtol=1e-6)
    np.testing.assert_allclose(L.power[2], math.pi * 4.0 * math.pi, rtol=1e-6)
    np.testing.assert_allclose(L.axis[0], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(L.theta_o, [0, 0, math.pi, 0], atol=1e-6)
    np.testing.assert_allclose(L.axis[3], [0, -1, 0], atol=1e-6)
    assert list(np.asarray(L.primitive)) == [2, 3, 4, 5]
    assert list(np.asarray(scene.light_of)) == [-1, -1, 0, 1, 2, 3]
    np.testing.assert_allclose(L.lo[2], [-0.5, 0.5, -0.5], atol=1e-6)
    np.testing.assert_allclose(L.lo[3], [-0.25, 1.5, -0.25], atol=1e-6)
    assert scene.resolution == (8, 6)


def test_two_sided_doubles_power_and_opens_the_cone():
    m = _quad(2.0, emission=(1.0, 1.0, 1.0))
    m.two_sided = True
    scene = build_scene(_raw([m]))
    np.testing.assert_allclose(scene.lights.power, 2 * math.pi * 2.0, rtol=1e-6)
    np.testing.assert_allclose(scene.lights.theta_o, math.pi)


def test_nan_vertex_is_an_error_naming_the_source():
    m = _quad(source="walls.obj")
    m.positions[2, 1] = np.nan
    with pytest.raises(SceneError, match=r"walls.obj: vertex 2 .*expected finite"):
        build_scene(_raw([m]))
    m.positions[2, 1] = np.inf
    with pytest.raises(SceneError, match="walls.obj"):
        build_scene(_raw([m]))


def test_index_out_of_range_is_an_error():
    m = _quad(source="walls.obj")
    m.indices[1, 2] = 7
    with pytest.raises(SceneError, match=r"walls.obj: triangle 1 .*0 <= index < 4"):
        build_scene(_raw([m]))


def test_zero_area_triangles_are_dropped_with_a_count():
    m = _quad()
    m.indices = np.array([[0, 2, 1], [0, 3, 2], [0, 0, 1], [1, 1, 1]])
    scene = build_scene(_raw([m]))
    assert scene.num_triangles == 2
    assert any("dropped 2 zero-area triangles" in w for w in scene.info.warnings)


def test_scene_without_lights_loads_and_says_so():
    scene = build_scene(_raw([_quad()]))
    assert scene.num_lights == 0
    assert any("no lights" in w for w in scene.info.warnings)


def test_negative_or_nan_emission_is_an_error():
    with pytest.raises(SceneError, match="emission"):
        build_scene(_raw([_quad(emission=(1.0, -1.0, 0.0))]))
    with pytest.raises(SceneError, match="emission"):
        build_scene(_raw([], spheres=[RawSphere((0, 0, 0), 1.0, 0, emission=(np.nan, 1.0, 1.0))]))


def test_bad_shapes_are_errors():
    with pytest.raises(SceneError, match="radius > 0"):
        build_scene(_raw([], spheres=[RawSphere((0, 0, 0), 0.0, 0)]))
    with pytest.raises(SceneError, match="disk"):
        build_scene(_raw([], disks=[RawDisk((0, 0, 0), (0, 0, 0), 1.0, 0)]))


def test_resolution_and_camera_overrides():
    scene = build_scene(_raw([_quad()]), resolution=(5, 3), camera=dict(eye=(0, 3, 0.1), target=(0, 0, 0), fov=30))
    assert scene.resolution == (5, 3)
    np.testing.assert_allclose(scene.camera.camera_to_world[:3, 3], [0, 3, 0.1], atol=1e-6)
    np.testing.assert_allclose(scene.camera.tan_half_fov, math.tan(math.radians(15)), rtol=1e-6)
    for bad in [(0, 3), (-1, 2), "abc"]:
        with pytest.raises(SceneError, match="resolution"):
            build_scene(_raw([_quad()]), resolution=bad)
    with pytest.raises(SceneError, match="camera="):
        build_scene(_raw([_quad()]), camera=(1, 2, 3))
    with pytest.raises(SceneError, match="tracer"):
        build_scene(_raw([_quad()]), tracer="optix")


def test_auto_framing_sees_the_bounds():
    raw = _raw([_quad()])
    raw.camera = None
    scene = build_scene(raw)
    M = np.asarray(scene.camera.camera_to_world)
    np.testing.assert_allclose(M[:3, 2], [0, 0, -1], atol=1e-6)  # looks down -z at the centre
    assert M[2, 3] > 1.0


def test_look_at_puts_camera_x_on_the_image_right():
    # pbrt-v4's LookAt is left-handed: camera +x (the image's right) = cross(up, dir), which for
    # up = +y and dir = -z is world -x.
    M = look_at((0, 0, 5), (0, 0, 0), (0, 1, 0))
    np.testing.assert_allclose(M[:3, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(M[:3, 1], [0, 1, 0], atol=1e-12)
    with pytest.raises(ValueError, match="coincide"):
        look_at((1, 1, 1), (1, 1, 1), (0, 1, 0))
    with pytest.raises(ValueError, match="parallel"):
        look_at((0, 0, 0), (0, 1, 0), (0, 1, 0))
