"""Bad scene input, round 2 (issue 29: defects 5, 10, 16 and the minor ones): each is a SceneError
naming the file and line (or the option) and what was expected, or a loader warning, never a
traceback. Loader-level tests (no rendering), and one subprocess of the installed `jaxmcv` script.
"""

from __future__ import annotations

import gzip
import io
import os
import shutil
import struct
import subprocess

import numpy as np
import pytest
from PIL import Image

from jaxmcv.errors import SceneError
from jaxmcv.scene import RawMaterial, RawMesh, RawScene, RawSphere, build_scene, load_raw, load_scene
from jaxmcv.scene import _pbrt_files
from jaxmcv.scene._pbrt import load_pbrt

TRI = 'Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0]'


def write(tmp_path, text, name="scene.pbrt"):
    p = tmp_path / name
    p.parent.mkdir(parents=True, exist_ok=True)
    (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
    return p


def fails(tmp_path, text, line, *fragments, name="scene.pbrt", **options):
    """load_pbrt must raise a SceneError naming name:line and holding every fragment."""
    with pytest.raises(SceneError) as e:
        load_pbrt(write(tmp_path, text, name), **options)
    msg = str(e.value)
    assert f"{name}:{line}: " in msg, msg
    for f in fragments:
        assert f in msg, msg
    return msg


def world(body, head=""):
    return f"{head}\nWorldBegin\n{body}\n"


# --------------------------------------------------------------------------------------------
# Defect 5: finite-looking input that renders a wrong image
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape, line, what", [
    (TRI, 4, 'Shape "trianglemesh": vertex 1 [1.0, 0.0, 0.0] becomes [1e+30, 0.0, 0.0] under the current transform'),
    ('Shape "sphere"', 4, 'Shape "sphere": centre [0.0, 0.0, 0.0] and radius 1e+30 under the current transform'),
    ('Shape "disk"', 4, 'Shape "disk": centre [0.0, 0.0, 0.0] and radius 1e+30 under the current transform'),
    ('LightSource "point" "point3 from" [1 0 0]', 4, 'LightSource "point": "from" becomes [1e+30, 0.0, 0.0]'),
])
def test_scale_1e30_is_refused_at_the_shape_naming_the_transform(tmp_path, shape, line, what):
    """Scale 1e30 rendered all black (rc 0) with only numpy overflow warnings."""
    msg = fails(tmp_path, world(f"Scale 1e30 1e30 1e30\n{shape}"), line, what, "float32",
                "expected world coordinates within ±1e9")
    assert len(msg) < 500


def test_coordinates_finite_in_float32_but_beyond_the_renderers_range_are_refused(tmp_path):
    """1e10 is a float32 number, but the ray tests' products of four coordinates overflow (the
    surface shaded black from Scale 1e10 on); 1e8 renders as at scale 1."""
    fails(tmp_path, world(f"Scale 1e10 1e10 1e10\n{TRI}"), 4, "becomes [10000000000.0, 0.0, 0.0]", "±1e9")
    raw = load_pbrt(write(tmp_path, world(f"Scale 1e8 1e8 1e8\n{TRI}")))
    assert raw.meshes[0].positions.max() == 1e8


def test_an_instance_scaled_out_of_range_names_the_shape_and_the_instance(tmp_path):
    text = world(f'ObjectBegin "o"\n{TRI}\nObjectEnd\nScale 1e20 1 1\nObjectInstance "o"')
    fails(tmp_path, text, 4, "instanced shape: vertex 1", 'ObjectInstance "o" at', "scene.pbrt:7")


def test_a_far_camera_and_a_vanishing_radius_are_refused(tmp_path):
    with pytest.raises(SceneError, match=r"scene\.pbrt:2: the camera stands at \[1e\+20, 0.0, 0.0\]; expected a "
                                         r"position within ±1e11"):
        load_scene(write(tmp_path, world('Shape "sphere"', 'LookAt 1e20 0 0 0 0 0 0 1 0\nCamera "perspective"')))
    fails(tmp_path, world('Scale 1e-30 1e-30 1e-30\nShape "sphere"'), 4,
          'Shape "sphere": radius 1e-30 under the current transform is below 1e-18')


