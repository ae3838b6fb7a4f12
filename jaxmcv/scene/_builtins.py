"""Built-in scenes, generated from numbers (no files are read at run time).

- ``cornell-box`` (lights=N, default 1): the classic box of Bitterli's ``cornell-box/pbrt-v4``.
  lights=1 is the classic quad light, which is 2 lights (one per triangle, docs/design.md §1). lights=N>1
  replaces it with N single-triangle emitters scattered over the ceiling and the upper halves of
  the side and back walls (the paper's many-light Cornell box uses N = 1494).
- ``veach-mis``: the classic 5-light Veach MIS scene (Mitsuba ``veach_mi``, 5 sphere lights).
- ``lit-plane`` (lights=N, default 64): the paper's Fig. 2: a diffuse square under N small lights.
- ``lamp-panel`` (lights=N, default 64): one emitter panel of N triangles in a room corner, with
  receivers touching it, beside it and in its plane (where rare samples decide an image).

Every built-in accepts ``resolution=(W, H)``, ``seed`` (unused by veach-mis) and
``emission_scale`` (default 1: every emitter's radiance times it, to study how estimators behave
at other radiance scales; `build_scene` refuses a scale the float type cannot render). Option values may
be strings as from the command line: ``parse_spec("cornell-box:lights=1494,seed=3,resolution=512x512")``.
"Power" below is luminous-weighted flux, π · area · Y(L) per one-sided Lambertian emitter, with
Y = 0.2126 R + 0.7152 G + 0.0722 B (linear Rec. 709).
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._raw import RawCamera, RawMaterial, RawMesh, RawScene, RawSphere
from jaxmcv.scene._raw import look_at_rh

MAX_LIGHTS = 100_000
_LUMA = np.array([0.2126, 0.7152, 0.0722])
_QUAD = np.array([[0, 1, 2], [0, 2, 3]])

# ------------------------------------------------------------------------------------------------
# Options
# ------------------------------------------------------------------------------------------------

_COMMON = {"resolution": ("resolution", None, None), "seed": ("int", 0, 2**32 - 1)}
_OPTIONS = {
    "cornell-box": {"lights": ("int", 1, MAX_LIGHTS), **_COMMON},
    "veach-mis": dict(_COMMON),
    "lit-plane": {"lights": ("int", 1, MAX_LIGHTS), "power": ("float", 0.0, 1e12), **_COMMON},
    "lamp-panel": {"lights": ("int", 1, MAX_LIGHTS), "power": ("float", 0.0, 1e12), **_COMMON},
}


def parse_spec(spec: str) -> tuple[str, dict]:
    """"name:key=value,key=value" → (name, {key: value}); values become int, float, bool, tuple or str.

    Tuples are written "512x384" or "(512,384)". Raises SceneError on an item without "=" or a
    repeated key.
    """
    name, _, rest = str(spec).strip().partition(":")
    options: dict = {}
    for item in _split_top_level(rest):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise SceneError(spec, f"expected key=value, got '{item}'")
        if key in options:
            raise SceneError(spec, f"option '{key}' given twice")
        options[key] = convert_value(value)
    return name.strip(), options


def _split_top_level(text: str) -> list[str]:
    """Split at commas outside parentheses/brackets; drop empty items."""
    items, depth, cur = [], 0, ""
    for ch in text:
        depth += (ch in "([") - (ch in ")]")
        if ch == "," and depth == 0:
            items.append(cur)
            cur = ""
        else:
            cur += ch
    items.append(cur)
    return [s.strip() for s in items if s.strip()]


def convert_value(text: str):
    """A command-line value → bool ("true"/"false"/"yes"/"no"), int, float, tuple or str."""
    s = str(text).strip()
    low = s.lower()
    if low in ("true", "yes", "on", "false", "no", "off"):
        return low in ("true", "yes", "on")
    if re.fullmatch(r"[+-]?\d+", s):
        return int(s)
    try:
        return float(s)
    except ValueError:
        pass
    inner = s[1:-1] if len(s) >= 2 and s[0] + s[-1] in ("()", "[]") else None
    parts = inner.split(",") if inner is not None else re.split(r"(?<=\d)[xX](?=[\d+-])", s)
    if len(parts) > 1 or inner is not None:
        return tuple(convert_value(p) for p in parts if p.strip())
    return s


def _check(name: str, option: str, value, kind: str, lo, hi):
    """Coerce and range-check one option value; SceneError names the option and the range."""
    value = convert_value(value) if isinstance(value, str) else value
    if kind == "resolution":
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            value = (value, value)
        ok = isinstance(value, (tuple, list)) and len(value) == 2 and all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 1 <= v <= 16384 for v in value)
        if not ok:
            raise SceneError(name, f"option resolution={value!r}: expected (W, H) integers in [1, 16384], e.g. 512x512")
        return int(value[0]), int(value[1])
    if kind == "int":
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or not lo <= value <= hi:
            raise SceneError(name, f"option {option}={value!r}: expected an integer in [{lo}, {hi}]")
        return int(value)
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
    if not ok or not (math.isfinite(value) and lo < value <= hi):
        raise SceneError(name, f"option {option}={value!r}: expected a number in ({lo}, {hi:g}]")
    return float(value)


def _validate(name: str, options: dict) -> dict:
    table = _OPTIONS[name]
    unknown = sorted(set(options) - set(table))
    if unknown:
        raise SceneError(name, f"unknown option '{unknown[0]}'; {name} accepts {', '.join(sorted(table))}")
    return {k: _check(name, k, v, *table[k]) for k, v in options.items()}


def _spec(name: str, options: dict) -> str:
    """Canonical spec text, e.g. "cornell-box:lights=1494,resolution=256x256,seed=3"."""
    fmt = {k: (f"{v[0]}x{v[1]}" if k == "resolution" else v) for k, v in sorted(options.items())}
    return name + (":" + ",".join(f"{k}={v}" for k, v in fmt.items()) if fmt else "")


def load_builtin(name: str, **options) -> RawScene:
    """The built-in scene ``name`` with ``options`` (values may be strings); see the module doc."""
    if name not in BUILTINS:
        raise SceneError(str(name), f"unknown built-in scene '{name}'; choices: {', '.join(sorted(BUILTINS))}")
    accepted = sorted([*_OPTIONS[name], "emission_scale"])
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise SceneError(name, f"unknown option '{unknown[0]}'; {name} accepts {', '.join(accepted)}")
    if "emission_scale" not in options:
        return BUILTINS[name](**options)
    k = _check(name, "emission_scale", options.pop("emission_scale"), *EMISSION_SCALE)
    return scale_emission(BUILTINS[name](**options), k)


EMISSION_SCALE = ("float", 0.0, 1e300)  # a number in (0, 1e300]; build_scene checks the float range


def scale_emission(raw: RawScene, k: float) -> RawScene:
    """`raw` with every emitter's radiance times k (its source names the scale)."""
    def one(shape):
        L = None if shape.emission is None else tuple(float(k * v) for v in shape.emission)
        return dataclasses.replace(shape, emission=L)
    return dataclasses.replace(raw, meshes=[one(s) for s in raw.meshes], spheres=[one(s) for s in raw.spheres],
                               disks=[one(s) for s in raw.disks],
                               source=f"{raw.source}{',' if ':' in raw.source else ':'}emission_scale={k:g}")


