"""Host-side scene description that every loader produces.

Loaders (pbrt-v4, trimesh, built-ins) only fill these plain NumPy dataclasses; `build_scene`
(``_build.py``) validates them and turns them into the device `Scene` pytree. Keeping one
intermediate form means validation, zero-area culling, the light table and the BVH are written
once, whatever the file format.

Units and conventions
- Positions are world space, float64 on the host (on the device, JAX's default float dtype:
  float32, or float64 under x64).
- A light is what pbrt-v4 makes a light (docs/design.md §1): every triangle of an emissive mesh, and every
  emissive sphere or disk.
- Emission ``L`` is linear RGB radiance (W sr⁻¹ m⁻² per channel, unitless scale). One-sided area
  lights emit on the side their geometric normal points to (pbrt's convention: the side of the
  triangle's ``cross(p1 - p0, p2 - p0)``; the sphere's outward normal; the disk's +z in object space).
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Literal

import numpy as np

MaterialKind = Literal["diffuse", "conductor", "coateddiffuse", "dielectric", "diffusetransmission"]
F32_MAX = float(np.finfo(np.float32).max)  # ≈ 3.4e38: larger coordinates overflow on the device


F32_TINY = float(np.finfo(np.float32).tiny)  # ≈ 1.2e-38: smaller squares flush to 0 on the device

# The world coordinates a render supports. The device computes in float32, and its ray tests
# multiply up to four coordinates: a triangle's normal is normalised by its squared length
# (|cross(e1, e2)|², edges to the 4th power), and a sphere's shadow-ray discriminant is |d|² times
# a squared distance. Past ±1e9 those overflow float32's 3.4e38 (the surface then shades black,
# or the light table overflows), so larger world coordinates are refused: (2√3 · 1e9)⁴ ≈ 1.4e38.
COORD_MAX = 1e9
# The camera may stand farther out (camera rays are unit length: their products have one power of
# the distance less); 1e11 leaves room for auto-framing, which stands back ~3 scene radii.
CAMERA_MAX = 1e11
# The smallest sphere or disk radius: r² must stay above float32's smallest normal number.
RADIUS_MIN = 1e-18
# The largest image (pixels) a render takes: the CLI's --resolution limit, and every scene file's.
MAX_PIXELS = 2**28
COORD_RULE = ("expected world coordinates within ±1e9 (the renderer's float32 ray tests multiply up to four "
              "coordinates, which overflows float32's 3.4e38 beyond that)")


def first_bad_vertex(P) -> int:
    """Index of the first row of ``P`` (V, 3) holding a NaN, an infinity or a value beyond
    float32 range (|x| > F32_MAX), or -1 if there is none."""
    bad = ~(np.abs(np.asarray(P, dtype=np.float64)) <= F32_MAX).all(axis=-1)
    return int(np.argmax(bad)) if bad.any() else -1


def first_far_vertex(P) -> int:
    """Index of the first row of ``P`` (V, 3) that is not finite or lies beyond ±`COORD_MAX`, or -1."""
    bad = ~(np.abs(np.asarray(P, dtype=np.float64)) <= COORD_MAX).all(axis=-1)
    return int(np.argmax(bad)) if bad.any() else -1


def far_vertex_message(P_world, P_file, how: str) -> str | None:
    """What is wrong with the first world-space vertex beyond ±`COORD_MAX` (None if none is): the
    vertex as written (``P_file``, same rows) and what ``how`` (e.g. "the current transform") makes
    of it."""
    if (i := first_far_vertex(P_world)) < 0:
        return None
    src, dst = np.asarray(P_file[i], np.float64).tolist(), np.asarray(P_world[i], np.float64).tolist()
    if src == dst:
        return f"vertex {i} is {dst}; {COORD_RULE}"
    return (f"vertex {i} {src} becomes {dst} under {how}, outside the range the renderer's float32 arithmetic "
            f"supports; {COORD_RULE}")


def shape_range_message(center, radius, how: str = "") -> str | None:
    """What is wrong with a world-space sphere or disk of ``center`` and ``radius`` (None if nothing):
    its extent must lie within ±`COORD_MAX`, its radius at least `RADIUS_MIN`."""
    c, r = np.asarray(center, np.float64), float(radius)
    under = f" under {how}" if how else ""
    if not (np.all(np.abs(c) + abs(r) <= COORD_MAX) and math.isfinite(r)):
        return (f"centre {c.tolist()} and radius {r:g}{under} reach outside the range the renderer's float32 "
                f"arithmetic supports; {COORD_RULE}")
    if not r >= RADIUS_MIN:
        return (f"radius {r:g}{under} is below {RADIUS_MIN:g}, the smallest float32 resolves (r² underflows "
                "to 0 on the device, and the shape disappears)")
    return None


_CLIPPED = re.compile(r"\.\.\. \(\d+ characters\)$")


def clip(text, limit: int = 60) -> str:
    """``text`` for a message: at most ``limit`` characters, with the full length noted past it (input
    quoted in errors and warnings must not make them unbounded). Text clipped already is kept."""
    text = str(text)
    if len(text) <= limit or (_CLIPPED.search(text) and len(text) <= limit + 30):
        return text
    return f"{text[:limit]}... ({len(text)} characters)"


@dataclasses.dataclass
class RawTexture:
    """An RGB image texture, linear values in [0, inf), shape (H, W, 3), row 0 at the top (v = 1).
    ``nearest``: looked up without interpolation (a checkerboard's 2 x 2 cells)."""

    image: np.ndarray
    source: str  # file the pixels came from, for messages
    nearest: bool = False


@dataclasses.dataclass
class RawMaterial:
    """One row of the material table.

    kind
      - "diffuse": Lambertian, ``reflectance`` (RGB) or ``reflectance_texture``.
      - "conductor": GGX (Trowbridge–Reitz) microfacet conductor with complex IOR ``eta`` + i ``k``
        (RGB each) and ``alpha`` = (alpha_u, alpha_v), already remapped from roughness if asked.
      - "coateddiffuse": a dielectric coat of IOR ``eta`` and roughness ``alpha`` over a diffuse
        base of ``reflectance``/``reflectance_texture``.
      - "dielectric": glass; contributes no direct lighting (pbrt's direct-lighting integrator).
      - "diffusetransmission": Lambertian reflection of ``reflectance`` on the side light comes
        from and Lambertian transmission of ``transmittance`` (or ``transmittance_texture``) to
        the other.

    ``scale`` multiplies the reflectance and transmittance, textured or not (pbrt-v4's
    diffusetransmission "scale"); the results are clamped to [0, 1].
    """

    kind: MaterialKind
    name: str = ""
    reflectance: tuple[float, float, float] = (0.5, 0.5, 0.5)
    reflectance_texture: int = -1  # index into RawScene.textures, -1 for none
    alpha: tuple[float, float] = (0.0, 0.0)
    eta: tuple[float, float, float] = (1.5, 1.5, 1.5)
    k: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source: str = ""
    transmittance: tuple[float, float, float] = (0.0, 0.0, 0.0)
    transmittance_texture: int = -1
    scale: float = 1.0


# Why a cut-out emitter is refused (the scene builder's check, and the pbrt-v4 loader's at its line).
ALPHA_ON_LIGHT = ("an alpha cut-out on an area light is not supported (pbrt-v4 also masks its emission by a hash "
                  "of the point, so its light samples see a L and its BSDF rays a² L: no one image to match); "
                  "expected alpha 1 on emitters")


def emits(L) -> bool:
    """Whether an emission ``L`` (RGB or None) makes an area light."""
    return L is not None and max(L) > 0


@dataclasses.dataclass
class RawMesh:
    """A triangle mesh in world space.

    positions (V, 3), indices (F, 3) int. ``normals`` (V, 3) and ``uvs`` (V, 2) are optional
    per-vertex attributes. ``emission`` is the RGB radiance of a diffuse area light attached to
    every triangle, or None. ``source`` names the file and line for error messages.

    Alpha cut-outs (pbrt-v4's "alpha"): ``alpha_texture`` indexes the float texture (channel 0 of
    `RawScene.textures`) that gives the alpha at each point, or is -1 for the constant ``alpha``
    (1: opaque). ``alpha_uvs`` (V, 2): the uvs the alpha texture reads where its uv mapping differs
    from the material's (None: ``uvs``).
    """

    positions: np.ndarray
    indices: np.ndarray
    material: int
    normals: np.ndarray | None = None
    uvs: np.ndarray | None = None
    emission: tuple[float, float, float] | None = None
    two_sided: bool = False
    source: str = ""
    alpha: float = 1.0
    alpha_texture: int = -1
    alpha_uvs: np.ndarray | None = None


@dataclasses.dataclass
class RawSphere:
    """A full sphere (world-space centre and radius); emissive spheres are lights."""

    center: tuple[float, float, float]
    radius: float
    material: int
    emission: tuple[float, float, float] | None = None
    two_sided: bool = False
    flip_normal: bool = False  # pbrt ReverseOrientation: emit inwards
    source: str = ""


@dataclasses.dataclass
class RawDisk:
    """A flat disk: world-space centre, unit normal (the emitting side) and radius; ``alpha`` a
    constant cut-out (`RawMesh`; 1: opaque)."""

    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    radius: float
    material: int
    emission: tuple[float, float, float] | None = None
    two_sided: bool = False
    source: str = ""
    alpha: float = 1.0


@dataclasses.dataclass
class RawCamera:
    """Pinhole perspective camera.

    ``camera_to_world`` (4, 4) maps pbrt camera space (looking down +z, +y up, +x to the right of
    the image) to world space. ``fov`` is in degrees and spans the shorter image axis (pbrt).
    ``resolution`` is (W, H) in pixels.
    """

    camera_to_world: np.ndarray
    fov: float
    resolution: tuple[int, int]
    source: str = ""


@dataclasses.dataclass
class RawLight:
    """A light that is not an emissive shape (jaxmcv.lights._infinite).

    kind "distant": radiance ``L`` arriving from the unit direction ``w``; "point": intensity
    ``L`` (W sr⁻¹ per channel) at ``p``; "spot": a point light with axis ``w`` and pbrt-v4's
    falloff between ``cos_end`` (0) and ``cos_start`` (1); "infinite": ``image`` (R, R, 3) in
    pbrt-v4's equal-area square mapping (a constant light is a 1 x 1 image) in the frame
    ``to_world`` (3, 3).
    """

    kind: Literal["distant", "point", "spot", "infinite"]
    L: tuple[float, float, float] = (1.0, 1.0, 1.0)
    p: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w: tuple[float, float, float] = (0.0, 0.0, 1.0)
    cos_start: float = 1.0
    cos_end: float = 1.0
    image: np.ndarray | None = None
    to_world: np.ndarray | None = None
    source: str = ""


@dataclasses.dataclass
class RawScene:
    meshes: list[RawMesh]
    materials: list[RawMaterial]
    camera: RawCamera | None
    spheres: list[RawSphere] = dataclasses.field(default_factory=list)
    disks: list[RawDisk] = dataclasses.field(default_factory=list)
    textures: list[RawTexture] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)
    name: str = ""
    source: str = ""  # the file or built-in spec it came from
    lights: list[RawLight] = dataclasses.field(default_factory=list)