def test_the_built_scene_must_be_in_range_whatever_the_loader(tmp_path):
    mat = [RawMaterial("diffuse")]
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    far = RawScene([RawMesh(tri * 1e20, np.array([[0, 1, 2]]), 0, source="m.obj (far)")], mat, None)
    with pytest.raises(SceneError, match=r"m\.obj \(far\): vertex 1 is \[1e\+20, 0.0, 0.0\]; expected world "
                                         r"coordinates within ±1e9"):
        build_scene(far)
    with pytest.raises(SceneError, match=r"s\.pbrt:3: sphere: radius 1e-25 is below 1e-18"):
        build_scene(RawScene([], mat, None, spheres=[RawSphere((0, 0, 0), 1e-25, 0, source="s.pbrt:3")]))
    # a triangle whose float32 normal underflows (never hit, shades black) is zero-area too
    tiny = RawMesh(np.vstack([tri, tri * 1e-21]), np.array([[0, 1, 2], [3, 4, 5]]), 0, emission=(1, 1, 1))
    s = build_scene(RawScene([tiny], mat, None, source="t.obj"))
    assert s.num_triangles == 1
    assert any("dropped 1 zero-area triangles (1 of them emitters; 1 of them zero-area only in float32" in w
               for w in s.info.warnings), s.info.warnings


def test_total_light_power_beyond_float32_is_refused(tmp_path):
    big = np.array([[-1e9, -1e9, 0], [1e9, -1e9, 0], [-1e9, 1e9, 0]])  # area 2e18
    mesh = RawMesh(big, np.zeros((30000, 3), int) + [0, 1, 2], 0, emission=(1e15,) * 3, two_sided=True,
                   source="lamps.obj (lamp)")
    with pytest.raises(SceneError, match=r"lamps\.pbrt: the area lights' total power .* beyond float32's range"):
        build_scene(RawScene([mesh], [RawMaterial("diffuse")], None, source="lamps.pbrt"))


OBJ = "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl a\nf 1/1 2/2 3/3\n"


def _obj(tmp_path, mtl, obj=OBJ):
    d = tmp_path / "scene"
    d.mkdir(exist_ok=True)
    (d / "m.mtl").write_text(mtl)
    (d / "s.obj").write_text(obj)
    return d


@pytest.mark.parametrize("texture, why", [
    ("gone.png", "is not found in the OBJ's folder"),
    ("../outside.png", "lies outside the OBJ's folder"),
    ("corrupt.png", "cannot be read as an image"),
    ("truncated.png", "the image cannot be decoded (image file is truncated)"),
    ("folder", "is not a regular file"),
])
def test_a_dropped_map_kd_is_a_warning_naming_the_mtl_line_and_the_texture(tmp_path, texture, why):
    """A missing, corrupt or outside map_Kd was dropped silently (and --strict passed)."""
    d = _obj(tmp_path, f"newmtl a\nKd 0.5 0.5 0.5\nmap_Kd {texture}\n")
    Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(tmp_path / "outside.png")
    (d / "corrupt.png").write_bytes(b"not an image")
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(buf, "PNG")
    (d / "truncated.png").write_bytes(buf.getvalue()[:200])
    (d / "folder").mkdir()
    raw = load_raw(d / "s.obj")
    assert not raw.textures
    head = f"{d / 'm.mtl'}:3: material 'a': map_Kd '{texture}'"
    assert [w for w in raw.warnings if w.startswith(head) and why in w], raw.warnings
    with pytest.raises(SceneError, match="strict: every loader warning is an error"):
        load_scene(d / "s.obj", strict=True)


