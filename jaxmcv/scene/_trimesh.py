"""Triangle-mesh files (OBJ+MTL, PLY, glTF/GLB) → `RawScene`, through trimesh.

Files are loaded with ``trimesh.load(..., force="scene", process=False)``: vertices and face winding
stay as written, and a multi-material OBJ or a multi-primitive glTF keeps one geometry per material.
Every geometry instance of the scene graph becomes one world-space `RawMesh`.

Materials (all become "diffuse"; docs/design.md §7)
- OBJ+MTL: reflectance = ``Kd`` as floats (``material.kwargs['kd']``, not trimesh's 8-bit
  ``diffuse``), in [0, 1]; emission = ``Ke`` (non-negative): a material with a non-zero ``Ke`` makes
  each of its triangles a light. ``map_Kd`` becomes a `RawTexture` (sRGB-decoded to linear) that
  replaces ``Kd``; one that trimesh drops (missing, outside the OBJ's folder, not a readable image)
  is a warning naming the MTL line, as is a ``usemtl`` of an undefined material. A material with a
  non-zero ``Ks`` (Phong specular, with ``Ns``) is treated as diffuse, with a warning.
- PLY: diffuse 0.5; per-vertex normals (nx, ny, nz) and uvs (s, t / u, v) are kept when present.
- glTF: reflectance = ``baseColorFactor`` (rgb, linear; read from the file's JSON, not trimesh's
  8-bit copy), or ``baseColorTexture`` (sRGB-decoded) which replaces the factor; emission =
  ``emissiveFactor`` × ``KHR_materials_emissive_strength.emissiveStrength``. Metallic/roughness
  are ignored (warning when metallicFactor > 0 is written explicitly). ``doubleSided`` emitters
  emit on both sides.
- Geometry without any material: diffuse 0.5.

Orientation: OBJ and glTF are right-handed with +y up. A node transform with a negative
determinant reverses the world-space winding, so its triangles are re-wound (glTF's rule) to keep
the emitting side of ``cross(p1 - p0, p2 - p0)`` the one the file meant.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._raw import (F32_MAX, RawCamera, RawMaterial, RawMesh, RawScene, RawTexture, clip,
                               far_vertex_message, first_bad_vertex, look_at_rh)

SUPPORTED_EXTENSIONS = (".obj", ".ply", ".gltf", ".glb")
DEFAULT_FOV = 40.0  # degrees, shorter image axis
_DEFAULT_REFLECTANCE = (0.5, 0.5, 0.5)

# Statements of the OBJ format (geometry, grouping, display, free-form); anything else is garbage.
_OBJ_KEYWORDS = frozenset(
    "v vt vn vp f l p o g s mg usemtl mtllib usemap maplib cstype deg bmat step curv curv2 surf "
    "parm trim hole scrv sp end con lod shadow_obj trace_obj bevel c_interp d_interp ctech stech "
    "call csh".split()
)
_PLY_HEADER_WORDS = ("element", "property", "comment", "obj_info")
_MTL_NUMBERS = frozenset("ka kd ks ke tf ns ni d tr".split())  # MTL statements holding numbers


# --------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------


def load_mesh_file(path, *, camera=None, resolution=(512, 512), fov=None) -> RawScene:
    """Load an OBJ(+MTL), PLY, glTF or GLB file into a `RawScene`.

    camera
      - a `RawCamera`: used as is;
      - a dict ``eye, target[, up=(0, 1, 0)][, fov]``: a right-handed look-at (see `look_at_rh`);
      - None: auto-framing. Let c be the centre of the world bounding box and r its half diagonal
        (the bounding sphere). The eye is at ``c + (0, 0, d)`` with ``d = r / sin(fov / 2)``,
        looking at c with +y up, so the bounding sphere just fits the fov on the shorter image axis
        and world +x is on the right of the image.
    resolution: (W, H) pixels (None: 512x512).  fov: degrees on the shorter axis (default 40) for auto-framing or
    a camera dict without one.

    Raises `SceneError` ("file[:line]: what was found, what was expected") for a missing file, an
    unsupported extension, a malformed file (NaN, infinite or float32-overflowing numbers included,
    in the OBJ's MTL too), or a file without triangles. An ``mtllib`` that is not read is a warning.
    """
    path = Path(path)
    where = str(path)
    ext = path.suffix.lower()
    try:
        why = None if path.is_file() else "file not found" if not path.exists() else "not a regular file"
    except (OSError, ValueError) as e:  # a name longer than the filesystem takes, a NUL byte
        why = f"cannot be read ({getattr(e, 'strerror', None) or e})"
    if why is not None:
        raise SceneError(clip(where, 200), why)
    if ext not in SUPPORTED_EXTENSIONS:
        raise SceneError(
            where,
            f"unsupported extension '{path.suffix}'; supported: {', '.join(SUPPORTED_EXTENSIONS)}",
        )
    warnings: list[str] = []
    mtllibs: list[tuple[int, str]] = []
    usemtls: list[tuple[int, str]] = []
    obj_text = _check_obj_text(path, mtllibs, usemtls) if ext == ".obj" else None
    mtl = _check_mtllibs(path, mtllibs, warnings) if mtllibs else {}
    for no, name in usemtls:
        if mtl is not None and name not in mtl:
            why = (f"names a material that its mtllib '{clip(mtllibs[0][1])}' does not define" if mtllibs else
                   "names a material, but the OBJ has no mtllib")
            warnings.append(f"{path}:{no}: usemtl '{clip(name)}' {why}; its faces are diffuse 0.5")
    if ext == ".ply":
        _check_ply_header(path)
    gltf_mats = _gltf_materials(path) if ext in (".gltf", ".glb") else None

    tscene = _trimesh_load(path, obj_text)
    materials: list[RawMaterial] = []
    textures: list[RawTexture] = []
    by_material: dict[int, tuple[int, tuple | None, bool]] = {}  # id(trimesh material) → row
    meshes: list[RawMesh] = []
    for node in tscene.graph.nodes_geometry:
        transform, geom_name = tscene.graph[node]
        geom = tscene.geometry[geom_name]
        faces = getattr(geom, "faces", None)
        if faces is None or len(faces) == 0:
            continue  # point clouds, line sets
        src = f"{where} ({clip(geom_name)})"
        key = id(getattr(geom.visual, "material", None))
        if key not in by_material:
            mat, emission, two_sided = _convert_material(geom, ext, src, gltf_mats, textures, warnings, mtl)
            by_material[key] = (len(materials), emission, two_sided)
            materials.append(mat)
        m, emission, two_sided = by_material[key]
        mesh = _convert_mesh(geom, np.asarray(transform, float), m, src)
        mesh.emission, mesh.two_sided = emission, two_sided
        meshes.append(mesh)
    if ext == ".ply" and (not meshes or _fewer_than_declared(path, tscene)):
        _check_ply_data(path)  # trimesh reads a truncated ASCII PLY as fewer (or no) elements
    if not meshes:
        raise SceneError(where, "no triangles found; expected at least one triangle or polygon face")

    lo = np.min([mm.positions.min(axis=0) for mm in meshes], axis=0)
    hi = np.max([mm.positions.max(axis=0) for mm in meshes], axis=0)
    cam = _camera_from_arg(camera, lo, hi, resolution, fov)
    return RawScene(meshes=meshes, materials=materials, camera=cam, textures=textures,
                    warnings=warnings, name=path.stem, source=where)


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


def frame_bounds(lo, hi, *, fov=DEFAULT_FOV, resolution=(512, 512), source="auto-framing") -> RawCamera:
    """Camera that sees the bounding sphere of the box [lo, hi] (3,) from +z; rule in `load_mesh_file`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    d = r / math.sin(math.radians(fov) / 2)
    m = look_at_rh(c + np.array([0.0, 0.0, d]), c, (0.0, 1.0, 0.0))
    return RawCamera(m, float(fov), _resolution(resolution), source)


def _resolution(resolution) -> tuple[int, int]:
    if resolution is None:
        return (512, 512)
    try:
        w, h = (int(x) for x in resolution)
    except (TypeError, ValueError):
        raise SceneError("resolution", f"expected (W, H) positive integers, got {resolution!r}") from None
    if w < 1 or h < 1:
        raise SceneError("resolution", f"expected (W, H) positive integers, got {resolution!r}")
    return w, h


def _camera_from_arg(camera, lo, hi, resolution, fov) -> RawCamera:
    fov = DEFAULT_FOV if fov is None else float(fov)
    if camera is None:
        return frame_bounds(lo, hi, fov=fov, resolution=resolution)
    if isinstance(camera, RawCamera):
        return camera
    if isinstance(camera, dict):
        unknown = set(camera) - {"eye", "target", "up", "fov"}
        if unknown or not {"eye", "target"} <= set(camera):
            raise SceneError("camera", f"expected a dict with eye, target[, up, fov], got keys {sorted(camera)}")
        try:
            m = look_at_rh(camera["eye"], camera["target"], camera.get("up", (0.0, 1.0, 0.0)))
        except ValueError as e:
            raise SceneError("camera", str(e)) from None
        return RawCamera(m, float(camera.get("fov", fov)), _resolution(resolution), "camera argument")
    raise SceneError("camera", f"expected a RawCamera, a dict or None, got {type(camera).__name__}")


# --------------------------------------------------------------------------------------------
# Validation before trimesh (trimesh's own errors carry no line numbers)
# --------------------------------------------------------------------------------------------


def _check_obj_text(path: Path, mtllibs: list | None = None, usemtls: list | None = None) -> bytes | None:
    """Check an OBJ file; return its text with relative (negative) face indices made absolute, or
    None when it has none. Appends (line, name) of each ``mtllib`` statement to ``mtllibs``, and of
    each ``usemtl`` to ``usemtls``.

    Raises SceneError "file:line" on a non-text line, an unknown statement, a bad number (NaN,
    infinite or beyond float32 range included), or a face index 0 / out of range (OBJ indices are
    1-based; -k is the k-th element defined before the face). trimesh 5 resolves -k against the
    end of the file instead (mikedh/trimesh#2364), which scrambles files such as McGuire's Cornell
    box; hence the rewrite.
    """
    counts = {"v": 0, "vt": 0, "vn": 0}
    forward: list[tuple[int, int, str]] = []  # (line, index, kind) of positive indices, checked at EOF
    lines = path.read_bytes().split(b"\n")
    rewritten = False
    for no, raw in enumerate(lines, start=1):
        where = f"{path}:{no}"
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise SceneError(where, "binary data in an OBJ file; expected text") from None
        if "\x00" in line:
            raise SceneError(where, "binary data in an OBJ file; expected text")
        tok = line.split("#", 1)[0].split()
        if not tok:
            continue
        key = tok[0]
        if key not in _OBJ_KEYWORDS:
            raise SceneError(where, f"unknown OBJ statement '{key[:40]}'; expected v, vt, vn, f, o, g, usemtl, mtllib, ...")
        if key in counts:
            need = {"v": 3, "vt": 1, "vn": 3}[key]
            try:
                vals = [float(x) for x in tok[1:]]
            except ValueError:
                vals = []
            if len(vals) < need or not np.all(np.abs(vals) <= F32_MAX):
                raise SceneError(where, f"'{key}' expects {need} or more finite numbers within float32 range "
                                        f"(|x| <= 3.4e38), got '{line.strip()[:80]}'")
            counts[key] += 1
        elif key == "mtllib" and mtllibs is not None:
            mtllibs.append((no, line.split(None, 1)[1].strip() if len(tok) > 1 else ""))
        elif key == "usemtl" and usemtls is not None and len(tok) > 1:
            usemtls.append((no, " ".join(tok[1:])))
        elif key == "f":
            if len(tok) < 4:
                raise SceneError(where, f"a face needs 3 or more vertices, got '{line.strip()[:80]}'")
            corners = [_obj_corner(c, counts, no, where, forward) for c in tok[1:]]
            if any(c != t for c, t in zip(corners, tok[1:])):
                lines[no - 1] = ("f " + " ".join(corners)).encode()
                rewritten = True
    for no, i, kind in forward:
        if i > counts[kind]:
            raise SceneError(f"{path}:{no}", f"face references {kind} {i}, but the file defines only {counts[kind]}")
    return b"\n".join(lines) if rewritten else None


def _obj_corner(corner: str, counts: dict, no: int, where: str, forward: list) -> str:
    """One face corner "v[/vt][/vn]" checked, with negative indices made absolute."""
    parts = corner.split("/")
    if len(parts) > 3:
        raise SceneError(where, f"face index '{clip(corner)}' is not v, v/vt, v//vn or v/vt/vn")
    out = []
    for kind, s in zip(("v", "vt", "vn"), parts):
        if s == "" and kind != "v":
            out.append(s)
            continue
        if not re.fullmatch(r"[+-]?\d+", s):
            raise SceneError(where, f"face index '{clip(corner)}' is not v, v/vt, v//vn or v/vt/vn integers")
        if len(s) > 18:  # beyond any count of elements (and int() refuses 4300 digits)
            raise SceneError(where, f"face references {kind} {clip(s)}, but only {counts[kind]} {kind} are defined")
        i = int(s)
        if i == 0 or -i > counts[kind]:
            raise SceneError(where, f"face references {kind} {i}, but only {counts[kind]} {kind} are defined before it (indices are 1-based)")
        if i > 0:
            forward.append((no, i, kind))
        out.append(str(i if i > 0 else counts[kind] + i + 1))
    return "/".join(out)


def _check_mtllibs(path: Path, mtllibs: list[tuple[int, str]], warnings: list[str]) -> dict | None:
    """Warn about each ``mtllib`` that is not read (trimesh reads only the first, and only from
    inside the OBJ's folder); check the one that is (`_check_mtl`). Returns `_check_mtl`'s
    materials, or None when it is not read (its warning covers every usemtl)."""
    root = path.parent.resolve()
    (no, name), rest = mtllibs[0], mtllibs[1:]
    for n, other in rest:
        warnings.append(f"{path}:{n}: mtllib '{clip(other)}' is ignored; only the first mtllib ('{clip(name)}') "
                        "is read")
    found = _resolve_mtl(root, name)
    if found is None:
        outside = name and not _inside(root, name)
        why = "lies outside the OBJ's folder and is not read" if outside else "is not found beside the OBJ"
        warnings.append(f"{path}:{no}: mtllib '{clip(name)}' {why}; its materials and lights are missing "
                        "(every face is diffuse 0.5)")
        return None
    return _check_mtl(found, path.parent / found.relative_to(root), root, warnings)


def _inside(root: Path, name: str) -> bool:
    try:
        return (root / name.strip()).resolve().is_relative_to(root)
    except (OSError, ValueError):
        return False


def _resolve_mtl(root: Path, name: str) -> Path | None:
    """The file trimesh reads for ``mtllib name`` (its FilePathResolver.get): the first of name,
    name without a leading "/" and its base name that exists inside ``root``."""
    for c in (name, name.lstrip("/"), Path(name).name):
        try:
            p = (root / c).resolve()
            if c and p.is_relative_to(root) and p.is_file():
                return p
        except (OSError, ValueError):  # a name too long, a NUL byte
            continue
    return None


def _texture_problem(root: Path, name: str) -> str | None:
    """Why trimesh drops the texture ``map_Kd name`` (it resolves it as the MTL: the first of name,
    name without a leading "/" and its base name that exists inside ``root``, the OBJ's folder, then
    opens it with Pillow), or None when it reads it."""
    import os

    from PIL import Image

    name = name.strip()
    hint = " (map_Kd options such as -s, -o or -bm are not supported)" if name.startswith("-") else ""
    for c in (name, name.lstrip("/"), os.path.split(name)[-1]):
        try:
            p = (root / c).resolve()
            if not (c and p.is_relative_to(root) and p.exists()):
                continue
        except (OSError, ValueError):
            continue
        if not p.is_file():
            return "is not a regular file"
        try:
            with Image.open(p) as im:
                im.size  # noqa: B018 - the header decoded
        except Exception as e:  # noqa: BLE001 - Pillow raises many kinds
            return f"cannot be read as an image ({clip(e, 120)})"
        return None
    if not _inside(root, name):
        return f"lies outside the OBJ's folder {root} and is not read"
    return f"is not found in the OBJ's folder {root}{hint}"


def _check_mtl(path: Path, shown: Path, root: Path, warnings: list[str]) -> dict:
    """Check an MTL file; return its materials (``newmtl``): name -> ("mtl:line", texture) of its
    ``map_Kd``, or None.

    SceneError "mtl:line" naming the material on a colour or number (Kd, Ke, Ns, ...) that is NaN,
    infinite or beyond float32 range (trimesh would read it, and a NaN Ke silently drops the light),
    a ``Kd`` outside [0, 1] (a reflectance above 1 creates energy: pbrt-v4 refuses it) and a
    negative ``Ke``. A ``map_Kd`` that trimesh would drop (missing, outside the OBJ's folder, not
    an image) is a warning naming the MTL line and the texture.
    """
    names, material = {}, None
    for no, line in enumerate(path.read_bytes().decode("utf-8", "replace").split("\n"), start=1):
        tok = line.split("#", 1)[0].split()
        key = tok[0].lower() if tok else ""
        where, owner = f"{shown}:{no}", f"material '{clip(material)}': " if material is not None else ""
        if key == "newmtl" and len(tok) > 1:
            material = " ".join(line.strip().split()[1:])
            names[material] = None
        elif key == "map_kd" and material is not None:
            name = line[line.lower().index("map_kd") + 6:].strip()  # what trimesh reads
            names[material] = (where, name)
            if (why := _texture_problem(root, name)) is not None:
                warnings.append(f"{where}: {owner}map_Kd '{clip(name, 200)}' {why}; the texture is dropped and "
                                "the material's Kd is used")
        if len(tok) < 2 or key not in _MTL_NUMBERS:
            continue
        vals = []
        for t in tok[1:]:
            try:
                v = float(t)
            except ValueError:
                continue  # "Tf xyz ...", "Kd spectral file.rfl"
            if not abs(v) <= F32_MAX:
                raise SceneError(where, f"{owner}'{tok[0]}' has the value '{clip(t)}'; expected finite numbers "
                                        "within float32 range (|x| <= 3.4e38)")
            vals.append(v)
        if key == "kd" and vals and not all(0 <= v <= 1 for v in vals[:3]):
            raise SceneError(where, f"{owner}Kd {' '.join(f'{v:g}' for v in vals[:3])} is a reflectance outside "
                                    "[0, 1]; expected values in [0, 1] (a reflectance above 1 would create energy; "
                                    "pbrt-v4 refuses it too)")
        if key == "ke" and vals and min(vals[:3]) < 0:
            raise SceneError(where, f"{owner}Ke {' '.join(f'{v:g}' for v in vals[:3])} is negative; expected "
                                    "non-negative emitted radiance")
    return names


def _ply_counts(path: Path) -> dict[str, int]:
    """The element counts a PLY header declares ({"vertex": V, "face": F, ...})."""
    with open(path, "rb") as f:
        head = f.read(65536)
    counts = {}
    for raw in head.split(b"\n")[1:]:
        tok = raw.decode("ascii", "replace").split()
        if tok == ["end_header"]:
            break
        if len(tok) == 3 and tok[0] == "element" and tok[2].isdigit() and len(tok[2]) <= 18:
            counts[tok[1]] = int(tok[2])
    return {k: v for k, v in counts.items() if k in ("vertex", "face")}


def _fewer_than_declared(path: Path, tscene) -> bool:
    """Whether trimesh read fewer vertices, or fewer faces, than the PLY header declares (it
    triangulates polygons, so a face can only become more triangles unless it has under 3 corners)."""
    want = _ply_counts(path)
    geoms = list(tscene.geometry.values())
    vertices = sum(len(getattr(g, "vertices", ())) for g in geoms)
    faces = sum(len(g.faces) for g in geoms if getattr(g, "faces", None) is not None)
    return vertices < want.get("vertex", 0) or faces < want.get("face", 0)


def _check_ply_data(path: Path) -> None:
    """SceneError naming what is wrong with a PLY's data (the file truncated: N of M rows read; a
    count beyond what the file can hold; ...), read by the pbrt loader's PLY reader; nothing when
    it reads the file (the caller then reports what trimesh made of it)."""
    from jaxmcv.scene._pbrt_files import read_ply

    try:
        read_ply(path, str(path), lambda *a: None)
    except SceneError as e:
        raise SceneError(str(path), e.message.removeprefix(f"malformed PLY file {path}: ")) from None


def _check_ply_header(path: Path) -> None:
    """Raise SceneError "file:line" unless the header reads ply / format ... 1.0 / ... / end_header."""
    with open(path, "rb") as f:
        head = f.read(65536)
    lines = head.split(b"\n")
    if not lines or lines[0].strip() != b"ply":
        raise SceneError(f"{path}:1", "not a PLY file: expected the first line 'ply'")
    for no, raw in enumerate(lines[1:], start=2):
        line = raw.decode("ascii", errors="replace").strip()
        tok = line.split()
        if no == 2:
            if len(tok) != 3 or tok[0] != "format" or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise SceneError(f"{path}:2", f"expected 'format ascii|binary_little_endian|binary_big_endian 1.0', got '{line[:60]}'")
        elif line == "end_header":
            return
        elif tok and tok[0] not in _PLY_HEADER_WORDS:
            raise SceneError(f"{path}:{no}", f"bad PLY header line '{line[:60]}'; expected element, property, comment or end_header")
        elif tok and tok[0] == "element" and (len(tok) != 3 or not tok[2].isdigit()):
            raise SceneError(f"{path}:{no}", f"expected 'element <name> <count>', got '{line[:60]}'")
    raise SceneError(str(path), "PLY header has no 'end_header' line")


def _trimesh_load(path: Path, obj_text: bytes | None = None):
    """trimesh.Scene of the file (or of the rewritten OBJ text, with the MTL resolved beside it)."""
    import io

    import trimesh

    try:
        if obj_text is None:
            scene = trimesh.load(str(path), force="scene", process=False)
        else:
            resolver = trimesh.resolvers.FilePathResolver(str(path))
            scene = trimesh.load(io.BytesIO(obj_text), file_type="obj", resolver=resolver,
                                 force="scene", process=False)
    except Exception as e:  # trimesh raises anything from IndexError to KeyError on bad input
        if path.suffix.lower() == ".ply":
            _check_ply_data(path)  # "truncated: 2 of 3 rows", where it can say
        hint = {
            ".ply": "the data after the header must match the declared elements (truncated file?)",
            ".obj": "v/vt/vn/f statements with valid 1-based indices",
        }.get(path.suffix.lower(), "a valid glTF 2.0 file")
        raise SceneError(str(path), f"cannot be read ({type(e).__name__}: {clip(e, 200)}); expected {hint}") from None
    return scene


# --------------------------------------------------------------------------------------------
# Geometry and materials
# --------------------------------------------------------------------------------------------


def _convert_mesh(geom, transform: np.ndarray, material: int, src: str) -> RawMesh:
    """World-space RawMesh of one geometry instance; transform (4, 4) object-to-world."""
    v = np.asarray(geom.vertices, dtype=np.float64)
    f = np.asarray(geom.faces, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise SceneError(src, f"face indices span [{f.min()}, {f.max()}], expected [0, {len(v) - 1}]")
    if (i := first_bad_vertex(v)) >= 0:
        raise SceneError(src, f"vertex {i} is {v[i].tolist()}; expected finite numbers within float32 range "
                              "(|x| <= 3.4e38)")
    lin = transform[:3, :3]
    positions = v @ lin.T + transform[:3, 3]
    if (far := far_vertex_message(positions, v, "the node transform")) is not None:
        raise SceneError(src, far)
    normals = None
    if "vertex_normals" in geom._cache and len(geom.vertex_normals) == len(v):
        n = np.asarray(geom.vertex_normals, np.float64) @ np.linalg.inv(lin)  # inverse transpose
        normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    uv = getattr(geom.visual, "uv", None)
    uvs = None if uv is None or len(uv) != len(v) else np.asarray(uv, np.float64)
    if np.linalg.det(lin) < 0:
        f = f[:, [0, 2, 1]]
    return RawMesh(positions, f, material, normals=normals, uvs=uvs, source=src)


def _convert_material(geom, ext, src, gltf_mats, textures, warnings, mtl=None):
    """(RawMaterial, emission RGB or None, two_sided) of one trimesh geometry."""
    from trimesh.visual.material import PBRMaterial, SimpleMaterial

    mat = getattr(geom.visual, "material", None)
    if ext == ".ply" or mat is None:
        return RawMaterial("diffuse", name="default", reflectance=_DEFAULT_REFLECTANCE, source=src), None, False
    name = mat.name or ""
    if isinstance(mat, PBRMaterial):
        return _pbr_material(mat, name, src, gltf_mats, textures, warnings)
    if isinstance(mat, SimpleMaterial) and mat.kwargs:
        return _mtl_material(mat, name, src, textures, warnings, (mtl or {}).get(name))
    return RawMaterial("diffuse", name=name, reflectance=_DEFAULT_REFLECTANCE, source=src), None, False


def _floats(value, n=3) -> tuple[float, ...] | None:
    """MTL value (float, list of floats or strings, possibly with a trailing comment) → n floats."""
    if value is None:
        return None
    seq = value if isinstance(value, (list, tuple, np.ndarray)) else [value]
    out = []
    for x in seq:
        if isinstance(x, str) and x.startswith("#"):
            break
        out.append(float(x))
    if len(out) == 1:
        out = out * n
    return tuple(out[:n]) if len(out) >= n else None


def _mtl_material(mat, name, src, textures, warnings, map_kd=None):
    kw = mat.kwargs
    try:
        kd, ke, ks = (_floats(kw.get(k)) for k in ("kd", "ke", "ks"))
    except ValueError as e:
        raise SceneError(src, f"material '{clip(name)}': bad MTL colour ({clip(e)}); expected 3 numbers") from None
    if kd is None:
        kd = tuple(float(c) / 255 for c in np.asarray(mat.diffuse)[:3])
        warnings.append(f"{src}: material '{clip(name)}' has no readable Kd; using its 8-bit diffuse colour")
    if ks is not None and max(ks) > 0:
        warnings.append(f"{src}: material '{clip(name)}' has Ks {ks} (Ns {clip(kw.get('ns'))}); treated as diffuse")
    at = f"{map_kd[0]}: material '{clip(name)}': map_Kd '{clip(map_kd[1], 200)}'" if map_kd else \
        f"{src}: material '{clip(name)}': map_Kd"
    tex = _add_texture(getattr(mat, "image", None), f"{src} map_Kd", textures, warnings, at)
    emission = ke if ke is not None and max(ke) > 0 else None
    return RawMaterial("diffuse", name=name, reflectance=kd, reflectance_texture=tex, source=src), emission, False


def _pbr_material(mat, name, src, gltf_mats, textures, warnings):
    info = _match_gltf_material(mat, gltf_mats or [])
    if info is None:  # not in the JSON (should not happen): trimesh's 8-bit copy
        info = dict(base=tuple(np.asarray(_or(mat.baseColorFactor, [255] * 3))[:3] / 255.0),
                    emission=tuple(np.asarray(_or(mat.emissiveFactor, [0.0] * 3), float)), metallic=None)
    base, emissive = tuple(float(b) for b in info["base"]), tuple(float(e) for e in info["emission"])
    if info["metallic"] is not None and info["metallic"] > 0:
        warnings.append(f"{src}: material '{clip(name)}' has metallicFactor {info['metallic']}; treated as diffuse")
    tex = _add_texture(getattr(mat, "baseColorTexture", None), f"{src} baseColorTexture", textures, warnings,
                       f"{src}: material '{clip(name)}': baseColorTexture")
    if tex >= 0 and not np.allclose(base, 1.0):
        warnings.append(f"{src}: material '{clip(name)}': baseColorFactor {base} ignored, the texture replaces it")
    out = RawMaterial("diffuse", name=name, reflectance=base, reflectance_texture=tex, source=src)
    return out, (emissive if max(emissive) > 0 else None), bool(getattr(mat, "doubleSided", False))


def _or(value, default):
    return default if value is None else value


def _add_texture(image, source, textures, warnings=None, what="") -> int:
    """Append the sRGB-decoded PIL image as a RawTexture; return its index (-1 for no image, or for
    one that does not decode: a warning beginning with ``what`` then)."""
    if image is None:
        return -1
    try:
        rgb = np.asarray(image.convert("RGB"), dtype=np.float64) / 255.0
    except Exception as e:  # noqa: BLE001 - a truncated or corrupt file: Pillow decodes lazily
        if warnings is not None:
            warnings.append(f"{what or source}: the image cannot be decoded ({clip(e, 120)}); the texture is "
                            "dropped")
        return -1
    textures.append(RawTexture(srgb_to_linear(rgb), source))
    return len(textures) - 1


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] → linear (IEC 61966-2-1), any shape."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


# --------------------------------------------------------------------------------------------
# glTF material factors, read from the JSON (trimesh keeps 8-bit colours and drops extensions)
# --------------------------------------------------------------------------------------------


def _gltf_json(path: Path) -> dict:
    data = path.read_bytes()
    try:
        if path.suffix.lower() == ".glb":
            if data[:4] != b"glTF" or len(data) < 20 or data[16:20] != b"JSON":
                raise ValueError("expected the 'glTF' magic and a JSON first chunk")
            n = int.from_bytes(data[12:16], "little")
            return json.loads(data[20 : 20 + n].decode("utf-8"))
        return json.loads(data.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        line = f":{e.lineno}" if isinstance(e, json.JSONDecodeError) and path.suffix.lower() == ".gltf" else ""
        raise SceneError(f"{path}{line}", f"malformed glTF ({e}); expected glTF 2.0 JSON / GLB") from None


def _gltf_materials(path: Path) -> list[dict]:
    """Per glTF material: name, base (linear rgb), emission (rgb × strength), metallic (or None)."""
    out = []
    doc = _gltf_json(path)
    if not isinstance(doc, dict):
        raise SceneError(str(path), f"malformed glTF (the JSON is a {type(doc).__name__}); expected a glTF 2.0 "
                                    "object")
    materials = doc.get("materials", [])
    for i, m in enumerate(materials if isinstance(materials, list) else []):
        if not isinstance(m, dict):
            raise SceneError(str(path), f"glTF material {i} is not an object; expected glTF 2.0 materials")
        owner = f"glTF material {i}" + (f" ('{clip(m['name'])}')" if m.get("name") else "")
        try:
            pbr = m.get("pbrMetallicRoughness", {})
            base = tuple(float(x) for x in pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])[:3])
            strength = m.get("extensions", {}).get("KHR_materials_emissive_strength", {}).get("emissiveStrength", 1.0)
            emission = tuple(float(x) * float(strength) for x in m.get("emissiveFactor", [0.0, 0.0, 0.0]))
        except (TypeError, ValueError, AttributeError) as e:
            raise SceneError(str(path), f"{owner}: a colour factor is not a list of numbers ({clip(e)}); "
                                        "expected glTF 2.0 numbers") from None
        if len(base) != 3 or not all(0 <= b <= 1 for b in base):
            raise SceneError(str(path), f"{owner}: baseColorFactor {list(base)}; expected 3 values in [0, 1] (a "
                                        "reflectance above 1 creates energy)")
        if len(emission) != 3 or not all(0 <= e <= F32_MAX for e in emission):
            raise SceneError(str(path), f"{owner}: emissiveFactor x emissiveStrength {list(emission)}; expected 3 "
                                        "finite non-negative values")
        out.append(dict(name=m.get("name"), base=base, emission=emission, metallic=pbr.get("metallicFactor"),
                        raw_emissive=tuple(m.get("emissiveFactor", [0.0, 0.0, 0.0]))))
    return out


def _match_gltf_material(mat, gltf_mats: list[dict]) -> dict | None:
    """The glTF JSON material that trimesh's PBRMaterial was made from: same name, same 8-bit base
    colour and same emissiveFactor (first match; None when the file has no such material)."""
    from trimesh.visual.material import PBRMaterial

    def q(rgb):
        return tuple(np.asarray(PBRMaterial(baseColorFactor=list(rgb) + [1.0]).baseColorFactor)[:3])

    want_base = tuple(np.asarray(mat.baseColorFactor)[:3]) if mat.baseColorFactor is not None else q((1, 1, 1))
    want_em = np.asarray(_or(mat.emissiveFactor, [0.0] * 3), float)
    close = [g for g in gltf_mats if q(g["base"]) == want_base and np.allclose(g["raw_emissive"], want_em)]
    named = [g for g in close if g["name"] == mat.name]
    return (named or close or [None])[0]