# ------------------------------------------------------------------------------------------------
# Shared geometry helpers
# ------------------------------------------------------------------------------------------------


def luminance(rgb) -> np.ndarray:
    """Y of linear RGB (..., 3) → (...)."""
    return np.asarray(rgb, np.float64) @ _LUMA


def triangle_power(tris: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Luminance power π · area · Y(L) of one-sided emitters: tris (N, 3, 3), L (N, 3) → (N,)."""
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    return math.pi * area * luminance(L)


def hsv_to_rgb(h, s, v) -> np.ndarray:
    """Vectorized HSV (each (N,), in [0, 1]) → RGB (N, 3)."""
    h6 = (np.asarray(h) % 1.0) * 6.0
    k = (np.array([5.0, 3.0, 1.0]) + h6[:, None]) % 6.0
    return np.asarray(v)[:, None] * (1 - np.asarray(s)[:, None] * np.clip(np.minimum(k, 4 - k), 0, 1))


def scatter_triangles(rng, n, origin, u_axis, v_axis, extent, normal, r_max) -> np.ndarray:
    """n non-overlapping small equilateral triangles on the rectangle origin + [0, eu]·u + [0, ev]·v.

    The rectangle is cut into ≥ 2n near-square cells; n distinct cells are drawn at random and each
    holds one triangle of circumradius min(0.4 · cell side, r_max), randomly rotated and placed
    inside its cell. Wound so that cross(p1 - p0, p2 - p0) points along ``normal``. → (n, 3, 3).
    """
    eu, ev = extent
    side = math.sqrt(eu * ev / (2 * n))
    nu, nv = max(1, math.ceil(eu / side)), max(1, math.ceil(ev / side))
    cu, cv = eu / nu, ev / nv
    cells = rng.choice(nu * nv, size=n, replace=False)
    r = min(0.4 * min(cu, cv), r_max)
    iu, iv = cells % nu, cells // nu
    su = (iu + 0.0) * cu + r + rng.random(n) * (cu - 2 * r)
    sv = (iv + 0.0) * cv + r + rng.random(n) * (cv - 2 * r)
    phi = rng.random(n)[:, None] * 2 * math.pi + np.arange(3)[None, :] * 2 * math.pi / 3  # (n, 3)
    pu, pv = su[:, None] + r * np.cos(phi), sv[:, None] + r * np.sin(phi)
    o, u, v = (np.asarray(a, np.float64) for a in (origin, u_axis, v_axis))
    tris = o + pu[..., None] * u + pv[..., None] * v  # (n, 3, 3)
    if np.dot(np.cross(u, v), normal) < 0:  # counter-clockwise in (u, v) → along cross(u, v)
        tris = tris[:, [0, 2, 1]]
    return tris


def _quad_mesh(corners, material: int, source: str, emission=None) -> RawMesh:
    return RawMesh(np.asarray(corners, np.float64), _QUAD.copy(), material, emission=emission, source=source)


def _box_mesh(footprint, height: float, material: int, source: str) -> RawMesh:
    """Prism over a convex footprint (4 (x, z) corners in order) from y = 0 to y = height, 12
    triangles wound outwards."""
    fp = np.asarray(footprint, np.float64)
    pos = np.array([[x, y, z] for y in (0.0, height) for x, z in fp])  # 0-3 bottom, 4-7 top
    quads = [[0, 1, 2, 3], [4, 5, 6, 7]] + [[i, (i + 1) % 4, (i + 1) % 4 + 4, i + 4] for i in range(4)]
    centre = pos.mean(axis=0)
    tris = []
    for q in quads:
        for t in ([q[0], q[1], q[2]], [q[0], q[2], q[3]]):
            p = pos[t]
            if np.dot(np.cross(p[1] - p[0], p[2] - p[0]), p.mean(axis=0) - centre) < 0:
                t = [t[0], t[2], t[1]]
            tris.append(t)
    return RawMesh(pos, np.array(tris), material, source=source)


# ------------------------------------------------------------------------------------------------
# cornell-box (numbers from Bitterli's cornell-box/pbrt-v4/scene-v4.pbrt)
# ------------------------------------------------------------------------------------------------

_WHITE, _RED, _GREEN = (0.725, 0.71, 0.68), (0.63, 0.065, 0.05), (0.14, 0.45, 0.091)
_CB_WALLS = {  # name: (reflectance, quad corners)
    "Floor": (_WHITE, [(-1, 0, -1), (-1, 0, 1), (1, 0, 1), (1, 0, -1)]),
    "Ceiling": (_WHITE, [(1, 2, 1), (-1, 2, 1), (-1, 2, -1), (1, 2, -1)]),
    "BackWall": (_WHITE, [(-1, 0, -1), (-1, 2, -1), (1, 2, -1), (1, 0, -1)]),
    "RightWall": (_GREEN, [(1, 0, -1), (1, 2, -1), (1, 2, 1), (1, 0, 1)]),
    "LeftWall": (_RED, [(-1, 0, 1), (-1, 2, 1), (-1, 2, -1), (-1, 0, -1)]),
}
_CB_BOXES = {  # name: ((x, z) footprint corners in order, height)
    "ShortBox": ([(-0.0460751, 0.573007), (0.124253, 0.00310463), (0.703337, 0.176177), (0.533009, 0.746079)], 0.6),
    "TallBox": ([(-0.720444, -0.473882), (-0.146892, -0.673479), (0.0495656, -0.108948), (-0.523986, 0.0906493)], 1.2),
}
_CB_LIGHT = [(-0.24, 1.98, -0.22), (0.23, 1.98, -0.22), (0.23, 1.98, 0.16), (-0.24, 1.98, 0.16)]  # emits -y
CORNELL_L = (17.0, 12.0, 4.0)
CORNELL_POWER = math.pi * 0.47 * 0.38 * float(luminance(CORNELL_L))  # ≈ 7.005
# The file's "Transform [1 0 0 0  0 1 0 0  0 0 -1 0  0 -1 6.8 1]" is world-to-camera, column-major:
# camera = (x, y - 1, 6.8 - z). Its inverse: eye (0, 1, 6.8) looking down -z, camera +x = world +x
# (the red wall at x = -1 is on the left). The matrix is a mirror (det -1), like `look_at_rh`.
_CB_CAMERA = np.array([[1.0, 0, 0, 0], [0, 1, 0, 1], [0, 0, -1, 6.8], [0, 0, 0, 1]])
_CB_FOV = 19.5
_CB_EPS = 1e-3  # emitters sit this far inside the walls (no z-fighting)


def _cornell_regions():
    """(origin, u, v, extent (eu, ev), inward normal) of the emitter regions: the ceiling
    and the upper halves (y ∈ [1, 2]) of the left, right and back walls, inset by _CB_EPS."""
    e, e2 = _CB_EPS, 2 * _CB_EPS
    X, Y, Z = np.eye(3)
    return [
        ((-1 + e2, 2 - e, -1 + e2), X, Z, (2 - 2 * e2, 2 - 2 * e2), -Y),  # ceiling
        ((-1 + e, 1, -1 + e2), Y, Z, (1 - e2, 2 - 2 * e2), X),  # left wall
        ((1 - e, 1, -1 + e2), Y, Z, (1 - e2, 2 - 2 * e2), -X),  # right wall
        ((-1 + e2, 1, -1 + e), X, Y, (2 - 2 * e2, 1 - e2), Z),  # back wall
    ]


def _split_count(n: int, weights) -> np.ndarray:
    """n split proportionally to weights by largest remainders (deterministic)."""
    w = np.asarray(weights, np.float64) / np.sum(weights)
    base = np.floor(n * w).astype(int)
    order = np.argsort(-(n * w - base), kind="stable")
    base[order[: n - base.sum()]] += 1
    return base


def cornell_emitters(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n single-triangle emitters for the many-light Cornell box → (tris (n, 3, 3), L (n, 3)).

    Regions get counts by area; inside a region see `scatter_triangles` (circumradius ≤ 0.15).
    Colours: hue uniform, saturation U(0.5, 0.9). Powers: log-uniform over two decades, scaled so
    the total luminance power is CORNELL_POWER, the classic light's.
    """
    rng = np.random.default_rng(seed)
    regions = _cornell_regions()
    counts = _split_count(n, [ext[0] * ext[1] for _, _, _, ext, _ in regions])
    tris = np.concatenate([scatter_triangles(rng, k, o, u, v, ext, nrm, 0.15)
                           for (o, u, v, ext, nrm), k in zip(regions, counts) if k > 0])
    rgb = hsv_to_rgb(rng.random(n), rng.uniform(0.5, 0.9, n), np.ones(n))
    weight = 10.0 ** rng.uniform(0.0, 2.0, n)
    power = CORNELL_POWER * weight / weight.sum()
    L = rgb * (power / triangle_power(tris, rgb))[:, None]
    return tris, L


def cornell_box(*, lights=1, seed=0, resolution=(256, 256)) -> RawScene:
    """The Cornell box; lights=1: the classic quad (2 lights), lights=N>1: N triangle emitters."""
    o = _validate("cornell-box", dict(lights=lights, seed=seed, resolution=resolution))
    spec = _spec("cornell-box", o)
    materials = [RawMaterial("diffuse", name=k, reflectance=r, source=spec) for k, (r, _) in _CB_WALLS.items()]
    meshes = [_quad_mesh(c, i, f"{spec} {k}") for i, (k, (_, c)) in enumerate(_CB_WALLS.items())]
    for k, (fp, h) in _CB_BOXES.items():
        materials.append(RawMaterial("diffuse", name=k, reflectance=_WHITE, source=spec))
        meshes.append(_box_mesh(fp, h, len(materials) - 1, f"{spec} {k}"))
    materials.append(RawMaterial("diffuse", name="Light", reflectance=(0.0, 0.0, 0.0), source=spec))
    light_mat = len(materials) - 1
    if o["lights"] == 1:
        meshes.append(_quad_mesh(_CB_LIGHT, light_mat, f"{spec} light", emission=CORNELL_L))
    else:
        tris, L = cornell_emitters(o["lights"], o["seed"])
        meshes += [RawMesh(t, np.array([[0, 1, 2]]), light_mat, emission=tuple(map(float, l)),
                           source=f"{spec} emitter {i}") for i, (t, l) in enumerate(zip(tris, L))]
    cam = RawCamera(_CB_CAMERA.copy(), _CB_FOV, o["resolution"], f"{spec} camera")
    return RawScene(meshes, materials, cam, name="cornell-box", source=spec)


# ------------------------------------------------------------------------------------------------
# veach-mis (numbers from mitsuba-veach_mi-5lights: scene.xml, plate1-4.obj, floor.obj)
# ------------------------------------------------------------------------------------------------

_VM_SPHERES = [  # centre, radius, radiance
    ((10.0, 10.0, 4.0), 0.5, 800.0),
    ((-3.75, 0.0, 0.0), 0.03333, 901.803),
    ((-1.25, 0.0, 0.0), 0.1, 100.0),
    ((1.25, 0.0, 0.0), 0.3, 11.1111),
    ((3.75, 0.0, 0.0), 0.9, 1.23457),
]
_VM_PLATES = [  # (y, z) of the x = +4 edge's two corners, the plate spans x ∈ [-4, 4]; alpha
    ((-2.70651, 0.25609), (-2.08375, -0.526323), 0.005),
    ((-3.28825, 1.36972), (-2.83856, 0.476536), 0.02),
    ((-3.73096, 2.70046), (-3.43378, 1.74564), 0.05),
    ((-3.99615, 4.0667), (-3.82069, 3.08221), 0.1),
]
_VM_FLOOR_Y, _VM_WALL_Z = -4.14615, -2.0


def veach_mis(*, resolution=(384, 256), seed=0) -> RawScene:
    """Veach's MIS scene, 5 sphere lights over 4 glossy plates (seed is accepted and unused).

    Mitsuba's roughplastic plates (Beckmann, diffuse 0.07 0.09 0.13, IOR 2, alpha 0.005-0.1)
    become "coateddiffuse" with eta 2 and the same alpha, an approximation (GGX, no thickness).

    Camera: Mitsuba's lookAt (0,2,15) → (0,-2,2.5), up +y (its two scale x=-1 cancel). Mitsuba's
    camera +x is the image's left, and lookAt sets it to cross(up, dir) = world -x here, so world +x
    is on the image's right: `look_at_rh` gives the same, and the big dim light (x = +3.75, r 0.9)
    appears on the right. fov 28° on the shorter axis (Mitsuba fovAxis="smaller"), 3:2 image.
    """
    o = _validate("veach-mis", dict(resolution=resolution, seed=seed))
    spec = _spec("veach-mis", o)
    materials = [RawMaterial("diffuse", name="lamp", reflectance=(0.0, 0.0, 0.0), source=spec),
                 RawMaterial("diffuse", name="floor", reflectance=(0.4, 0.4, 0.4), source=spec)]
    spheres = [RawSphere(c, r, 0, emission=(L, L, L), source=f"{spec} sphere {i}")
               for i, (c, r, L) in enumerate(_VM_SPHERES)]
    y, z = _VM_FLOOR_Y, _VM_WALL_Z
    meshes = [
        RawMesh(np.array([(-10, y, -10), (-10, y, 10), (10, y, 10), (10, y, -10)], np.float64),
                np.array([[0, 1, 2], [2, 3, 0]]), 1, source=f"{spec} floor"),
        RawMesh(np.array([(-10, -10, z), (10, -10, z), (10, 10, z), (-10, 10, z)], np.float64),
                np.array([[0, 1, 2], [2, 3, 0]]), 1, source=f"{spec} wall"),
    ]
    for i, ((y0, z0), (y1, z1), alpha) in enumerate(_VM_PLATES):
        materials.append(RawMaterial("coateddiffuse", name=f"plate{i + 1}", reflectance=(0.07, 0.09, 0.13),
                                     alpha=(alpha, alpha), eta=(2.0, 2.0, 2.0), source=spec))
        corners = np.array([(4, y0, z0), (4, y1, z1), (-4, y1, z1), (-4, y0, z0)], np.float64)
        meshes.append(RawMesh(corners, np.array([[0, 1, 2], [2, 3, 0]]), len(materials) - 1,
                              source=f"{spec} plate{i + 1}"))
    cam = RawCamera(look_at_rh((0, 2, 15), (0, -2, 2.5), (0, 1, 0)), 28.0, o["resolution"], f"{spec} camera")
    return RawScene(meshes, materials, cam, spheres=spheres, name="veach-mis", source=spec)


# ------------------------------------------------------------------------------------------------
# lit-plane (the paper's Fig. 2)
# ------------------------------------------------------------------------------------------------

LIT_PLANE_HEIGHT = 2.0  # lights at y = 2 over the plane [-1, 1]² at y = 0


def lit_plane(*, lights=64, seed=0, power=50.0, resolution=(256, 256)) -> RawScene:
    """A diffuse (0.5) square [-1, 1]² at y = 0 under ``lights`` small white triangle lights.

    The lights face down (-y) at y = 2 over the same square, placed by `scatter_triangles` (seed)
    so they never overlap; all have the same area and radiance, and together emit ``power`` (W,
    luminance). They are one mesh (one light per triangle). The camera sits below them at
    (0, 1.5, 0), looking straight down (image up = -z, image right = +x), with the fov that makes
    the image's longer axis span 90% of the plane: it sees only the plane, never the lights' backs.
    """
    o = _validate("lit-plane", dict(lights=lights, seed=seed, power=power, resolution=resolution))
    spec, n = _spec("lit-plane", o), o["lights"]
    rng = np.random.default_rng(o["seed"])
    tris = scatter_triangles(rng, n, (-1, LIT_PLANE_HEIGHT, -1), (1, 0, 0), (0, 0, 1), (2.0, 2.0), (0, -1, 0), 0.1)
    unit = triangle_power(tris, np.ones((n, 3)))
    L = float(o["power"] / unit.sum())
    materials = [RawMaterial("diffuse", name="plane", reflectance=(0.5, 0.5, 0.5), source=spec),
                 RawMaterial("diffuse", name="lamp", reflectance=(0.0, 0.0, 0.0), source=spec)]
    plane = _quad_mesh([(-1, 0, -1), (-1, 0, 1), (1, 0, 1), (1, 0, -1)], 0, f"{spec} plane")
    lamps = RawMesh(tris.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), 1, emission=(L, L, L),
                    source=f"{spec} lights")
    W, H = o["resolution"]
    fov = math.degrees(2 * math.atan(0.9 / 1.5 * min(W, H) / max(W, H)))  # on the shorter axis
    cam = RawCamera(look_at_rh((0, 1.5, 0), (0, 0, 0), (0, 0, -1)), fov, o["resolution"], f"{spec} camera")
    return RawScene([plane, lamps], materials, cam, name="lit-plane", source=spec)


