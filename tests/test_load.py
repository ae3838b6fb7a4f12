"""load_scene end to end: light counts of the public and built-in scenes, spec dispatch, errors."""

from __future__ import annotations

import pytest

import jaxmcv
from conftest import shared_scene
from jaxmcv.errors import SceneError


@pytest.mark.scenes
@pytest.mark.parametrize("parts, lights", [
    (("cornell-box", "pbrt-v4", "scene-v4.pbrt"), 2),
    (("veach-mis", "pbrt-v4", "scene-v4.pbrt"), 3),
    (("staircase2", "pbrt-v4", "scene-v4.pbrt"), 21),
])
def test_public_scene_light_counts(parts, lights):
    scene = jaxmcv.load_scene(shared_scene(*parts), resolution=(16, 16))
    assert scene.num_lights == lights
    assert scene.light_tree.num_lights == lights and scene.power_table.num_lights == lights


@pytest.mark.parametrize("spec, lights", [("veach-mis", 5), ("cornell-box", 2), ("cornell-box:lights=1494", 1494)])
def test_builtin_light_counts(spec, lights):
    assert jaxmcv.load_scene(spec, resolution=(8, 8)).num_lights == lights


def test_keyword_options_equal_spec_options():
    a = jaxmcv.load_scene("lit-plane:lights=37,seed=4", resolution=(4, 4))
    b = jaxmcv.load_scene("lit-plane", lights=37, seed=4, resolution=(4, 4))
    assert a.num_lights == b.num_lights == 37
    assert (a.lights.p == b.lights.p).all()


def test_unknown_builtin_lists_the_choices():
    with pytest.raises(SceneError, match=r"cornell-box.*lit-plane.*veach-mis|veach-mis"):
        jaxmcv.load_scene("cornel-box")


def test_unsupported_file_type_and_missing_file(tmp_path):
    (tmp_path / "scene.fbx").write_text("")
    with pytest.raises(SceneError, match=r"scene.fbx: unsupported file type '.fbx'"):
        jaxmcv.load_scene(tmp_path / "scene.fbx")
    with pytest.raises(SceneError, match="no such file"):
        jaxmcv.load_scene(tmp_path / "missing.pbrt")
