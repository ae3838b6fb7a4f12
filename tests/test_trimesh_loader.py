"""Tests of jaxmcv.scene._trimesh: OBJ+MTL, PLY and glTF/GLB → RawScene."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from jaxmcv.errors import SceneError
from jaxmcv.scene._raw import RawCamera, look_at
from jaxmcv.scene._trimesh import SUPPORTED_EXTENSIONS, frame_bounds, load_mesh_file, look_at_rh

SCENES = Path(__file__).resolve().parents[1].parent / "shared" / "scenes"
MCGUIRE = SCENES / "cornell-box" / "mcguire-obj" / "CornellBox-Original.obj"


def geometric_normals(mesh) -> np.ndarray:
    p = mesh.positions[mesh.indices]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def n_lights(scene) -> int:
    return sum(len(m.indices) for m in scene.meshes if m.emission is not None)


# ------------------------------------------------------------------------------- McGuire box


@pytest.mark.scenes
@pytest.mark.skipif(not MCGUIRE.exists(), reason=f"public scenes not found at {SCENES}")
def test_mcguire_cornell_box():
    scene = load_mesh_file(MCGUIRE)
    by_name = {scene.materials[m.material].name: m for m in scene.meshes}
    assert set(by_name) == {"light", "tallBox", "shortBox", "leftWall", "rightWall", "backWall", "ceiling", "floor"}
    light = by_name["light"]
    assert light.emission == (17.0, 12.0, 4.0)  # Ke of the MTL
    assert n_lights(scene) == len(light.indices) == 2
    assert [m for m in scene.meshes if m.emission is not None] == [light]
    np.testing.assert_allclose(geometric_normals(light), [[0, -1, 0]] * 2, atol=1e-12)  # emits down
    left = scene.materials[by_name["leftWall"].material]
    assert left.reflectance == (0.63, 0.065, 0.05)  # Kd floats, not 8-bit
    # the file's relative indices (f -4 -3 -2 -1) refer to the preceding vertices
    np.testing.assert_allclose(by_name["leftWall"].positions[:, 0].max(), -0.99)
    np.testing.assert_allclose(by_name["tallBox"].positions[:, 1].max(), 1.2)
    assert scene.warnings == []
    cam = scene.camera
    assert cam.resolution == (512, 512) and cam.fov == 40.0
    assert cam.camera_to_world[2, 3] > 3  # in front of the open side (+z)
    np.testing.assert_allclose(cam.camera_to_world[:3, 0], [1, 0, 0], atol=1e-12)  # red wall (-x) on the left


# ------------------------------------------------------------------------------- generated OBJ

MTL = """\
newmtl white
Kd 0.123456 0.5 0.75
Ks 0 0 0
Ke 0 0 0
newmtl lamp
Kd 0.0 0.0 0.0
Ke 3.5 2 1
newmtl shiny
Kd 0.2 0.2 0.2
Ks 0.5 0.5 0.5
Ns 50
newmtl tex
Kd 1 1 1
map_Kd tex.png
"""

OBJ = """\
mtllib scene.mtl
# a floor quad, then a lamp triangle that uses relative indices after it
v -1 0 -1
v 1 0 -1
v 1 0 1
v -1 0 1
vt 0 0
vt 1 0
vt 1 1
vt 0 1
usemtl white
f 1 4 3 2
v -0.1 1 -0.1
v 0.1 1 -0.1
v 0 1 0.1
usemtl lamp
f -3 -2 -1
usemtl shiny
f 1 2 5
usemtl tex
f 1/1 2/2 3/3
"""


@pytest.fixture
def obj_file(tmp_path):
    (tmp_path / "scene.mtl").write_text(MTL)
    (tmp_path / "scene.obj").write_text(OBJ)
    Image.fromarray(np.full((2, 4, 3), 188, np.uint8)).save(tmp_path / "tex.png")
    return tmp_path / "scene.obj"


def test_obj_materials_and_lights(obj_file):
    scene = load_mesh_file(obj_file)
    mats = {scene.materials[m.material].name: (m, scene.materials[m.material]) for m in scene.meshes}
    assert mats["white"][1].reflectance == (0.123456, 0.5, 0.75)
    assert mats["white"][0].emission is None
    lamp, lamp_mat = mats["lamp"]
    assert lamp.emission == (3.5, 2.0, 1.0) and lamp_mat.reflectance == (0.0, 0.0, 0.0)
    assert n_lights(scene) == 1
    np.testing.assert_allclose(lamp.positions[lamp.indices[0]], [[-0.1, 1, -0.1], [0.1, 1, -0.1], [0, 1, 0.1]])
    np.testing.assert_allclose(geometric_normals(lamp), [[0, -1, 0]])  # winding as written
    assert all(m.kind == "diffuse" for m in scene.materials)
    assert any("shiny" in w and "Ks" in w for w in scene.warnings)
    tex_mat = mats["tex"][1]
    assert tex_mat.reflectance_texture == 0 and len(scene.textures) == 1
    img = scene.textures[0].image
    assert img.shape == (2, 4, 3)
    np.testing.assert_allclose(img, ((188 / 255 + 0.055) / 1.055) ** 2.4)  # sRGB decoded
    assert mats["tex"][0].uvs is not None


def test_obj_without_mtl_is_default_diffuse(tmp_path):
    f = tmp_path / "tri.obj"
    f.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")
    scene = load_mesh_file(f)
    (mesh,) = scene.meshes
    assert mesh.emission is None and scene.materials[0].reflectance == (0.5, 0.5, 0.5)
    np.testing.assert_allclose(mesh.normals, [[0, 0, 1]] * 3)


# ------------------------------------------------------------------------------- PLY


def test_ply_with_normals_and_uvs(tmp_path):
    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(uv=np.linspace(0, 1, 16).reshape(8, 2))
    _ = box.vertex_normals
    box.export(tmp_path / "box.ply", include_attributes=True)
    scene = load_mesh_file(tmp_path / "box.ply", resolution=(64, 32))
    (mesh,) = scene.meshes
    assert mesh.indices.shape == (12, 3) and mesh.emission is None
    np.testing.assert_allclose(mesh.positions, box.vertices, atol=1e-6)
    np.testing.assert_array_equal(mesh.indices, box.faces)
    np.testing.assert_allclose(mesh.normals, box.vertex_normals, atol=1e-6)
    np.testing.assert_allclose(mesh.uvs, np.linspace(0, 1, 16).reshape(8, 2), atol=1e-6)
    assert scene.materials[0].kind == "diffuse" and scene.materials[0].reflectance == (0.5, 0.5, 0.5)
    assert scene.camera.resolution == (64, 32)


def test_plain_ply_has_no_attributes(tmp_path):
    trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False).export(tmp_path / "t.ply")
    (mesh,) = load_mesh_file(tmp_path / "t.ply").meshes
    assert mesh.normals is None and mesh.uvs is None


# ------------------------------------------------------------------------------- glTF


def test_glb_from_trimesh(tmp_path):
    from trimesh.visual.material import PBRMaterial

    lamp = trimesh.Trimesh([[0, 2, 0], [0, 2, 1], [1, 2, 0]], [[0, 1, 2]], process=False)
    lamp.visual = trimesh.visual.TextureVisuals(material=PBRMaterial(name="glow", baseColorFactor=[0.2, 0.4, 0.6, 1], emissiveFactor=[1.0, 0.5, 0.25]))
    floor = trimesh.creation.box()
    floor.visual = trimesh.visual.TextureVisuals(material=PBRMaterial(name="floor", baseColorFactor=[0.8, 0.8, 0.8, 1]))
    ts = trimesh.Scene()
    ts.add_geometry(lamp, node_name="lamp", transform=trimesh.transformations.translation_matrix([3, 0, 0]))
    ts.add_geometry(floor, node_name="floor")
    ts.export(tmp_path / "s.glb")
    scene = load_mesh_file(tmp_path / "s.glb")
    assert len(scene.meshes) == 2 and n_lights(scene) == 1
    (lm,) = [m for m in scene.meshes if m.emission is not None]
    np.testing.assert_allclose(lm.emission, (1.0, 0.5, 0.25))
    np.testing.assert_allclose(lm.positions[:, 0].min(), 3.0)  # node transform applied
    np.testing.assert_allclose(scene.materials[lm.material].reflectance, (0.2, 0.4, 0.6), atol=1 / 255)


def write_gltf(path: Path, *, mirror: bool) -> None:
    """One triangle in the xz plane emitting up (+y), under a node at y=2 that may mirror x."""
    pos = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0]], np.float32)
    idx = np.array([0, 1, 2], np.uint16)
    blob = pos.tobytes() + idx.tobytes()
    uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "translation": [0, 2, 0], **({"scale": [-1, 1, 1]} if mirror else {})}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0}]}],
        "materials": [{
            "name": "lamp",
            "pbrMetallicRoughness": {"baseColorFactor": [0.123, 0.456, 0.789, 1.0], "metallicFactor": 0.0},
            "emissiveFactor": [1.0, 0.5, 0.25],
            "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": 4.0}},
        }],
        "extensionsUsed": ["KHR_materials_emissive_strength"],
        "buffers": [{"byteLength": len(blob), "uri": uri}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36, "byteLength": 6}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 0, 1]},
            {"bufferView": 1, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
    }
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("mirror", [False, True])
def test_gltf_factors_strength_and_winding(tmp_path, mirror):
    write_gltf(tmp_path / "lamp.gltf", mirror=mirror)
    scene = load_mesh_file(tmp_path / "lamp.gltf")
    (mesh,) = scene.meshes
    assert scene.materials[0].reflectance == (0.123, 0.456, 0.789)  # exact floats from the JSON
    assert mesh.emission == (4.0, 2.0, 1.0)  # emissiveFactor × emissiveStrength
    np.testing.assert_allclose(mesh.positions[:, 1], 2.0)
    # (0,0,0),(0,0,1),(1,0,0): cross((0,0,1),(1,0,0)) = (0,1,0); mirroring x must not flip the side
    np.testing.assert_allclose(geometric_normals(mesh), [[0, 1, 0]], atol=1e-12)


# ------------------------------------------------------------------------------- cameras


def test_auto_framing_fits_bounding_box():
    lo, hi = np.array([-1.0, 0.0, -3.0]), np.array([2.0, 1.0, 0.5])
    cam = frame_bounds(lo, hi, fov=30.0, resolution=(100, 50))
    m = cam.camera_to_world
    world_to_cam = np.linalg.inv(m)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    pc = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    assert np.all(pc[:, 2] > 0)
    tan = math.tan(math.radians(15.0))
    assert np.all(np.abs(pc[:, :2] / pc[:, 2:]) <= tan + 1e-12)
    np.testing.assert_allclose(m[:3, 2], [0, 0, -1], atol=1e-12)  # looks down -z from +z
    np.testing.assert_allclose(m[:3, 0], [1, 0, 0], atol=1e-12)  # +x on the right


def test_look_at_rh_mirrors_pbrt_look_at():
    a, b = look_at_rh((0, 0, 5), (0, 0, 0), (0, 1, 0)), look_at((0, 0, 5), (0, 0, 0), (0, 1, 0))
    np.testing.assert_allclose(a[:3, 0], -b[:3, 0])
    np.testing.assert_allclose(a[:, 1:], b[:, 1:])


def test_camera_arguments(obj_file):
    cam = load_mesh_file(obj_file, camera=dict(eye=(0, 1, 4), target=(0, 0.5, 0)), fov=25, resolution=(30, 20)).camera
    assert cam.fov == 25 and cam.resolution == (30, 20)
    np.testing.assert_allclose(cam.camera_to_world[:3, 3], [0, 1, 4])
    cam = load_mesh_file(obj_file, camera=dict(eye=(0, 1, 4), target=(0, 0.5, 0), up=(0, 1, 0), fov=60)).camera
    assert cam.fov == 60
    raw = RawCamera(np.eye(4), 33.0, (8, 8), "mine")
    assert load_mesh_file(obj_file, camera=raw).camera is raw
    with pytest.raises(SceneError, match="eye, target"):
        load_mesh_file(obj_file, camera=dict(eye=(0, 1, 4)))
    with pytest.raises(SceneError, match="coincide"):
        load_mesh_file(obj_file, camera=dict(eye=(0, 1, 4), target=(0, 1, 4)))


# ------------------------------------------------------------------------------- errors


def test_missing_file(tmp_path):
    with pytest.raises(SceneError, match="not found") as e:
        load_mesh_file(tmp_path / "nope.obj")
    assert "nope.obj" in e.value.where


def test_unsupported_extension_lists_supported(tmp_path):
    f = tmp_path / "mesh.stl"
    f.write_text("solid x\nendsolid x\n")
    with pytest.raises(SceneError) as e:
        load_mesh_file(f)
    assert "mesh.stl" in str(e.value) and all(x in str(e.value) for x in SUPPORTED_EXTENSIONS)


@pytest.mark.parametrize(
    "text, line, match",
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 7\n", 5, "v 7"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 0\n", 4, "1-based"),
        ("v 0 0 0\nf -1 -2 -3\nv 1 0 0\nv 0 1 0\n", 2, "v -2"),
        ("v 0 0 0\nv 1 zz 0\nv 0 1 0\nf 1 2 3\n", 2, "finite numbers"),
        ("v 0 0 0\nv 1 0 0\nf 1 2\n", 3, "3 or more"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/a 2 3\n", 4, "integers"),
        ("hello world\nthis is not an obj\n", 1, "unknown OBJ statement"),
    ],
)
def test_malformed_obj_names_the_line(tmp_path, text, line, match):
    f = tmp_path / "bad.obj"
    f.write_text(text)
    with pytest.raises(SceneError, match=match) as e:
        load_mesh_file(f)
    assert e.value.where == f"{f}:{line}"


def test_binary_garbage_obj(tmp_path):
    f = tmp_path / "garbage.obj"
    f.write_bytes(b"v 0 0 0\n\x89PNG\x00\xff\xfe garbage")
    with pytest.raises(SceneError, match="binary data") as e:
        load_mesh_file(f)
    assert e.value.where == f"{f}:2"


def test_no_triangles(tmp_path):
    f = tmp_path / "points.obj"
    f.write_text("# only vertices\nv 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(SceneError, match="no triangles"):
        load_mesh_file(f)


def test_truncated_binary_ply(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    mesh.export(tmp_path / "good.ply")
    data = (tmp_path / "good.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) - 37])
    with pytest.raises(SceneError, match="truncated") as e:
        load_mesh_file(tmp_path / "cut.ply")
    assert "cut.ply" in e.value.where


@pytest.mark.parametrize(
    "data, line, match",
    [
        (b"this is not ply\n", 1, "first line 'ply'"),
        (b"ply\nformat binary 1.0\nend_header\n", 2, "format"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\nxyz\nend_header\n", 4, "bad PLY header"),
        (b"ply\nformat ascii 1.0\nelement vertex three\nend_header\n", 3, "element <name> <count>"),
    ],
)
def test_malformed_ply_header(tmp_path, data, line, match):
    f = tmp_path / "bad.ply"
    f.write_bytes(data)
    with pytest.raises(SceneError, match=match) as e:
        load_mesh_file(f)
    assert e.value.where == f"{f}:{line}"


def test_ply_face_out_of_range(tmp_path):
    f = tmp_path / "bad.ply"
    f.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n")
    with pytest.raises(SceneError, match=r"expected \[0, 2\]|cannot be read"):
        load_mesh_file(f)


def test_malformed_glb(tmp_path):
    f = tmp_path / "bad.glb"
    f.write_bytes(b"glTF\x02\x00\x00\x00garbage-garbage-garbage")
    with pytest.raises(SceneError, match="glTF") as e:
        load_mesh_file(f)
    assert "bad.glb" in e.value.where


@pytest.mark.scenes
@pytest.mark.skipif(not MCGUIRE.exists(), reason=f"public scenes not found at {SCENES}")
def test_mcguire_glossy_warns_and_stays_diffuse():
    scene = load_mesh_file(MCGUIRE.with_name("CornellBox-Glossy.obj"))
    assert n_lights(scene) == 2 and all(m.kind == "diffuse" for m in scene.materials)
    assert any("Ks" in w and "treated as diffuse" in w for w in scene.warnings)


# ------------------------------------------------------------------------------- issue 12: bad input


TWO_LIGHTS_OBJ = "mtllib lamps.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 0 1 1\n" \
                 "usemtl a\nf 1 2 3\nusemtl b\nf 4 5 6\n"


@pytest.mark.parametrize("key, values, bad", [("Ke", "nan 50 50", "nan"), ("Ke", "1e39 0 0", "1e39"),
                                              ("Kd", "0.5 inf 0.5", "inf")])
def test_non_finite_mtl_colour_names_the_mtl_line(tmp_path, key, values, bad):
    """Ke nan used to drop the light silently (max() with NaN)."""
    (tmp_path / "lamps.obj").write_text(TWO_LIGHTS_OBJ)
    (tmp_path / "lamps.mtl").write_text(f"newmtl a\nKe 1 1 1\n\nnewmtl b\nKd 0.5 0.5 0.5\nKe 2 2 2\n{key} {values}\n")
    with pytest.raises(SceneError, match=f"'{key}' has the value '{bad}'; expected finite numbers") as e:
        load_mesh_file(tmp_path / "lamps.obj")
    assert e.value.where == f"{tmp_path / 'lamps.mtl'}:7"


@pytest.mark.parametrize("name, why", [("gone.mtl", "is not found beside the OBJ"),
                                       ("../lamps.mtl", "lies outside the OBJ's folder")])
def test_missing_or_outside_mtllib_is_a_warning_naming_the_obj_line(tmp_path, name, why):
    (tmp_path / "lamps.mtl").write_text("newmtl a\nKe 1 1 1\n")  # outside scene/, the OBJ's folder
    (tmp_path / "scene").mkdir()
    obj = tmp_path / "scene" / "lamps.obj"
    obj.write_text("# two lamps\n" + TWO_LIGHTS_OBJ.replace("lamps.mtl", name))
    scene = load_mesh_file(obj)
    assert n_lights(scene) == 0
    assert [w for w in scene.warnings if w.startswith(f"{obj}:2: mtllib '{name}' {why}")], scene.warnings


@pytest.mark.parametrize("ext, text, where, what", [
    (".obj", "v 0 0 0\nv 1e39 0 0\nv 0 1 0\nf 1 2 3\n", ":2", "'v 1e39 0 0'"),
    (".obj", "v 0 0 0\nv 1 0 0\nv 0 -inf 0\nf 1 2 3\n", ":3", "'v 0 -inf 0'"),
    (".ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\n"
             "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1e39 0 0\n0 1 0\n3 0 1 2\n",
     " (", "vertex 1 is [1e+39, 0.0, 0.0]"),
])
def test_non_finite_or_float32_overflowing_vertex_names_the_file(tmp_path, ext, text, where, what):
    f = tmp_path / f"big{ext}"
    f.write_text(text)
    with pytest.raises(SceneError, match="float32 range") as e:
        load_mesh_file(f)
    assert str(e.value).startswith(f"{f}{where}") and what in str(e.value), str(e.value)