def test_a_readable_map_kd_gives_no_warning(tmp_path):
    d = _obj(tmp_path, "newmtl a\nKd 0.5 0.5 0.5\nmap_Kd ok.png\n")
    Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(d / "ok.png")
    raw = load_raw(d / "s.obj")
    assert len(raw.textures) == 1 and raw.warnings == []


def test_an_obj_vertex_beyond_the_range_names_the_file(tmp_path):
    f = write(tmp_path, "v 0 0 0\nv 1e20 0 0\nv 0 1 0\nf 1 2 3\n", "far.obj")
    with pytest.raises(SceneError, match=r"vertex 1 is \[1e\+20, 0.0, 0.0\]; expected world coordinates within ±1e9"):
        load_raw(f)


# --------------------------------------------------------------------------------------------
# Defect 10: a Film larger than 2^28 pixels
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("film, what", [
    ('"integer xresolution" 1000000 "integer yresolution" 1000000', "1000000x1000000 is 1e+12 pixels"),
    ('"integer xresolution" [ 99999999999999999999999 ]', "99999999999999991611392x720 is 7.2e+25 pixels"),
])
def test_a_film_beyond_2_28_pixels_is_refused_at_its_line(tmp_path, film, what):
    fails(tmp_path, world("Shape \"sphere\"", f'Film "rgb"\n {film}'), 2, f"Film: resolution {what}",
          "expected at most 2^28 (268435456) pixels")
    # --resolution replaces the Film's: then the scene loads
    assert load_pbrt(tmp_path / "scene.pbrt", resolution=(8, 4)).camera.resolution == (8, 4)


def test_a_non_finite_integer_is_refused_not_an_overflow_traceback(tmp_path):
    fails(tmp_path, world('Shape "sphere"', 'Film "rgb" "integer xresolution" [ 1e400 ]'), 1,
          'parameter "integer xresolution" is inf; expected a finite integer')
    fails(tmp_path, world('Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0] "integer indices" [0 1 1e30]'), 3,
          '"integer indices" expects integers (of magnitude below 2^53); got 1e+30')


def test_cli_refuses_a_huge_film_in_one_line(tmp_path):
    """Through the installed script: `info` passed and `render` gave an OverflowError traceback."""
    exe = shutil.which("jaxmcv")
    if exe is None:
        pytest.skip("the jaxmcv script is not installed on PATH")
    scene = write(tmp_path, world('AreaLightSource "diffuse"\nShape "sphere"',
                                  'Film "rgb" "integer xresolution" 1000000 "integer yresolution" 1000000'))
    for argv in (["info", str(scene)], ["render", str(scene), "--spp", "1", "--out", str(tmp_path / "x.exr")]):
        r = subprocess.run([exe, *argv], capture_output=True, text=True, timeout=300)
        assert r.returncode == 2, (argv, r.stderr)
        assert r.stderr.startswith(f"jaxmcv: error: {scene}:1: Film: resolution 1000000x1000000"), r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) == 1, r.stderr


# --------------------------------------------------------------------------------------------
# Defect 16: bounded error output and decompression
# --------------------------------------------------------------------------------------------


def test_a_gzipped_bomb_of_zeros_is_refused_at_its_first_nul(tmp_path):
    """Include "bomb.pbrt.gz" (gzipped zeros) took 10 s and printed a 300 MB line."""
    (tmp_path / "bomb.pbrt.gz").write_bytes(gzip.compress(b"\0" * (32 << 20), 1))
    msg = fails(tmp_path, world('Include "bomb.pbrt.gz"'), 3, "cannot read scene file", "bomb.pbrt.gz",
                "binary data (a NUL byte at offset 0); expected a pbrt-v4 text file")
    assert len(msg) < 300
    with pytest.raises(SceneError, match=r"plain\.pbrt: cannot read scene file .*NUL byte at offset 11"):
        load_pbrt(write(tmp_path, b"WorldBegin\n\0\n", "plain.pbrt"))