def look_at(eye, target, up) -> np.ndarray:
    """Camera-to-world matrix (4, 4) of a pbrt-style LookAt (camera looks down +z, +y up).

    pbrt-v4's LookAt builds a left-handed frame: right = normalize(cross(up, dir)), so +x in camera
    space is the right side of the image.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    for name, v in (("eye", eye), ("target", target), ("up", up)):
        if not np.isfinite(v).all():
            raise ValueError(f"look-at: {name} {v.tolist()} is not finite; expected finite numbers")
    d = target - eye
    if not np.linalg.norm(d) > 0:
        raise ValueError(f"look-at: eye {eye.tolist()} and target {target.tolist()} coincide")
    d = d / np.linalg.norm(d)
    right = np.cross(up / max(np.linalg.norm(up), 1e-30), d)
    if not np.linalg.norm(right) > 1e-12:
        raise ValueError(f"look-at: up {up.tolist()} is parallel to the view direction")
    right /= np.linalg.norm(right)
    new_up = np.cross(d, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, new_up, d, eye
    return m


def look_at_rh(eye, target, up) -> np.ndarray:
    """Camera-to-world (4, 4) for a right-handed world (OBJ, glTF, Mitsuba): not mirrored.

    pbrt's `look_at` puts ``cross(up, dir)`` on the image's right, which in a right-handed world is
    the viewer's left. Here camera +x (the image's right) is ``cross(dir, up)``: looking down -z
    with +y up, world +x is on the right of the image.
    """
    m = look_at(eye, target, up)
    m[:3, 0] = -m[:3, 0]
    return m