# ------------------------------------------------------------------------------------------------
# lamp-panel (fireflies: receivers touching, beside and in the plane of an emitter panel)
# ------------------------------------------------------------------------------------------------

# The panel: x ∈ [-PANEL_X, PANEL_X], y ∈ [PANEL_Y0, PANEL_Y1], LAMP_PANEL_GAP in front of the back
# wall z = -1, facing +z; a shelf at y = PANEL_Y0 touches its lower edge, a side wall at
# x = PANEL_X its right edge, and the back wall holds it in its own plane.
PANEL_X, PANEL_Y0, PANEL_Y1 = 0.4, 0.3, 0.8
LAMP_PANEL_GAP = 1e-3


def panel_triangles(lights: int) -> np.ndarray:
    """The panel as a grid of nx × ny cells, two triangles each (2 nx ny ≥ lights, cells near-square,
    the first `lights` triangles kept), wound to face +z. → (lights, 3, 3)."""
    w, h = 2 * PANEL_X, PANEL_Y1 - PANEL_Y0
    cells = -(-lights // 2)
    ny = max(1, round(math.sqrt(cells * h / w)))
    nx = -(-cells // ny)
    xs, ys = np.linspace(-PANEL_X, PANEL_X, nx + 1), np.linspace(PANEL_Y0, PANEL_Y1, ny + 1)
    z = -1.0 + LAMP_PANEL_GAP
    tris = []
    for j in range(ny):
        for i in range(nx):
            a, b = (xs[i], ys[j], z), (xs[i + 1], ys[j], z)
            c, d = (xs[i + 1], ys[j + 1], z), (xs[i], ys[j + 1], z)
            tris += [(a, b, c), (a, c, d)]   # counter-clockwise seen from +z
    return np.asarray(tris[:lights], np.float64)


def lamp_panel(*, lights=64, seed=0, power=10.0, resolution=(128, 96)) -> RawScene:
    """A room corner lit by one lamp panel of ``lights`` triangle emitters (a lamp mesh made area
    lights, as the bathroom and classroom of the paper's evaluation have): the geometry where a
    few rare samples decide an image. A floor (y = 0), a back wall (z = -1) holding the panel
    1e-3 in front of it (its receivers see the panel edge-on: in its plane), a shelf (y = 0.3,
    z ∈ [-1, -0.6]) touching the panel's lower edge at a right angle, and a side wall (x = 0.4)
    touching its right edge. The panel emits ``power`` in all (W, luminance), white; the camera
    looks at the panel's lower right corner from the front and above. ``seed`` is unused (the
    panel is a regular grid)."""
    o = _validate("lamp-panel", dict(lights=lights, seed=seed, power=power, resolution=resolution))
    spec = _spec("lamp-panel", o)
    tris = panel_triangles(o["lights"])
    L = float(o["power"] / triangle_power(tris, np.ones((len(tris), 3))).sum())
    materials = [RawMaterial("diffuse", name=k, reflectance=r, source=spec)
                 for k, r in (("floor", (0.5, 0.5, 0.5)), ("wall", (0.7, 0.7, 0.7)), ("shelf", (0.6, 0.5, 0.4)),
                              ("lamp", (0.0, 0.0, 0.0)))]
    meshes = [
        _quad_mesh([(-2, 0, -1), (-2, 0, 2), (2, 0, 2), (2, 0, -1)], 0, f"{spec} floor"),
        _quad_mesh([(-2, 0, -1), (2, 0, -1), (2, 2, -1), (-2, 2, -1)], 1, f"{spec} back wall"),
        _quad_mesh([(PANEL_X, 0, -1), (PANEL_X, 2, -1), (PANEL_X, 2, 0.5), (PANEL_X, 0, 0.5)], 1, f"{spec} side wall"),
        _quad_mesh([(-1, PANEL_Y0, -1), (-1, PANEL_Y0, -0.6), (PANEL_X, PANEL_Y0, -0.6), (PANEL_X, PANEL_Y0, -1)],
                   2, f"{spec} shelf"),
        RawMesh(tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3), 3, emission=(L, L, L),
                source=f"{spec} panel"),
    ]
    cam = RawCamera(look_at_rh((-0.35, 1.0, 0.9), (0.15, 0.4, -0.9), (0, 1, 0)), 50.0, o["resolution"],
                    f"{spec} camera")
    return RawScene(meshes, materials, cam, name="lamp-panel", source=spec)


BUILTINS = {"cornell-box": cornell_box, "veach-mis": veach_mis, "lit-plane": lit_plane, "lamp-panel": lamp_panel}