def test_decompression_stops_at_the_cap(tmp_path, monkeypatch):
    monkeypatch.setattr(_pbrt_files, "MAX_GUNZIPPED", 1 << 20)
    (tmp_path / "big.pbrt.gz").write_bytes(gzip.compress(b"# a comment\n" * 200000))
    fails(tmp_path, world('Include "big.pbrt.gz"'), 3, "it decompresses to more than 1048576 bytes",
          "gunzip it")


def test_corrupt_gzip_and_a_gzipped_non_ply_are_scene_errors(tmp_path):
    (tmp_path / "bad.pbrt.gz").write_bytes(gzip.compress(b"WorldBegin\n" * 1000)[:30] + b"garbage" * 20)
    fails(tmp_path, world('Include "bad.pbrt.gz"'), 3, "cannot read scene file", "bad.pbrt.gz")
    (tmp_path / "m.ply.gz").write_bytes(gzip.compress(b"\0" * (8 << 20)))
    fails(tmp_path, world('Shape "plymesh" "string filename" "m.ply.gz"'), 3,
          "malformed PLY file", "it does not start with 'ply'")


def test_input_quoted_in_messages_is_cut_with_its_length(tmp_path):
    word = "a" * 1_000_000
    msg = fails(tmp_path, world(word), 3, f'unknown directive "{"a" * 60}... (1000000 characters)"')
    assert len(msg) < 300
    msg = fails(tmp_path, world(f'Shape "{"x" * 100000}"'), 3, "... (100000 characters)", "is not supported")
    assert len(msg) < 300
    msg = fails(tmp_path, world(f'Shape "sphere" "float radius" {"9" * 5000}z'), 3, "(5001 characters)")
    assert len(msg) < 300
    raw = load_pbrt(write(tmp_path, world(f'Shape "sphere" "float {"r" * 100000}" 1')))
    assert any("(100000 characters)" in w and len(w) < 300 for w in raw.warnings), raw.warnings


# --------------------------------------------------------------------------------------------
# Minor
# --------------------------------------------------------------------------------------------


def test_non_finite_transform_numbers_say_so(tmp_path):
    """Translate nan 0 0 was called a "singular transform"."""
    fails(tmp_path, world(f"Translate nan 0 0\n{TRI}"), 3, "Translate: nan is not a finite number; expected 3 "
                                                          "finite numbers")
    fails(tmp_path, world(f"Rotate 1e400 0 0 1\n{TRI}"), 3, "Rotate: 1e400 is not a finite number")
    fails(tmp_path, world(f"Scale 1e200 1 1\nScale 1e200 1 1\n{TRI}"), 4,
          "Scale: the current transform overflows (its entries are no longer finite numbers)")
    fails(tmp_path, world('Shape "sphere" "float radius" nan'), 3, '"float radius" is nan; expected a finite number')


def test_a_fifo_or_folder_include_is_not_a_regular_file(tmp_path):
    (tmp_path / "sub").mkdir()
    fails(tmp_path, world('Include "sub"'), 3, "Include: file", "is not a regular file (a folder, FIFO or device)")
    if hasattr(os, "mkfifo"):
        os.mkfifo(tmp_path / "pipe")
        fails(tmp_path, world('Include "pipe"'), 3, "pipe is not a regular file")
    fails(tmp_path, world('Include "gone.pbrt"'), 3, "Include: file", "gone.pbrt not found")
    fails(tmp_path, world(f'Include "{"n" * 300}"'), 3, "cannot be read (File name too long)")


def test_include_nesting_deeper_than_the_limit_is_not_called_a_cycle(tmp_path):
    for i in range(40):
        write(tmp_path, f'Include "f{i + 1}.pbrt"\n', f"f{i}.pbrt")
    write(tmp_path, "WorldBegin\n", "f40.pbrt")
    with pytest.raises(SceneError, match="nests more than 32 files deep") as e:
        load_pbrt(tmp_path / "f0.pbrt")
    assert "includes itself" not in str(e.value)


