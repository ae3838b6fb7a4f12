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


TRI_PBRT = 'WorldBegin\nShape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0]\n'


@pytest.mark.parametrize("spec, option, accepted", [
    ("x.pbrt", "foo", "a .pbrt file accepts resolution"),
    ("x.obj", "lights", "a .obj file accepts camera, fov, resolution"),
    ("veach-mis", "lights", "veach-mis accepts emission_scale, resolution, seed"),
])
def test_unknown_option_is_refused_naming_it_and_the_accepted_ones(tmp_path, spec, option, accepted):
    (tmp_path / "x.pbrt").write_text(TRI_PBRT)
    (tmp_path / "x.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    spec = tmp_path / spec if "." in spec else spec
    with pytest.raises(SceneError, match=f"unknown option '{option}'; {accepted}"):
        jaxmcv.load_scene(spec, **{option: 3})
    scene = jaxmcv.load_scene(spec, resolution=(4, 3), camera=dict(eye=(0, 0, 5), target=(0, 0, 0)), tracer="jax")
    assert scene.resolution == (4, 3)


@pytest.mark.parametrize("text, message", [("", "the file is empty"), ("  # a comment\n", "the file is empty"),
                                           ('Film "rgb"\nWorldBegin\n', "the scene has no shapes")])
def test_empty_or_shapeless_pbrt_says_so(tmp_path, text, message):
    f = tmp_path / "empty.pbrt"
    f.write_text(text)
    with pytest.raises(SceneError, match=message) as e:
        jaxmcv.load_scene(f)
    assert e.value.where == str(f)


def test_only_emitter_zero_area_says_it_was_dropped(tmp_path):
    f = tmp_path / "flat.pbrt"
    f.write_text(TRI_PBRT + 'AreaLightSource "diffuse" "rgb L" [1 1 1]\n'
                            'Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 2 0 0]\n')
    scene = jaxmcv.load_scene(f, resolution=(4, 4))
    assert scene.num_lights == 0
    assert f"{f}: the scene has no lights (dropped 1 zero-area emitter)" in "\n".join(scene.info.warnings)
