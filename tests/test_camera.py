"""Camera conventions (pbrt-v4): chosen pixels of loaded scenes see the objects they should."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmcv
from conftest import shared_scene
from jaxmcv.errors import SceneError
from jaxmcv.scene import look_at
from jaxmcv.model import generate_ray, screen_extent


def material_seen(scene, raster):
    o, d = jax.vmap(generate_ray, in_axes=(None, 0))(scene.camera, jnp.asarray(raster, jnp.float32))
    hit = jaxmcv.trace(scene, o, d)
    return [scene.materials.names[int(m)] if m >= 0 else None for m in np.asarray(hit.material)]


@pytest.mark.scenes
def test_pbrt_cornell_box_red_wall_left_green_right():
    scene = jaxmcv.load_scene(shared_scene("cornell-box", "pbrt-v4", "scene-v4.pbrt"), resolution=(64, 64))
    seen = material_seen(scene, [[2, 32], [62, 32], [32, 2], [32, 62], [32, 20]])
    assert seen[:4] == ["LeftWall", "RightWall", "Ceiling", "Floor"]
    assert seen[4] in ("BackWall", "TallBox")


def test_builtin_cornell_box_matches_the_pbrt_layout():
    scene = jaxmcv.load_scene("cornell-box", resolution=(64, 64))
    names = material_seen(scene, [[2, 32], [62, 32], [32, 2], [32, 62]])
    refl = {n: scene.materials.reflectance[i] for i, n in enumerate(scene.materials.names)}
    left, right = (np.asarray(refl[n]) for n in names[:2])
    assert left[0] > 3 * left[1] and right[1] > 2 * right[0]  # red on the left, green on the right


@pytest.mark.scenes
def test_pbrt_veach_mis_sees_plates_in_the_middle_and_the_floor_below():
    scene = jaxmcv.load_scene(shared_scene("veach-mis", "pbrt-v4", "scene-v4.pbrt"), resolution=(128, 72))
    seen = material_seen(scene, [[64, 36], [64, 70]])
    assert seen[0] in ("Smooth", "Glossy", "Rough", "SuperRough")
    assert seen[1] == "Diffuse"


def test_fov_spans_the_shorter_axis():
    assert screen_extent((200, 100)) == (2.0, 1.0)
    assert screen_extent((100, 200)) == (1.0, 2.0)
    scene = jaxmcv.load_scene("cornell-box", resolution=(40, 20))
    # The ray through the top edge's midpoint makes fov/2 with the view axis.
    o, d = generate_ray(scene.camera, jnp.array([20.0, 0.0]))
    fwd = np.asarray(scene.camera.camera_to_world)[:3, 2]
    half = np.degrees(np.arccos(np.dot(np.asarray(d), fwd / np.linalg.norm(fwd))))
    np.testing.assert_allclose(2 * half, 2 * np.degrees(np.arctan(float(scene.camera.tan_half_fov))), rtol=1e-4)


def test_non_finite_camera_is_its_own_error_not_coincide(tmp_path):
    """A NaN eye used to read "eye and target coincide"."""
    f = tmp_path / "cam.pbrt"
    f.write_text('LookAt nan 0 5  0 0 0  0 1 0\nCamera "perspective"\nWorldBegin\n'
                 'Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0]\n')
    # every directive's numbers are checked where they are read (the loader's `numbers`)
    with pytest.raises(SceneError, match=r"LookAt: nan is not a finite number; expected 9 finite numbers") as e:
        jaxmcv.load_scene(f)
    assert e.value.where == f"{f}:1"
    with pytest.raises(SceneError, match=r"camera: target=\(0, inf, 0\); expected finite numbers"):
        jaxmcv.load_scene("cornell-box", camera=dict(eye=(0, 1, 5), target=(0, np.inf, 0)))
    with pytest.raises(ValueError, match="up .* is not finite"):
        look_at((0, 0, 5), (0, 0, 0), (0, np.nan, 0))