@pytest.mark.parametrize("mtl, line, what", [
    ("newmtl a\nKd 2\n", 2, "material 'a': Kd 2 is a reflectance outside [0, 1]; expected values in [0, 1]"),
    ("newmtl a\nKd 0.5 -0.1 0.5\n", 2, "material 'a': Kd 0.5 -0.1 0.5 is a reflectance outside [0, 1]"),
    ("newmtl a\nKd 0.5 0.5 0.5\nKe -1 -1 -1\n", 3, "material 'a': Ke -1 -1 -1 is negative"),
    ("newmtl a\nKe nan 1 1\n", 2, "material 'a': 'Ke' has the value 'nan'; expected finite numbers"),
])
def test_mtl_reflectance_above_one_or_negative_emission_is_refused(tmp_path, mtl, line, what):
    """Kd 2 was accepted; a negative Ke only said "the scene has no lights"."""
    d = _obj(tmp_path, mtl)
    with pytest.raises(SceneError) as e:
        load_raw(d / "s.obj")
    assert str(e.value).startswith(f"{d / 'm.mtl'}:{line}: {what}"), str(e.value)


def test_an_undefined_usemtl_is_a_warning_naming_it(tmp_path):
    d = _obj(tmp_path, "newmtl a\nKe 1 1 1\n", OBJ.replace("usemtl a", "usemtl b"))
    raw = load_raw(d / "s.obj")
    assert f"{d / 's.obj'}:8: usemtl 'b' names a material that its mtllib 'm.mtl' does not define; its faces " \
           "are diffuse 0.5" in raw.warnings, raw.warnings
    f = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl x\nf 1 2 3\n", "bare.obj")
    assert any("usemtl 'x' names a material, but the OBJ has no mtllib" in w for w in load_raw(f).warnings)


HEAD = ("ply\nformat ascii 1.0\nelement vertex {v}\nproperty float x\nproperty float y\nproperty float z\n"
        "element face {f}\nproperty list uchar int vertex_indices\nend_header\n")


