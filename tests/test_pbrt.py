"""Tests of the pbrt-v4 subset loader (jaxmcv/scene/_pbrt.py)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from jaxmcv.errors import SceneError
from jaxmcv.scene._pbrt import load_pbrt
from jaxmcv.scene._raw import look_at

SCENES = Path(__file__).resolve().parents[1].parent / "shared" / "scenes"

QUAD = 'Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 1 1 0 0 1 0] "integer indices" [0 1 2 0 2 3]'
TRI = '''Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0]'''


def write(tmp_path, text, name="scene.pbrt"):
    p = tmp_path / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def load(tmp_path, text, **options):
    return load_pbrt(write(tmp_path, text), **options)


def world(body, head=""):
    return f"{head}\nWorldBegin\n{body}\n"


def fails(tmp_path, text, line, *fragments):
    """Loading must raise a SceneError naming scene.pbrt:line and containing every fragment."""
    with pytest.raises(SceneError) as e:
        load(tmp_path, text)
    msg = str(e.value)
    assert f"scene.pbrt:{line}: " in msg, msg
    for f in fragments:
        assert f in msg, msg
    return msg


def tri_normal(mesh, i=0):
    p = mesh.positions[mesh.indices[i]]
    n = np.cross(p[1] - p[0], p[2] - p[0])
    return n / np.linalg.norm(n)


# --------------------------------------------------------------------------------------------
# Tokenizer and parameter lists
# --------------------------------------------------------------------------------------------


def test_tokens_comments_strings_brackets_and_bare_values(tmp_path):
    s = load(tmp_path, world('''# a comment "with quotes" [ and brackets ]
Texture "t\\"x" "spectrum" "constant" "rgb value" [.25 .5 1e-1]   # trailing
MakeNamedMaterial "m" "string type" "diffuse" "texture reflectance" "t\\"x"
NamedMaterial "m"
Shape "sphere" "float radius" 2.5
Shape "trianglemesh" "point3 P" [0 0 0
   1 0 0 # a comment inside an array ]
   0 1 0]'''))
    assert s.materials[0].reflectance == (0.25, 0.5, 0.1)
    assert s.spheres[0].radius == 2.5
    np.testing.assert_array_equal(s.meshes[0].indices, [[0, 1, 2]])


def test_line_numbers_after_multiline_arrays(tmp_path):
    fails(tmp_path, world('Shape "trianglemesh" "point3 P" [0 0 0\n1 0 0\n0 1 0]\nBogus'), 6,
          'unknown directive "Bogus"')


def test_unterminated_string(tmp_path):
    fails(tmp_path, 'Film "rgb\n', 1, "unterminated")


def test_not_a_directive(tmp_path):
    fails(tmp_path, world("1 2 3"), 3, "expected a directive", "1")


def test_malformed_and_unknown_parameter_types(tmp_path):
    fails(tmp_path, world('Shape "sphere" "radius" 1'), 3, "malformed parameter declaration")
    fails(tmp_path, world('Shape "sphere" "real radius" 1'), 3, 'unknown type "real"')
    fails(tmp_path, world('Shape "sphere" "float radius" [1'), 3, "never closed")
    fails(tmp_path, world('Shape "sphere" "float radius" ["a"]'), 3, "expects numbers")
    fails(tmp_path, world('Shape "sphere" "bool radius" [1]'), 3, "expects true or false")


def test_wrong_parameter_type_count_and_duplicates(tmp_path):
    fails(tmp_path, world('Shape "sphere"\n  "integer radius" 1'), 4, 'wrong type',
          '"float radius"')
    fails(tmp_path, world('Shape "sphere"\n  "float radius" [1 2]'), 4, "takes 1 value; got 2")
    fails(tmp_path, world('Shape "sphere" "float radius" 1 "float radius" 2'), 3, "given twice")
    fails(tmp_path, 'Film "rgb" "integer xresolution" 1.5\nWorldBegin', 1, "expects an integer")
    fails(tmp_path, world('Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1]'), 3,
          "multiple of 3")


def test_unknown_parameter_is_a_warning(tmp_path):
    s = load(tmp_path, world('Shape "sphere" "float radius" 1 "float wobble" 3'))
    assert any("scene.pbrt:3:" in w and '"float wobble"' in w for w in s.warnings)


# --------------------------------------------------------------------------------------------
# Film and camera
# --------------------------------------------------------------------------------------------


def test_defaults_film_camera_material(tmp_path):
    s = load(tmp_path, 'Camera "perspective"\n' + world(TRI))
    assert s.camera.resolution == (1280, 720) and s.camera.fov == 90.0
    np.testing.assert_allclose(s.camera.camera_to_world, np.eye(4))
    assert len(s.materials) == 1 and s.materials[0].kind == "diffuse"
    assert s.materials[0].reflectance == (0.5, 0.5, 0.5) and s.meshes[0].material == 0
    assert s.name == tmp_path.name and s.source.endswith("scene.pbrt")


def test_film_camera_and_resolution_option(tmp_path):
    head = 'Film "rgb" "integer xresolution" [ 64 ] "integer yresolution" 32\n' \
           '  "string filename" "x.exr"\n' \
           'LookAt 1 2 3  1 2 4  0 1 0\nCamera "perspective" "float fov" 30'
    s = load(tmp_path, world(TRI, head))
    assert s.camera.resolution == (64, 32) and s.camera.fov == 30.0
    np.testing.assert_allclose(s.camera.camera_to_world, look_at((1, 2, 3), (1, 2, 4), (0, 1, 0)),
                               atol=1e-12)
    assert s.camera.source.endswith("scene.pbrt:4")
    s2 = load(tmp_path, world(TRI, head), resolution=(100, 50))
    assert s2.camera.resolution == (100, 50) and s2.camera.fov == 30.0
    with pytest.raises(SceneError, match="resolution"):
        load(tmp_path, world(TRI, head), resolution=(100, -5))


def test_transform_is_column_major_world_to_camera(tmp_path):
    # The Cornell box's camera: at world (0, 1, 6.8), looking down world -z, camera +x = world +x.
    head = 'Transform [ 1 -0 -0 -0 -0 1 -0 -0 -0 -0 -1 -0 -0 -1 6.8 1 ]\nCamera "perspective"'
    c2w = load(tmp_path, world(TRI, head)).camera.camera_to_world
    np.testing.assert_allclose(c2w @ [0, 0, 0, 1], [0, 1, 6.8, 1], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 2], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 0], [1, 0, 0], atol=1e-12)


def test_camera_errors(tmp_path):
    fails(tmp_path, world(TRI, 'Camera "orthographic"'), 1,
          'Camera "orthographic" is not supported')
    fails(tmp_path, world(TRI, 'Camera "perspective"\n "float lensradius" 0.1'), 2, "lensradius")
    fails(tmp_path, world(TRI, 'Camera "perspective" "float fov" 180'), 1, "fov 180")
    fails(tmp_path, world('Camera "perspective"'), 3, "only allowed before WorldBegin")
    fails(tmp_path, world(TRI, 'Film "rgb" "float cropwindow" [0 .5 0 .5]'), 1, "cropwindow")
    fails(tmp_path, world(TRI, 'Film "tiled"'), 1, 'Film "tiled" is not supported')
    fails(tmp_path, world(TRI, 'Scale 0 1 1\nCamera "perspective"'), 2, "singular")


# --------------------------------------------------------------------------------------------
# Transforms and attribute blocks
# --------------------------------------------------------------------------------------------


def test_transform_directives_compose_like_pbrt(tmp_path):
    s = load(tmp_path, world(f'''Translate 1 2 3
Scale 2 2 2
Rotate 90 0 0 1
{TRI}
AttributeBegin
  Identity
  ConcatTransform [1 0 0 0  0 1 0 0  0 0 1 0  5 0 0 1]
  {TRI}
AttributeEnd
{TRI}
TransformBegin
  Translate 0 0 1
TransformEnd
{TRI}'''))
    P0 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    rot = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    expect = 2 * P0 @ rot.T + [1, 2, 3]
    np.testing.assert_allclose(s.meshes[0].positions, expect, atol=1e-12)
    np.testing.assert_allclose(s.meshes[1].positions, P0 + [5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(s.meshes[2].positions, expect, atol=1e-12)
    np.testing.assert_allclose(s.meshes[3].positions, expect, atol=1e-12)


def test_worldbegin_resets_ctm_and_named_coordinate_systems(tmp_path):
    s = load(tmp_path, world(f'''{TRI}
CoordSysTransform "camera"
{TRI}
Translate 1 0 0
CoordinateSystem "here"
Identity
CoordSysTransform "here"
{TRI}''', 'Translate 0 0 5\nCamera "perspective"'))
    np.testing.assert_allclose(s.meshes[0].positions[0], [0, 0, 0])
    np.testing.assert_allclose(s.meshes[1].positions[0], [0, 0, -5])  # camera space in world
    np.testing.assert_allclose(s.meshes[2].positions[0], [1, 0, -5])


def test_transform_errors(tmp_path):
    fails(tmp_path, world("AttributeEnd"), 3, "AttributeEnd without a matching AttributeBegin")
    fails(tmp_path, world("Rotate 10 0 0 0"), 3, "axis is zero")
    fails(tmp_path, world("Translate 1 2\nShape"), 3, "Translate expects 3 numbers")
    fails(tmp_path, world("Transform [1 0 0 1]"), 3, "expects 16 numbers")
    fails(tmp_path, world('CoordSysTransform "nowhere"'), 3, "unknown coordinate system")


# --------------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------------


def test_trianglemesh_attributes_and_normals_inverse_transpose(tmp_path):
    s = load(tmp_path, world('''Scale 1 2 1
Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0] "normal N" [1 1 0 1 1 0 1 1 0]
  "point2 uv" [0 0 1 0 0 1] "integer indices" [0 1 2]'''))
    m = s.meshes[0]
    np.testing.assert_allclose(m.positions[2], [0, 2, 0])
    np.testing.assert_allclose(m.normals[0], np.array([1, 0.5, 0]) / math.hypot(1, 0.5))
    np.testing.assert_allclose(m.uvs, [[0, 0], [1, 0], [0, 1]])


def test_trianglemesh_errors(tmp_path):
    fails(tmp_path, world('Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 1 1 0 0 1 0]'), 3,
          "exactly 3 vertices")
    fails(tmp_path, world('Shape "trianglemesh" "integer indices" [0 1 2]'), 3, 'needs "point3 P"')
    fails(tmp_path, world(QUAD.replace("0 2 3]", "0 2 4]")), 3, "index 4 is out of range")
    fails(tmp_path, world(TRI + ' "normal N" [0 0 1]'), 3, "expected one per vertex")
    fails(tmp_path, world(TRI + ' "float alpha" 1.5'), 3, '"float alpha" is 1.5; expected a value in [0, 1]')


def test_unsupported_shape(tmp_path):
    fails(tmp_path, world('\nShape "curve" "point3 P" [0 0 0]'), 4,
          'Shape "curve" is not supported; expected one of trianglemesh, plymesh, sphere, disk')


def test_shape_before_worldbegin(tmp_path):
    fails(tmp_path, TRI, 1, "only allowed after WorldBegin")


def test_winding_follows_pbrt_orientation(tmp_path):
    s = load(tmp_path, world(f'''{TRI}
AttributeBegin
  ReverseOrientation
  {TRI}
AttributeEnd
AttributeBegin
  Scale -1 1 1
  {TRI}
AttributeEnd
AttributeBegin
  ReverseOrientation
  Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0] "normal N" [0 0 -1 0 0 -1 0 0 -1]
AttributeEnd'''))
    z = [tri_normal(m)[2] for m in s.meshes]
    assert z == pytest.approx([1, -1, 1, -1])  # plain, reversed, mirrored (pbrt keeps +z), by N


def test_sphere_world_space_and_orientation(tmp_path):
    s = load(tmp_path, world('''Translate 1 2 3
Scale 2 2 2
Rotate 30 1 1 0
Shape "sphere" "float radius" 1.5
ReverseOrientation
Shape "sphere"'''))
    a, b = s.spheres
    assert a.center == pytest.approx((1, 2, 3)) and a.radius == pytest.approx(3.0)
    assert not a.flip_normal and b.flip_normal and b.radius == pytest.approx(2.0)


def test_sphere_errors(tmp_path):
    fails(tmp_path, world('Scale 1 2 1\nShape "sphere"'), 4, "non-uniform scale")
    fails(tmp_path, world('Shape "sphere"\n "float zmin" -0.5'), 4, '"zmin"', "full spheres")
    fails(tmp_path, world('Shape "sphere" "float phimax" 180'), 3, '"phimax"')
    fails(tmp_path, world('Shape "sphere" "float radius" 0'), 3, "positive radius")


def test_disk_world_space_and_orientation(tmp_path):
    s = load(tmp_path, world('''Translate 0 5 0
Rotate 90 1 0 0
Scale 2 2 7
Shape "disk" "float radius" 0.5 "float height" 1
ReverseOrientation
Shape "disk"'''))
    a, b = s.disks
    assert a.center == pytest.approx((0, 5 - 7, 0)) and a.radius == pytest.approx(1.0)
    assert a.normal == pytest.approx((0, -1, 0))  # +z rotated about x by 90 degrees
    assert b.normal == pytest.approx((0, 1, 0)) and b.radius == pytest.approx(2.0)


def test_disk_errors(tmp_path):
    fails(tmp_path, world('Shape "disk" "float innerradius" 0.1'), 3, "innerradius")
    fails(tmp_path, world('Scale 1 2 1\nShape "disk"'), 4, "non-uniform scale")


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------

PLY_V = [(0, 0, 0, 0, 0, 1, 0, 0), (1, 0, 0, 0, 0, 1, 1, 0), (1, 1, 0, 0, 0, 1, 1, 1),
         (0, 1, 0, 0, 0, 1, 0, 1), (2, 0, 0, 0, 0, 1, 1, 0)]
PLY_F = [(0, 1, 2, 3), (1, 4, 2)]


def ply_binary(path, endian="<", uv=("u", "v"), truncate=0, faces=PLY_F):
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[endian]
    head = (f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {len(PLY_V)}\n"
            + "".join(f"property float {n}\n" for n in ("x", "y", "z", "nx", "ny", "nz") + uv)
            + f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
            "end_header\n").encode()
    body = b"".join(struct.pack(endian + "8f", *v) for v in PLY_V)
    body += b"".join(struct.pack(endian + "B" + "i" * len(f), len(f), *f) for f in faces)
    path.write_bytes(head + (body[:-truncate] if truncate else body))


def ply_ascii(path):
    head = (f"ply\nformat ascii 1.0\nelement vertex {len(PLY_V)}\n"
            + "".join(f"property float {n}\n" for n in ("x", "y", "z", "nx", "ny", "nz", "s", "t"))
            + f"element face {len(PLY_F)}\nproperty list uchar uint vertex_indices\nend_header\n")
    path.write_text(head + "".join(" ".join(map(str, v)) + "\n" for v in PLY_V)
                    + "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in PLY_F))


@pytest.mark.parametrize("kind", ["le", "be", "ascii", "st"])
def test_plymesh_triangulates_quads(tmp_path, kind):
    (tmp_path / "m").mkdir()
    if kind == "ascii":
        ply_ascii(tmp_path / "m" / "a.ply")
    else:
        ply_binary(tmp_path / "m" / "a.ply", ">" if kind == "be" else "<",
                   ("s", "t") if kind == "st" else ("u", "v"))
    s = load(tmp_path, world('Translate 0 0 1\nShape "plymesh" "string filename" "m/a.ply"'))
    m = s.meshes[0]
    assert m.indices.shape == (3, 3) and m.positions.shape == (5, 3)
    np.testing.assert_allclose(m.positions[:, 2], 1.0)
    np.testing.assert_allclose(m.uvs, [v[6:] for v in PLY_V])
    np.testing.assert_allclose(m.normals, [[0, 0, 1]] * 5)
    assert sorted(map(sorted, m.indices.tolist())) == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]
    assert all(tri_normal(m, i)[2] > 0 for i in range(3))


def test_plymesh_uniform_quads_gzip_and_other_polygons(tmp_path):
    import gzip
    ply_binary(tmp_path / "q.ply", faces=[(0, 1, 2, 3), (1, 4, 2, 3)])
    (tmp_path / "q.ply.gz").write_bytes(gzip.compress((tmp_path / "q.ply").read_bytes()))
    ply_binary(tmp_path / "p.ply", faces=[(0, 1, 2, 3, 4), (0, 1, 2)])
    s = load(tmp_path, world('Shape "plymesh" "string filename" "q.ply"\n'
                             'Shape "plymesh" "string filename" "q.ply.gz"\n'
                             'Shape "plymesh" "string filename" "p.ply"'))
    a, b, c = s.meshes
    assert a.indices.shape == (4, 3) and np.array_equal(a.indices, b.indices)
    assert c.indices.shape == (1, 3)
    assert any("scene.pbrt:5:" in w and "neither triangles nor quads" in w for w in s.warnings)
    ply_binary(tmp_path / "r.ply", faces=[(0, 1, 7)])
    fails(tmp_path, world('Shape "plymesh" "string filename" "r.ply"'), 3, "refers to vertex 7")


def test_plymesh_errors(tmp_path):
    ply_binary(tmp_path / "bad.ply", truncate=5)
    fails(tmp_path, world('Shape "plymesh"\n  "string filename" "bad.ply"'), 4, "malformed PLY",
          "truncated")
    (tmp_path / "junk.ply").write_bytes(b"not a ply file")
    fails(tmp_path, world('Shape "plymesh" "string filename" "junk.ply"'), 3, "malformed PLY")
    fails(tmp_path, world('Shape "plymesh" "string filename" "missing.ply"'), 3, "not found")
    fails(tmp_path, world('Shape "plymesh" "string filename" "../x.ply"'), 3, "outside the scene")
    fails(tmp_path, world('Shape "plymesh"'), 3, 'needs "string filename"')


# --------------------------------------------------------------------------------------------
# Materials and textures
# --------------------------------------------------------------------------------------------


def test_named_and_anonymous_materials(tmp_path):
    s = load(tmp_path, world(f'''
MakeNamedMaterial "red" "string type" "diffuse" "rgb reflectance" [0.8 0.1 0.1]
MakeNamedMaterial "metal" "string type" "conductor" "rgb eta" [0.2 0.9 1.1] "rgb k" [3.9 2.4 2.1]
   "float roughness" 0.04
MakeNamedMaterial "aniso" "string type" "conductor" "float uroughness" 0.01 "float vroughness" 0.2
   "bool remaproughness" false "spectrum eta" "metal-Au-eta" "spectrum k" "metal-Au-k"
MakeNamedMaterial "coat" "string type" "coateddiffuse" "rgb reflectance" [0.2 0.3 0.4]
   "float roughness" 0.25
MakeNamedMaterial "glass" "string type" "dielectric" "float eta" 1.33
NamedMaterial "metal"
{TRI}
AttributeBegin
  Material "coateddiffuse" "bool remaproughness" false "float roughness" 0.3 "float eta" 1.7
  {TRI}
AttributeEnd
{TRI}'''))
    red, metal, aniso, coat, glass, anon = s.materials
    assert (red.kind, red.name, red.reflectance) == ("diffuse", "red", (0.8, 0.1, 0.1))
    assert metal.kind == "conductor" and metal.alpha == pytest.approx((0.2, 0.2))  # sqrt(0.04)
    assert metal.eta == (0.2, 0.9, 1.1) and metal.k == (3.9, 2.4, 2.1)
    assert aniso.alpha == pytest.approx((0.01, 0.2))
    assert aniso.eta[0] == pytest.approx(0.143, abs=1e-3)
    assert coat.kind == "coateddiffuse" and coat.alpha == pytest.approx((0.5, 0.5))
    assert coat.eta == (1.5, 1.5, 1.5) and coat.reflectance == (0.2, 0.3, 0.4)
    assert glass.kind == "dielectric" and glass.eta == (1.33, 1.33, 1.33)
    assert anon.alpha == pytest.approx((0.3, 0.3)) and anon.eta[0] == 1.7
    assert [m.material for m in s.meshes] == [1, 5, 1]
    assert red.source.endswith("scene.pbrt:4")


def test_conductor_defaults_and_reflectance_mode(tmp_path):
    s = load(tmp_path, world('Material "conductor"\n'
                             'Material "conductor" "rgb reflectance" [.5 .5 .5]'))
    cu, refl = s.materials
    assert cu.eta == pytest.approx((0.200438, 0.924033, 1.102212)) and cu.alpha == (0, 0)
    assert any("copper" in w for w in s.warnings)
    assert refl.eta == (1, 1, 1) and refl.k[0] == pytest.approx(2 * math.sqrt(0.5) / math.sqrt(0.5))


def test_material_errors(tmp_path):
    fails(tmp_path, world('\nMaterial "mix"'), 4, 'material type "mix" is not supported')
    fails(tmp_path, world('MakeNamedMaterial "a" "rgb reflectance" [1 1 1]'), 3,
          'needs "string type"')
    fails(tmp_path, world('NamedMaterial "nope"'), 3, '"nope" is not defined')
    fails(tmp_path, world('MakeNamedMaterial "a" "string type" "diffuse"\n'
                          'MakeNamedMaterial "a" "string type" "diffuse"'), 4, "already defined")
    fails(tmp_path, world('Material "diffuse" "rgb reflectance" [1.5 0 0]'), 3, "in [0, 1]")
    fails(tmp_path, world('Material "conductor" "spectrum eta" "metal-Xx-eta"'), 3,
          "not supported")
    fails(tmp_path, world('Material "diffuse" "spectrum reflectance" [400 .1 700 .9]'), 3,
          "emission only")
    fails(tmp_path, world('Material "diffuse" "texture reflectance" "nope"'), 3,
          'texture "nope" is not defined')


def test_bump_and_normal_maps_are_ignored_with_one_warning_each(tmp_path):
    """pbrt-v4's material "displacement" and "normalmap" perturb only the shading normal: the scene
    loads, each material says once that its map is ignored, and --strict refuses it."""
    text = world('Texture "bumps" "float" "constant" "float value" 0.5\n'
                 f'Material "diffuse" "texture displacement" "bumps"\n{TRI}\n'
                 f'Material "coateddiffuse" "string normalmap" "n.png"\n{TRI}')
    s = load(tmp_path, text)
    assert len(s.meshes) == 2
    ignored = [w for w in s.warnings if "are not modelled" in w]
    assert len(ignored) == 2 and '"displacement" is ignored' in ignored[0] and "scene.pbrt:4" in ignored[0]
    assert '"normalmap" is ignored' in ignored[1] and "scene.pbrt:6" in ignored[1]
    with pytest.raises(SceneError, match="normal"):
        load(tmp_path, text, strict=True)


def test_interface_material_drops_shapes(tmp_path):
    s = load(tmp_path, world(f'Material "interface"\n{TRI}\nMaterial "diffuse"\n{TRI}'))
    assert len(s.meshes) == 1 and any("interface" in w for w in s.warnings)


def png(path, rgb_rows):
    from PIL import Image
    Image.fromarray(np.asarray(rgb_rows, dtype=np.uint8)).save(path)


def test_imagemap_srgb_decode_encoding_and_uv_mapping(tmp_path):
    png(tmp_path / "a.png", [[[0, 128, 255], [255, 255, 255]]])
    s = load(tmp_path, world(f'''Texture "a" "spectrum" "imagemap" "string filename" "a.png"
   "string filter" "bilinear" "float uscale" 2 "float vdelta" 0.5
Texture "b" "spectrum" "imagemap" "string filename" ["a.png"] "string encoding" "linear"
Material "diffuse" "texture reflectance" "a"
{TRI}
Material "coateddiffuse" "texture reflectance" "b"
Shape "trianglemesh" "point3 P" [0 0 0 1 0 0 0 1 0] "point2 uv" [0 0 1 0 0 1]'''))
    a, b = s.textures
    assert a.image.shape == (1, 2, 3) and a.image.dtype == np.float32
    srgb_128 = ((128 / 255 + 0.055) / 1.055) ** 2.4
    np.testing.assert_allclose(a.image[0, 0], [0, srgb_128, 1], rtol=1e-6)
    np.testing.assert_allclose(b.image[0, 0], [0, 128 / 255, 1], rtol=1e-6)
    assert [m.reflectance_texture for m in s.materials] == [0, 1]
    m0, m1 = s.meshes
    # no uvs on a textured mesh: pbrt's per-triangle (0,0), (1,0), (1,1), mapped by uscale/vdelta
    np.testing.assert_allclose(m0.uvs, [[0, 0.5], [2, 0.5], [2, 1.5]])
    np.testing.assert_allclose(m1.uvs, [[0, 0], [1, 0], [0, 1]])


def test_imagemap_falls_back_to_jpg(tmp_path):
    from PIL import Image
    (tmp_path / "textures").mkdir()
    Image.new("RGB", (4, 2), (255, 0, 0)).save(tmp_path / "textures" / "wood.jpg")
    s = load(tmp_path, world('Texture "w" "spectrum" "imagemap"\n'
                             '  "string filename" "textures/wood.tga"'))
    assert s.textures[0].image.shape == (2, 4, 3) and s.textures[0].source.endswith("wood.jpg")
    assert any("scene.pbrt:4:" in w and "wood.tga not found" in w and "wood.jpg" in w
               for w in s.warnings)


def test_textured_mesh_without_uvs_gets_pbrts_default_uvs(tmp_path):
    png(tmp_path / "a.png", [[[10, 20, 30]]])
    s = load(tmp_path, world(f'Texture "a" "spectrum" "imagemap" "string filename" "a.png"\n'
                             f'Material "diffuse" "texture reflectance" "a"\n{QUAD}'))
    m = s.meshes[0]
    assert m.positions.shape == (6, 3) and m.indices.shape == (2, 3)
    np.testing.assert_allclose(m.positions, [[0, 0, 0], [1, 0, 0], [1, 1, 0],
                                             [0, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_allclose(m.uvs, [[0, 0], [1, 0], [1, 1]] * 2)


def test_texture_errors_and_constant_textures(tmp_path):
    fails(tmp_path, world('Texture "w" "spectrum" "imagemap"\n "string filename" "none.tga"'), 4,
          "none.tga not found")
    fails(tmp_path, world('Texture "w" "spectrum" "wrinkled"'), 3,
          '"wrinkled" is not supported', "expected imagemap, checkerboard, scale, mix or constant")
    fails(tmp_path, world('Texture "w" "spectrum" "imagemap" "string filename" "/etc/hostname"'), 3,
          "outside the scene")
    s = load(tmp_path, world('Texture "r" "float" "constant" "float value" 0.09\n'
                             'Material "conductor" "texture roughness" "r"'))
    assert s.materials[0].alpha == pytest.approx((0.3, 0.3))
    png(tmp_path / "a.png", [[[1, 2, 3]]])
    s = load(tmp_path, world('Texture "r" "float" "imagemap" "string filename" "a.png"'))
    assert not s.textures  # float image textures are never loaded: nothing could use them
    fails(tmp_path, world('Texture "r" "float" "imagemap" "string filename" "a.png"\n'
                          'Material "conductor" "texture roughness" "r"'), 4, "textured")
    fails(tmp_path, world('Texture "r" "float" "constant" "float value" 0.09\n'
                          'Material "diffuse" "texture reflectance" "r"'), 4,
          "expected a spectrum texture")
    fails(tmp_path, world('Texture "a" "spectrum" "imagemap" "string filename" "a.png"\n'
                          'Material "diffuse" "texture reflectance" "a"\nShape "sphere"'), 5,
          "triangle meshes only")


def test_checkerboard_is_exact_at_pbrt_cells(tmp_path):
    """pbrt-v4's 2-D checkerboard: tex1 where floor(s) + floor(t) is even, tex2 where odd, at
    (s, t) = (uscale u + udelta, vscale v + vdelta); checked through the device lookup at random
    uv away from the cell edges (the nearest lookup is exact, not filtered)."""
    import jax.numpy as jnp

    from jaxmcv.scene import build_scene
    from jaxmcv.model import lookup

    quad = QUAD + ' "point2 uv" [0 0 1 0 1 1 0 1]'
    raw = load(tmp_path, world('Texture "c" "spectrum" "checkerboard" "rgb tex1" [0.1 0.2 0.3] '
                               '"rgb tex2" [0.7 0.6 0.5] "float uscale" 6 "float vscale" 4 '
                               '"float udelta" 0.25\nMaterial "diffuse" "texture reflectance" "c"\n' + quad))
    mat = raw.materials[0]
    assert mat.reflectance_texture == 0 and raw.textures[0].nearest
    # The loader bakes the texture's uv mapping into the mesh's uvs.
    np.testing.assert_allclose(raw.meshes[0].uvs, np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * [3, 2] + [0.125, 0])
    scene = build_scene(raw)
    rng = np.random.default_rng(0)
    uv = rng.random((400, 2))
    st = uv * [6, 4] + [0.25, 0]
    keep = np.all(np.abs(st - np.round(st)) > 1e-3, axis=1)
    uv, st = uv[keep], st[keep]
    mapped = uv * [3, 2] + [0.125, 0]
    got = np.array([np.asarray(lookup(scene.textures, jnp.int32(0), jnp.asarray(x, jnp.float32))) for x in mapped])
    even = (np.floor(st[:, 0]) + np.floor(st[:, 1])) % 2 == 0
    want = np.where(even[:, None], [0.1, 0.2, 0.3], [0.7, 0.6, 0.5])
    np.testing.assert_allclose(got, want, rtol=1e-6)
    fails(tmp_path, world('Texture "c" "spectrum" "checkerboard" "integer dimension" 3'), 3, "dimension 3")
    png(tmp_path / "a.png", [[[1, 2, 3]]])
    fails(tmp_path, world('Texture "i" "spectrum" "imagemap" "string filename" "a.png"\n'
                          'Texture "c" "spectrum" "checkerboard" "texture tex1" "i"'), 4, "textured tex1/tex2")


def test_scale_and_mix_textures(tmp_path):
    png(tmp_path / "a.png", [[[255, 0, 51]]])
    raw = load(tmp_path, world(
        'Texture "k" "spectrum" "constant" "rgb value" [0.2 0.4 0.6]\n'
        'Texture "s" "spectrum" "scale" "texture tex" "k" "float scale" 0.5\n'
        'Texture "m" "spectrum" "mix" "texture tex1" "s" "rgb tex2" [1 1 1] "float amount" 0.25\n'
        'Material "diffuse" "texture reflectance" "m"\n'
        'Texture "i" "spectrum" "imagemap" "string filename" "a.png"\n'
        'Texture "is" "spectrum" "scale" "texture tex" "i" "float scale" 0.5\n'
        'Material "diffuse" "texture reflectance" "is"\n' + QUAD + ' "point2 uv" [0 0 1 0 1 1 0 1]'))
    # constants fold: 0.75 * (0.1, 0.2, 0.3) + 0.25
    assert raw.materials[0].reflectance == pytest.approx((0.325, 0.4, 0.475)) and raw.materials[0].reflectance_texture == -1
    t = raw.textures[raw.materials[1].reflectance_texture]
    np.testing.assert_allclose(t.image, raw.textures[0].image * 0.5, rtol=1e-6)  # sRGB-decoded, then scaled
    png(tmp_path / "b.png", [[[1, 1, 1]], [[2, 2, 2]]])
    fails(tmp_path, world('Texture "i" "spectrum" "imagemap" "string filename" "a.png"\n'
                          'Texture "j" "spectrum" "imagemap" "string filename" "b.png"\n'
                          'Texture "m" "spectrum" "mix" "texture tex1" "i" "texture tex2" "j"'), 5,
          "two different image textures")


def test_diffuse_transmission_and_conductor_k_zero(tmp_path):
    raw = load(tmp_path, world('Material "diffusetransmission" "rgb reflectance" [0.2 0.3 0.4] '
                               '"rgb transmittance" [0.6 0.5 0.4] "float scale" 0.5\n'
                               'Material "diffusetransmission"\n'
                               'Material "conductor" "rgb eta" [0.5 0.6 0.7] "rgb k" [0 0 0]'))
    a, b, c = raw.materials
    assert a.kind == "diffusetransmission" and a.reflectance == (0.2, 0.3, 0.4) and a.transmittance == (0.6, 0.5, 0.4)
    assert a.scale == 0.5 and b.reflectance == b.transmittance == (0.25,) * 3  # pbrt-v4's defaults
    assert c.kind == "conductor" and c.k == (0, 0, 0)
    fails(tmp_path, world('Material "diffusetransmission" "rgb transmittance" [0.6 1.5 0.4]'), 3, "in [0, 1]")
    fails(tmp_path, world('Material "conductor" "rgb eta" [0.5 0.6 0.7] "rgb k" [0 -1 0]'), 3, "non-negative")


def test_repeated_warnings_fold_and_strict_makes_them_errors(tmp_path, capsys):
    from jaxmcv.cli import main
    from jaxmcv.scene import load_scene
    from jaxmcv.scene._load import group_warnings

    tri = TRI + ' "normal S" [1 0 0 1 0 0 1 0 0]'
    path = write(tmp_path, world('AreaLightSource "diffuse" "rgb L" [1 1 1]\n' + "\n".join([tri] * 3)))
    scene = load_scene(path)
    ws = [w for w in scene.info.warnings if 'tangents "S" are ignored' in w]
    assert len(ws) == 3
    folded = [w for w in group_warnings(scene.info.warnings) if "tangents" in w]
    assert folded == [f'{ws[0]} (and 2 more places)'], folded
    assert main(["info", str(path)]) == 0
    assert capsys.readouterr().out.count("tangents") == 1
    with pytest.raises(SceneError, match=r"scene.pbrt:4: .*tangents.*strict: every loader warning is an error; \d+ more warnings"):
        load_scene(path, strict=True)
    assert main(["info", str(path), "--strict"]) != 0
    assert "strict" in capsys.readouterr().err


def test_light_sources_infinite_distant_point_spot(tmp_path):
    """pbrt-v4's LightSource parameters: the CTM moves point lights and turns directions; "scale",
    "illuminance" (distant: L times it; infinite: the upper-hemisphere illuminance) and "power"
    (point: I = Φ / 4π); an image must be square; goniometric is dropped with a warning."""
    from jaxmcv.scene._pbrt_materials import upper_illuminance

    raw = load(tmp_path, world('AttributeBegin\nTranslate 1 2 3\nLightSource "point" "rgb I" [1 2 3] "float scale" 2\nAttributeEnd\n'
                               'LightSource "point" "float power" 100\n'
                               'LightSource "distant" "point3 from" [0 0 0] "point3 to" [0 -1 0] "rgb L" [1 1 1] "float illuminance" 5\n'
                               'LightSource "spot" "point3 from" [0 4 0] "point3 to" [0 0 0] "float coneangle" 30 "float conedelta" 10\n'
                               'AttributeBegin\nRotate 90 1 0 0\nLightSource "infinite" "rgb L" [0.5 0.5 0.5] "float illuminance" 2\nAttributeEnd\n'
                               'LightSource "goniometric"'))
    p, q, d, spot, env = raw.lights
    assert p.kind == "point" and p.p == pytest.approx((1, 2, 3)) and p.L == pytest.approx((2, 4, 6))
    assert q.L == pytest.approx((100 / (4 * math.pi),) * 3)
    assert d.kind == "distant" and np.allclose(np.asarray(d.w) / np.linalg.norm(d.w), [0, 1, 0]) and d.L == pytest.approx((5, 5, 5))
    assert spot.kind == "spot" and spot.cos_end == pytest.approx(math.cos(math.radians(30)))
    assert spot.cos_start == pytest.approx(math.cos(math.radians(20))) and np.allclose(np.asarray(spot.w) / 4, [0, -1, 0])
    assert env.kind == "infinite" and env.image.shape == (1, 1, 3)
    assert upper_illuminance(env.image) == pytest.approx(2.0, rel=1e-3)  # a constant sky: π L
    np.testing.assert_allclose(env.to_world @ [0, 0, 1], [0, -1, 0], atol=1e-12)  # Rotate 90 about x
    assert any('LightSource "goniometric" is not supported and is dropped' in w for w in raw.warnings)
    png(tmp_path / "wide.png", [[[1, 2, 3], [4, 5, 6]]])
    fails(tmp_path, world('LightSource "infinite" "string filename" "wide.png"'), 3, "2x1", "square")
    fails(tmp_path, world('LightSource "infinite" "string filename" "sky.pfm"'), 3, "sky.pfm not found")
    fails(tmp_path, world('LightSource "distant" "point3 from" [1 1 1] "point3 to" [1 1 1]'), 3, "coincide")


# --------------------------------------------------------------------------------------------
# Area lights
# --------------------------------------------------------------------------------------------


def test_area_lights_attach_within_their_block(tmp_path):
    s = load(tmp_path, world(f'''AttributeBegin
  AreaLightSource "diffuse" "rgb L" [17 12 4] "float scale" 2 "bool twosided" true
  {QUAD}
  Shape "sphere"
  AttributeBegin
    Translate 0 0 3
    Shape "disk"
  AttributeEnd
AttributeEnd
{TRI}
AttributeBegin
  AreaLightSource "diffuse" "blackbody L" 6500
  {TRI}
AttributeEnd'''))
    lit, plain, bb = s.meshes
    assert lit.emission == (34, 24, 8) and lit.two_sided and len(lit.indices) == 2
    assert s.spheres[0].emission == (34, 24, 8) and s.disks[0].emission == (34, 24, 8)
    assert plain.emission is None and not bb.two_sided
    assert bb.emission == pytest.approx((1, 1, 1), abs=0.06)  # ~ the sRGB (D65) white


def luminance(rgb):
    return float(np.dot([0.2126, 0.7152, 0.0722], rgb))


def test_spectral_emission_is_normalised_to_luminance_like_pbrt(tmp_path):
    s = load(tmp_path, world(f'''AttributeBegin
  AreaLightSource "diffuse" "spectrum L" [300 5 800 5] "float scale" 3
  {TRI}
AttributeEnd
AttributeBegin
  AreaLightSource "diffuse" "blackbody L" [2700]
  {TRI}
AttributeEnd
AttributeBegin
  AreaLightSource "diffuse" "spectrum L" "stdillum-D65"
  {TRI}
AttributeEnd'''))
    flat, warm, d65 = (m.emission for m in s.meshes)
    assert luminance(flat) == pytest.approx(3.0, rel=0.02)  # the 5 cancels, as in pbrt-v4
    assert luminance(warm) == pytest.approx(1.0, rel=0.02) and warm[0] > warm[1] > warm[2]
    assert d65 == (1, 1, 1)


def test_area_light_errors(tmp_path):
    fails(tmp_path, world('AreaLightSource "spot"'), 3, 'AreaLightSource "spot" is not supported')
    fails(tmp_path, world('AreaLightSource "diffuse" "rgb L" [1 -1 1]'), 3, "non-negative")
    fails(tmp_path, world('AreaLightSource "diffuse" "float power" 10'), 3, '"power"')


def test_ignored_directives_and_lights_warn(tmp_path):
    s = load(tmp_path, '''Integrator "path" "integer maxdepth" [ 65 ]
Sampler "sobol" "integer pixelsamples" 16
PixelFilter "gaussian"
Accelerator "bvh"
ColorSpace "aces2065-1"
Option "bool disablepixeljitter" true
WorldBegin
MakeNamedMedium "fog" "string type" "homogeneous"
MediumInterface "fog" ""
LightSource "projection"
LightSource "goniometric"
''' + TRI)
    text = "\n".join(s.warnings)
    assert ('scene.pbrt:1: Integrator "path" is ignored (jaxmcv renders direct illumination only)'
            in text)
    for line, word in [(2, "Sampler"), (3, "PixelFilter"), (4, "Accelerator"), (5, "ColorSpace"),
                       (6, "Option"), (8, "MakeNamedMedium"), (9, "MediumInterface")]:
        assert f"scene.pbrt:{line}: {word}" in text
    assert 'scene.pbrt:10: LightSource "projection" is not supported and is dropped' in text
    assert 'scene.pbrt:11: LightSource "goniometric" is not supported and is dropped' in text
    assert len(s.meshes) == 1


def test_misc_directives_and_errors(tmp_path):
    s = load(tmp_path, world(f'ActiveTransform EndTime\nTranslate 5 0 0\nActiveTransform All\n'
                             f'TransformTimes 0 1\n{TRI}\nWorldEnd'))
    np.testing.assert_allclose(s.meshes[0].positions[1], [1, 0, 0])
    assert any("scene.pbrt:3:" in w and "motion blur" in w for w in s.warnings)
    fails(tmp_path, world('Option 3'), 3, "Option expects")
    fails(tmp_path, world('Scale 0 0 0\n' + TRI), 4, "singular")
    fails(tmp_path, world('Scale 0 0 0\nShape "disk"'), 4, "singular")
    fails(tmp_path, world('NamedMaterial'), 3, "NamedMaterial expects a quoted")
    with pytest.raises(SceneError, match="scene file not found"):
        load_pbrt(tmp_path / "nothing.pbrt")


# --------------------------------------------------------------------------------------------
# Include, Import, instancing, Attribute
# --------------------------------------------------------------------------------------------


def test_include_and_import(tmp_path):
    write(tmp_path, 'MakeNamedMaterial "m" "string type" "diffuse"\nTranslate 0 0 1\n',
          "parts/mat.pbrt")
    write(tmp_path, f'NamedMaterial "m"\nTranslate 5 0 0\n{TRI}\n', "parts/geo.pbrt")
    s = load(tmp_path, world(f'Include "parts/mat.pbrt"\nImport "parts/geo.pbrt"\n{TRI}'))
    np.testing.assert_allclose(s.meshes[0].positions[0], [5, 0, 1])
    np.testing.assert_allclose(s.meshes[1].positions[0], [0, 0, 1])  # Import's CTM does not leak
    assert s.meshes[1].material == 1  # nor its NamedMaterial: the default material follows


def test_gzipped_include(tmp_path):
    import gzip
    (tmp_path / "geo.pbrt.gz").write_bytes(gzip.compress(TRI.encode()))
    assert len(load(tmp_path, world('Include "geo.pbrt.gz"')).meshes) == 1


def test_include_errors_name_the_included_file(tmp_path):
    write(tmp_path, '\n\nShape "cone"\n', "parts/bad.pbrt")
    with pytest.raises(SceneError) as e:
        load(tmp_path, world('Include "parts/bad.pbrt"'))
    assert "bad.pbrt:3:" in str(e.value) and '"cone"' in str(e.value)
    fails(tmp_path, world('Include "../outside.pbrt"'), 3, "outside the scene folder")
    fails(tmp_path, world(f'Include "{tmp_path.parent / "x.pbrt"}"'), 3, "outside the scene folder")
    fails(tmp_path, world('Include "missing.pbrt"'), 3, "not found")
    fails(tmp_path, world('Include "scene.pbrt"'), 3, "includes itself")


def test_object_instances_and_attribute_defaults(tmp_path):
    s = load(tmp_path, world(f'''ObjectBegin "thing"
  Translate 1 0 0
  {TRI}
  Shape "sphere"
ObjectEnd
AttributeBegin
  Translate 0 10 0
  ObjectInstance "thing"
AttributeEnd
ObjectInstance "thing"
Attribute "shape" "float radius" 3
Shape "sphere"'''))
    assert len(s.meshes) == 2 and len(s.spheres) == 3
    np.testing.assert_allclose(s.meshes[0].positions[0], [1, 10, 0])
    np.testing.assert_allclose(s.meshes[1].positions[0], [1, 0, 0])
    assert s.spheres[2].radius == 3
    fails(tmp_path, world('ObjectInstance "nope"'), 3, "not defined")
    fails(tmp_path, world('ObjectBegin "a"\n' + TRI), 3, "never closed")


# --------------------------------------------------------------------------------------------
# The public scenes
# --------------------------------------------------------------------------------------------


def scene(rel):
    if not SCENES.is_dir():
        pytest.skip(f"public scenes not found at ../shared/scenes ({SCENES})")
    return load_pbrt(SCENES / rel)


def emissive_triangles(s):
    return sum(len(m.indices) for m in s.meshes if m.emission is not None)


@pytest.mark.scenes
@pytest.mark.parametrize("variant", ["scene-v4.pbrt", "scene-v4-gonsolo-64px.pbrt"])
def test_cornell_box(variant):
    s = scene(f"cornell-box/pbrt-v4/{variant}")
    assert s.name == "cornell-box" and emissive_triangles(s) == 2
    light = next(m for m in s.meshes if m.emission is not None)
    assert light.emission == (17, 12, 4) and tri_normal(light)[1] == pytest.approx(-1)
    assert {m.kind for m in s.materials} == {"diffuse"} and len(s.materials) == 8
    assert s.camera.resolution == ((1024, 1024) if variant == "scene-v4.pbrt" else (64, 64))
    c2w = s.camera.camera_to_world
    assert s.camera.fov == 19.5
    np.testing.assert_allclose(c2w @ [0, 0, 0, 1], [0, 1, 6.8, 1], atol=1e-6)
    np.testing.assert_allclose(c2w[:3, 2], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(c2w[:3, 0], [1, 0, 0], atol=1e-6)
    assert not s.spheres and not s.disks


@pytest.mark.scenes
def test_veach_mis():
    s = scene("veach-mis/pbrt-v4/scene-v4.pbrt")
    assert s.name == "veach-mis" and emissive_triangles(s) == 0 and not s.disks
    assert [sp.radius for sp in s.spheres] == [1.0, 0.5, 0.05]
    assert all(sp.emission is not None and not sp.flip_normal for sp in s.spheres)
    assert s.spheres[2].emission == (3039.6353,) * 3 and s.spheres[1].center == (0, 6.5, 0)
    kinds = [m.kind for m in s.materials]
    assert kinds.count("conductor") == 4 and kinds.count("diffuse") == 2
    rough = {m.name: m.alpha for m in s.materials if m.kind == "conductor"}
    assert rough == {"Smooth": (0.01, 0.01), "Glossy": (0.05, 0.05), "Rough": (0.1, 0.1),
                     "SuperRough": (0.25, 0.25)}  # remaproughness false
    c2w = s.camera.camera_to_world
    assert s.camera.resolution == (1280, 720)
    np.testing.assert_allclose(c2w @ [0, 0, 0, 1], [28.2792, 3.5, 0, 1], atol=1e-5)
    np.testing.assert_allclose(c2w[:3, 2], [-1, 0, 0], atol=1e-6)  # looking down world -x


@pytest.mark.scenes
def test_staircase2():
    s = scene("staircase2/pbrt-v4/scene-v4.pbrt")
    assert s.name == "staircase2" and emissive_triangles(s) == 16
    assert len(s.disks) == 5 and all(d.emission == (1.5, 1.5, 1.5) for d in s.disks)
    assert all(d.normal == pytest.approx((0, 0, 1), abs=1e-6) for d in s.disks)
    by_name = {m.name: m for m in s.materials if m.name}
    assert by_name["Glass"].kind == "dielectric" and by_name["Metal"].kind == "conductor"
    assert by_name["Wood"].kind == "coateddiffuse" and by_name["Wood"].alpha == (0.1, 0.1)
    assert by_name["Wallpaper"].kind == "diffuse" and by_name["Wallpaper"].reflectance_texture >= 0
    assert len(s.textures) == 3 and all(t.source.endswith(".jpg") for t in s.textures)
    assert all(t.image.min() >= 0 and t.image.max() <= 1 for t in s.textures)
    assert sum("not found; using" in w for w in s.warnings) == 3
    assert any("MediumInterface" in w for w in s.warnings)
    assert s.camera.fov == 70 and s.camera.resolution == (1024, 1024)
    textured = [m for m in s.meshes if s.materials[m.material].reflectance_texture >= 0]
    assert textured and all(m.uvs is not None for m in textured)


# --------------------------------------------------------------------------------------------
# Issue 12: bad input
# --------------------------------------------------------------------------------------------


def test_non_finite_or_float32_overflowing_vertex_names_the_line_and_the_files_value(tmp_path):
    fails(tmp_path, world('Shape "trianglemesh"\n "point3 P" [0 0 0 1e39 0 0 0 1 0]'), 4,
          '"point3 P", vertex 1 is [1e+39, 0.0, 0.0]', "float32 range")
    # the value as written, not as transformed (Scale -1 would show -inf)
    fails(tmp_path, world('Scale -1 1 1\nShape "trianglemesh" "point3 P" [0 0 0 inf 0 0 0 1 0]'), 4,
          "vertex 1 is [inf, 0.0, 0.0]")
    fails(tmp_path, world(f'Scale 1e30 1 1\n{TRI.replace("1 0 0", "1e10 0 0")}'), 4,
          "vertex 1 [10000000000.0, 0.0, 0.0] becomes [1e+40, 0.0, 0.0] under the current transform")


def test_unknown_option_is_refused(tmp_path):
    with pytest.raises(SceneError, match="unknown option 'foo'; a .pbrt file accepts resolution") as e:
        load(tmp_path, world(TRI), foo=3)
    assert e.value.where.endswith("scene.pbrt")


def test_empty_file_says_so(tmp_path):
    with pytest.raises(SceneError, match="the file is empty") as e:
        load(tmp_path, "# nothing but a comment\n")
    assert e.value.where.endswith("scene.pbrt")