@pytest.mark.parametrize("text, what", [
    (HEAD.format(v=3, f=1) + "0 0 0\n1 0 0\n", 'the file is truncated: element "vertex" has 2 of its 3 rows'),
    (HEAD.format(v=3, f=2) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", 'the file is truncated: element "face" has 1 of its 2 rows'),
    (HEAD.format(v=10**12, f=1) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
     'element "vertex" declares 1000000000000 rows, more than the file can hold (13 values after the header'),
])
def test_a_truncated_or_overcounted_ascii_ply_says_so(tmp_path, text, what):
    """Both used to say "no triangles found"."""
    f = write(tmp_path, text, "m.ply")
    with pytest.raises(SceneError) as e:
        load_raw(f)
    assert str(e.value) == f"{f}: {what}" or str(e.value).startswith(f"{f}: {what}"), str(e.value)
    fails(tmp_path, world('Shape "plymesh" "string filename" "m.ply"'), 3, f"malformed PLY file {f}: {what}")


def test_a_binary_ply_count_beyond_the_file_is_refused_without_allocating_it(tmp_path):
    """The pbrt loader's reader allocated np.empty(count) for a list element: a MemoryError."""
    head = HEAD.replace("ascii", "binary_little_endian").format(v=3, f=10**12).encode()
    body = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + bytes([3]) + struct.pack("<3i", 0, 1, 2)
    f = write(tmp_path, head + body, "m.ply")
    what = 'element "face" declares 1000000000000 rows, more than the file can hold (49 bytes after the header'
    fails(tmp_path, world('Shape "plymesh" "string filename" "m.ply"'), 3, what)
    with pytest.raises(SceneError, match="more than the file can hold"):
        load_raw(f)


def test_gltf_base_colour_above_one_is_refused(tmp_path):
    import base64
    import json

    buf = struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<3H", 0, 1, 2) + b"\0\0"
    doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0}]}],
           "materials": [{"name": "hot", "pbrMetallicRoughness": {"baseColorFactor": [2, 0.5, 0.5, 1]}}],
           "buffers": [{"byteLength": len(buf),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(buf).decode()}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                           {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 0]},
                         {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"}]}
    f = write(tmp_path, json.dumps(doc), "m.gltf")
    with pytest.raises(SceneError, match=r"glTF material 0 \('hot'\): baseColorFactor \[2.0, 0.5, 0.5\]; "
                                         r"expected 3 values in \[0, 1\]"):
        load_raw(f)


# --------------------------------------------------------------------------------------------
# More of the same kind, found on the way
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("body, line, what", [
    # a TypeError traceback (no visible light: None), and NaN RGB for an infinite temperature
    ('AreaLightSource "diffuse" "blackbody L" [1e-10]\nShape "sphere"', 3, "a blackbody of 1e-10 K emits no visible light"),
    ('AreaLightSource "diffuse" "blackbody L" [1e400]\nShape "sphere"', 3, "expected one finite temperature in kelvin"),
    # NaN in a spectrum was "no visible energy", or loaded
    ('AreaLightSource "diffuse" "spectrum L" [nan 1 500 1 600 1]\nShape "sphere"', 3,
     "expected finite (wavelength nm, value) pairs"),
    # a texture scale beyond float32 gave inf texels, reported without a line
    ('Texture "t" "spectrum" "imagemap" "string filename" "t.png" "float scale" 1e39', 3,
     "scale 1e+39 is beyond float32's range"),
    # uvs, normals beyond float32: inf on the device
    ('Texture "t" "spectrum" "imagemap" "string filename" "t.png" "float uscale" 1e300\n'
     'Material "diffuse" "texture reflectance" "t"\n' + TRI + ' "point2 uv" [0 0 1 0 0 1]', 5,
     "uv 1 is [1e+300, 0.0] (the texture's uscale/vscale included)"),
    (TRI + ' "normal N" [0 0 1 0 0 1e39 0 0 1]', 3, '"normal N", entry 1 is [0.0, 0.0, 1e+39]'),
    # non-area lights brighter than float32 renders support: inf on the device
    ('LightSource "point" "float power" 1e300\nShape "sphere"', 3, "above 1.8e+15, the brightest a float32 render"),
    ('LightSource "infinite" "float scale" 1e300\nShape "sphere"', 3, "above 1.8e+15, the brightest a float32 render"),
])
def test_more_overflowing_numbers_are_refused_at_their_line(tmp_path, body, line, what):
    Image.fromarray(np.full((4, 4, 3), 200, np.uint8)).save(tmp_path / "t.png")
    with pytest.raises(SceneError) as e:
        load_scene(write(tmp_path, world(body)))
    assert f"scene.pbrt:{line}: " in str(e.value) and what in str(e.value), str(e.value)


def test_huge_digit_strings_are_scene_errors_not_int_conversion_errors(tmp_path):
    """int() refuses 4300 digits with a plain ValueError (no file, no line)."""
    f = write(tmp_path, f"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 {'9' * 5000}\n", "m.obj")
    with pytest.raises(SceneError, match=r"m\.obj:4: face references v 9{60}\.\.\. \(5000 characters\)"):
        load_raw(f)
    write(tmp_path, HEAD.format(v="9" * 5000, f=1), "m.ply")
    fails(tmp_path, world('Shape "plymesh" "string filename" "m.ply"'), 3,
          "declares 999", "(5000 characters) rows, more than any file can hold")


def test_a_gltf_that_is_not_an_object_is_a_scene_error(tmp_path):
    with pytest.raises(SceneError, match=r"m\.gltf: malformed glTF \(the JSON is a list\)"):
        load_raw(write(tmp_path, "[1, 2]", "m.gltf"))
