"""RawScene (host, NumPy) -> Scene (device pytree): validation, culling, tables, BVH.

This is the one place that checks a scene, whatever loader produced it:
- NaN or infinite vertices, and indices out of range, are errors naming the source and the row;
- zero-area triangles are dropped, with a warning that gives their count;
- materials, textures, analytic shapes and the light table (docs/design.md §1: one light per emissive
  triangle, sphere or disk) are packed into fixed-size arrays;
- alpha cut-outs become one row per primitive (`model.Alpha`), and only when some primitive has one;
- the BVH is built over the surviving triangles.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .. import model as m
from ..errors import SceneError
from ..geometry import build_bvh
from ..lights._points import EMITTER_SAMPLING
from ..lights._infinite import DISTANT, POINT, SPOT, ExtraLights, build_environment
from ..lights._simple import power_table
from ..lights._tree_build import build_light_tree
from ._raw import (ALPHA_ON_LIGHT, CAMERA_MAX, COORD_MAX, COORD_RULE, F32_MAX, F32_TINY, MAX_PIXELS, RawCamera,
                   RawScene, emits, far_vertex_message, look_at, look_at_rh, shape_range_message)

_DEFAULT_UV = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])


def _mesh_arrays(raw: RawScene):
    """Concatenate every mesh into per-triangle arrays, checking each mesh on the way."""
    verts, normals, uvs, mats, emission, two_sided = [], [], [], [], [], []
    for mesh in raw.meshes:
        where = mesh.source or raw.source or "<mesh>"
        P = np.asarray(mesh.positions, dtype=np.float64)
        F = np.asarray(mesh.indices)
        if P.ndim != 2 or P.shape[1] != 3:
            raise SceneError(where, f"positions must have shape (V, 3), got {P.shape}")
        if F.size == 0:
            continue
        if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
            raise SceneError(where, f"indices must be integer triples, got shape {F.shape} of {F.dtype}")
        bad = ~np.isfinite(P).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise SceneError(where, f"vertex {i} is {P[i].tolist()}; expected finite coordinates "
                                    f"({int(bad.sum())} non-finite vertices in all)")
        if (far := far_vertex_message(P, P, "")) is not None:
            raise SceneError(where, far)
        if F.min() < 0 or F.max() >= len(P):
            i = int(np.flatnonzero((F < 0).any(1) | (F >= len(P)).any(1))[0])
            raise SceneError(where, f"triangle {i} has indices {F[i].tolist()}; expected 0 <= index < {len(P)}")
        if not 0 <= mesh.material < len(raw.materials):
            raise SceneError(where, f"material index {mesh.material} out of range 0..{len(raw.materials) - 1}")
        tri = P[F]
        verts.append(tri)
        ng = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if mesh.normals is not None:
            N = np.asarray(mesh.normals, dtype=np.float64)
            if N.shape != P.shape or not (np.abs(N) <= F32_MAX).all():
                raise SceneError(where, f"normals must be finite (within float32 range) with shape {P.shape}, "
                                        f"got {N.shape}")
            n = N[F]
        else:
            n = np.repeat(ng[:, None, :], 3, axis=1)
        normals.append(n)
        if mesh.uvs is not None:
            UV = np.asarray(mesh.uvs, dtype=np.float64)
            if UV.shape != (len(P), 2) or not np.isfinite(UV).all():
                raise SceneError(where, f"uvs must be finite with shape ({len(P)}, 2), got {UV.shape}")
            if not (np.abs(UV) <= F32_MAX).all():
                i = int(np.argmax(~(np.abs(UV) <= F32_MAX).all(axis=1)))
                raise SceneError(where, f"uv {i} is {UV[i].tolist()} (the texture's uscale/vscale included); expected "
                                        "values within float32 range (3.4e38)")
            uvs.append(UV[F])
        else:
            uvs.append(np.broadcast_to(_DEFAULT_UV, (len(F), 3, 2)))
        mats.append(np.full(len(F), mesh.material))
        L = np.zeros(3) if mesh.emission is None else _check_emission(mesh.emission, where)
        emission.append(np.broadcast_to(L, (len(F), 3)))
        two_sided.append(np.full(len(F), bool(mesh.two_sided)))
    if not verts:
        z = np.zeros
        return z((0, 3, 3)), z((0, 3, 3)), z((0, 3, 2)), z(0, int), z((0, 3)), z(0, bool)
    return tuple(np.concatenate(a) for a in (verts, normals, uvs, mats, emission, two_sided))


def _mesh_alpha(raw: RawScene, uv: np.ndarray):
    """Per-triangle alpha, in `_mesh_arrays`' order: (value (T,), texture (T,), alpha uvs (T, 3, 2) or
    None where every alpha texture reads the material's uvs ``uv``)."""
    X = len(raw.textures)
    value, texture, own = [], [], []
    for mesh in raw.meshes:
        F = np.asarray(mesh.indices)
        if F.size == 0:
            continue
        where = mesh.source or raw.source or "<mesh>"
        a, tex = float(mesh.alpha), int(mesh.alpha_texture)
        if not math.isfinite(a):
            raise SceneError(where, f"alpha {mesh.alpha}; expected a finite number")
        if not -1 <= tex < X:
            raise SceneError(where, f"alpha refers to texture {tex}, but there are {X}")
        if (a < 1 or tex >= 0) and emits(mesh.emission):
            raise SceneError(where, ALPHA_ON_LIGHT)
        value.append(np.full(len(F), a))
        texture.append(np.full(len(F), tex))
        if mesh.alpha_uvs is not None:
            UV = np.asarray(mesh.alpha_uvs, dtype=np.float64)
            n = len(mesh.positions)
            if UV.shape != (n, 2) or not (np.abs(UV) <= F32_MAX).all():
                raise SceneError(where, f"alpha uvs must be finite with shape ({n}, 2), got {UV.shape}")
            own.append(UV[F])
        else:
            own.append(None)
    if not value:
        return np.ones(0), np.full(0, -1), None
    auv = None
    if any(x is not None for x in own):
        parts, lo = [], 0
        for x, v in zip(own, value):
            parts.append(uv[lo:lo + len(v)] if x is None else x)
            lo += len(v)
        auv = np.concatenate(parts)
    return np.concatenate(value), np.concatenate(texture), auv


def _alpha(value, texture, auv, raw: RawScene) -> m.Alpha | None:
    """The device `Alpha` over every primitive (triangles, then spheres and disks), or None when all
    are opaque (alpha >= 1, no texture)."""
    for d in raw.disks:
        if not math.isfinite(d.alpha):
            raise SceneError(d.source or raw.source, f"disk alpha {d.alpha}; expected a finite number")
        if d.alpha < 1 and emits(d.emission):
            raise SceneError(d.source or raw.source, ALPHA_ON_LIGHT)
    value = np.concatenate([value, np.ones(len(raw.spheres)), [float(d.alpha) for d in raw.disks]])
    texture = np.concatenate([texture, np.full(len(raw.spheres) + len(raw.disks), -1)])
    if not ((value < 1) | (texture >= 0)).any():
        return None
    fd = jnp.result_type(float)
    return m.Alpha(texture=jnp.asarray(texture, jnp.int32), value=jnp.asarray(value, fd),
                   uvs=None if auv is None else jnp.asarray(auv, fd))


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _check_emission(L, where: str):
    L = np.asarray(L, dtype=np.float64)
    if L.shape != (3,) or not np.isfinite(L).all() or (L < 0).any():
        raise SceneError(where, f"emission must be 3 finite non-negative values, got {L.tolist()}")
    return L


def _materials(raw: RawScene) -> m.Materials:
    """The material table. A textured channel stores its factor (the material's ``scale``) in place
    of the constant, as `integrand` multiplies the texture's value by it."""
    if not raw.materials:
        raise SceneError(raw.source, "scene has no materials")
    X = len(raw.textures)
    rows = []
    for mat in raw.materials:
        where = mat.source or raw.source
        if mat.kind not in m.MATERIAL_KINDS:
            raise SceneError(where, f"material {mat.name!r} has kind {mat.kind!r}; "
                                    f"expected one of {sorted(m.MATERIAL_KINDS)}")
        for what, t in (("reflectance", mat.reflectance_texture), ("transmittance", mat.transmittance_texture)):
            if not -1 <= t < X:
                raise SceneError(where, f"material {mat.name!r}: {what} refers to texture {t}, but there are {X}")
        if not (math.isfinite(mat.scale) and mat.scale >= 0):
            raise SceneError(where, f"material {mat.name!r}: scale {mat.scale}; expected a non-negative number")

        def channel(rgb, tex, hi=1.0 if mat.kind == "diffusetransmission" else np.inf):
            return (mat.scale,) * 3 if tex >= 0 else tuple(np.minimum(np.asarray(rgb, float) * mat.scale, hi))

        rows.append((m.MATERIAL_KINDS[mat.kind], channel(mat.reflectance, mat.reflectance_texture),
                     mat.reflectance_texture, mat.alpha, mat.eta, mat.k,
                     channel(mat.transmittance, mat.transmittance_texture), mat.transmittance_texture))
    kind, refl, tex, alpha, eta, k, trans, trans_tex = zip(*rows)
    fd = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), jnp.result_type(float))  # noqa: E731
    transmissive = any(mat.kind == "diffusetransmission" for mat in raw.materials)
    return m.Materials(kind=jnp.asarray(kind, jnp.int32), reflectance=fd(refl), texture=jnp.asarray(tex, jnp.int32),
                       alpha=fd(alpha), eta=fd(eta), k=fd(k), names=tuple(x.name for x in raw.materials),
                       transmittance=fd(trans) if transmissive else None,
                       transmittance_texture=jnp.asarray(trans_tex, jnp.int32) if transmissive else None,
                       kinds=tuple(sorted(set(kind))))


def _textures(raw: RawScene) -> m.Textures:
    imgs = [np.asarray(t.image, dtype=np.float32) for t in raw.textures]
    for t, img in zip(raw.textures, imgs):
        if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
            raise SceneError(t.source, f"texture must be an (H, W, 3) RGB image, got shape {img.shape}")
        if not np.isfinite(img).all():
            raise SceneError(t.source, "texture has non-finite texels")
    sizes = [img.shape[0] * img.shape[1] for img in imgs]
    offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32) if imgs else np.zeros(0, np.int32)
    texel = np.concatenate([img.reshape(-1, 3) for img in imgs]) if imgs else np.zeros((1, 3), np.float32)
    nearest = [t.nearest for t in raw.textures]
    return m.Textures(texel=jnp.asarray(texel, jnp.result_type(float)), offset=jnp.asarray(offset),
                      width=jnp.asarray([img.shape[1] for img in imgs], jnp.int32),
                      height=jnp.asarray([img.shape[0] for img in imgs], jnp.int32),
                      nearest=jnp.asarray(nearest, bool) if any(nearest) else None)


def _extra_lights(raw: RawScene, has_area: bool):
    """The scene's non-shape lights as `ExtraLights`, or None (jaxmcv.lights._infinite)."""
    if not raw.lights:
        return None
    fd = jnp.result_type(float)
    kinds = {"distant": DISTANT, "point": POINT, "spot": SPOT}
    envs = [x for x in raw.lights if x.kind == "infinite"]
    delta = [x for x in raw.lights if x.kind != "infinite"]
    if len(envs) > 1:
        raise SceneError(envs[1].source or raw.source, f"{len(envs)} infinite lights; jaxmcv models at most one "
                                                       "(merge them into one image)")
    for x in raw.lights:
        if x.kind != "infinite" and x.kind not in kinds:
            raise SceneError(x.source or raw.source, f"light kind {x.kind!r}; expected infinite, distant, point or spot")
        vals = np.asarray(x.L if x.kind != "infinite" else x.image, float)
        if not (np.all(np.isfinite(vals)) and np.all(vals >= 0)):
            raise SceneError(x.source or raw.source, f"{x.kind} light: radiance must be finite and non-negative")
        if vals.max(initial=0.0) > 0:  # as the area lights': the variance squares the samples
            _check_radiance_range(vals.reshape(-1), x.source or raw.source, fd)
        if x.kind in ("point", "spot") and not np.all(np.abs(np.asarray(x.p, float)) <= COORD_MAX):
            raise SceneError(x.source or raw.source, f"{x.kind} light: position {np.asarray(x.p, float).tolist()}; "
                                                     + COORD_RULE)
        w = np.asarray(x.w, float)
        if x.kind in ("distant", "spot") and not (np.all(np.isfinite(w)) and np.linalg.norm(w) > 0):
            raise SceneError(x.source or raw.source, f"{x.kind} light: direction {w.tolist()}; expected a finite, "
                                                     "non-zero direction")
    env = None
    if envs:
        e = envs[0]
        img = np.asarray(e.image, float)
        if img.ndim != 3 or img.shape[0] != img.shape[1] or img.shape[2] != 3:
            raise SceneError(e.source or raw.source, f"infinite light image of shape {img.shape}; expected a square "
                                                     "(R, R, 3) image in the equal-area mapping")
        if img.max() > 0:
            env = build_environment(img, np.eye(3) if e.to_world is None else e.to_world, fd)
    if env is None and not delta:
        return None
    D = len(delta)
    count = D + (env is not None)
    arr = lambda rows, shape: jnp.asarray(np.asarray(rows, float).reshape(shape), fd)  # noqa: E731
    unit = lambda v: np.asarray(v, float) / max(np.linalg.norm(v), 1e-30)  # noqa: E731
    return ExtraLights(kind=jnp.asarray([kinds[x.kind] for x in delta], jnp.int32).reshape(D),
                       L=arr([x.L for x in delta], (D, 3)), p=arr([x.p for x in delta], (D, 3)),
                       w=arr([unit(x.w) for x in delta], (D, 3)),
                       cos_start=arr([x.cos_start for x in delta], (D,)), cos_end=arr([x.cos_end for x in delta], (D,)),
                       p_extra=jnp.asarray(count / (count + 1) if has_area else 1.0, fd), environment=env)


def _shapes(raw: RawScene):
    """Analytic shapes -> (Shapes, emission (A, 3), two_sided (A,), bounds lo/hi (A, 3))."""
    kind, center, normal, radius, material, L, two = [], [], [], [], [], [], []
    for s in raw.spheres:
        where = s.source or raw.source
        c = np.asarray(s.center, dtype=np.float64)
        if not (np.isfinite(c).all() and math.isfinite(s.radius) and s.radius > 0):
            raise SceneError(where, f"sphere needs a finite centre and radius > 0, got {c.tolist()}, {s.radius}")
        if (bad := shape_range_message(c, s.radius)) is not None:
            raise SceneError(where, f"sphere: {bad}")
        kind.append(m.SPHERE), center.append(c), radius.append(s.radius)
        normal.append([-1.0 if s.flip_normal else 1.0, 0.0, 0.0])
        material.append(s.material), two.append(s.two_sided)
        L.append(np.zeros(3) if s.emission is None else _check_emission(s.emission, where))
    for d in raw.disks:
        where = d.source or raw.source
        c, n = np.asarray(d.center, dtype=np.float64), np.asarray(d.normal, dtype=np.float64)
        if not (np.isfinite(c).all() and np.isfinite(n).all() and np.linalg.norm(n) > 0
                and math.isfinite(d.radius) and d.radius > 0):
            raise SceneError(where, "disk needs finite centre, non-zero normal and radius > 0")
        if (bad := shape_range_message(c, d.radius)) is not None:
            raise SceneError(where, f"disk: {bad}")
        kind.append(m.DISK), center.append(c), normal.append(_unit(n)), radius.append(d.radius)
        material.append(d.material), two.append(d.two_sided)
        L.append(np.zeros(3) if d.emission is None else _check_emission(d.emission, where))
    A = len(kind)
    for i, mat in enumerate(material):
        if not 0 <= mat < len(raw.materials):
            raise SceneError(raw.source, f"shape {i} has material {mat} out of range")
    center = np.asarray(center, dtype=np.float64).reshape(A, 3)
    normal = np.asarray(normal, dtype=np.float64).reshape(A, 3)
    radius = np.asarray(radius, dtype=np.float64).reshape(A)
    kind = np.asarray(kind, dtype=np.int32).reshape(A)
    # Disk extent along axis i is r * sqrt(1 - n_i^2); a sphere's is r.
    ext = np.where((kind == m.DISK)[:, None], radius[:, None] * np.sqrt(np.clip(1 - normal**2, 0, 1)),
                   radius[:, None])
    fd = jnp.result_type(float)  # the enabled default: float32, or float64 under jax_enable_x64
    shapes = m.Shapes(kind=jnp.asarray(kind), center=jnp.asarray(center, fd),
                      normal=jnp.asarray(normal, fd), radius=jnp.asarray(radius, fd),
                      material=jnp.asarray(np.asarray(material, np.int32).reshape(A)))
    return (shapes, np.asarray(L, np.float64).reshape(A, 3), np.asarray(two, bool).reshape(A),
            center, normal, radius, kind, center - ext, center + ext)


def _lights(tri, L_tri, two_tri, shape_data, where="") -> tuple[m.Lights, np.ndarray]:
    """The light table (docs/design.md §1) and light_of (P,): primitive id -> light index or -1."""
    _, L_s, two_s, center, normal, radius, kind, lo_s, hi_s = shape_data
    T, A = len(tri), len(kind)
    emit_t = np.flatnonzero((L_tri > 0).any(axis=1))
    emit_s = np.flatnonzero((L_s > 0).any(axis=1))
    n_t, n_s = len(emit_t), len(emit_s)
    N = n_t + n_s
    t = tri[emit_t]
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    area_t = 0.5 * np.linalg.norm(cross, axis=1)
    p = np.zeros((N, 3, 3))
    p[:n_t] = t
    p[n_t:, 0] = center[emit_s]
    p[n_t:, 1] = normal[emit_s]
    r = np.concatenate([np.zeros(n_t), radius[emit_s]])
    ks = kind[emit_s]
    area_s = np.where(ks == m.SPHERE, 4 * np.pi * radius[emit_s] ** 2, np.pi * radius[emit_s] ** 2)
    area = np.concatenate([area_t, area_s])
    L = np.concatenate([L_tri[emit_t], L_s[emit_s]])
    two = np.concatenate([two_tri[emit_t], two_s[emit_s]])
    power = np.pi * L.mean(axis=1) * area * np.where(two, 2.0, 1.0)
    _check_radiance_range(L, where, jnp.result_type(float))  # before the power, which it bounds
    if N and not float(power.sum()) <= F32_MAX:  # the device's light table, tree and pmf are float32
        raise SceneError(str(where), f"the area lights' total power (π L area) is {float(power.sum()):.3g}, beyond "
                                     "float32's range (3.4e38); expected less: rescale the emission or the geometry")
    axis = np.concatenate([_unit(cross), np.where((ks == m.DISK)[:, None], normal[emit_s], [0.0, 0.0, 1.0])])
    # Normal cones (Conty Estevez & Kulla 2018): flat emitters theta_o = 0 (pi when two-sided),
    # spheres emit in every direction (theta_o = pi); every diffuse emitter has theta_e = pi/2.
    theta_o = np.where(two | (np.concatenate([np.full(n_t, m.TRIANGLE), ks]) == m.SPHERE), np.pi, 0.0)
    lo = np.concatenate([t.min(axis=1), lo_s[emit_s]])
    hi = np.concatenate([t.max(axis=1), hi_s[emit_s]])
    prim = np.concatenate([emit_t, T + emit_s]).astype(np.int32)
    light_of = np.full(T + A, -1, np.int32)
    light_of[prim] = np.arange(N, dtype=np.int32)
    fd = lambda x: jnp.asarray(x, jnp.result_type(float))  # noqa: E731
    kinds = np.concatenate([np.full(n_t, m.TRIANGLE), ks]).astype(np.int32)
    lights = m.Lights(kind=jnp.asarray(kinds),
                      p=fd(p), radius=fd(r), area=fd(area), L=fd(L), power=fd(power), axis=fd(axis),
                      theta_o=fd(theta_o), theta_e=fd(np.full(N, np.pi / 2)), two_sided=jnp.asarray(two),
                      lo=fd(lo), hi=fd(hi), primitive=jnp.asarray(prim),
                      kinds=tuple(int(k) for k in np.unique(kinds)))
    return lights, light_of


def _finite(value) -> bool:
    try:
        return bool(np.isfinite(np.asarray(value, dtype=np.float64)).all())
    except (TypeError, ValueError):
        return False


def resolve_camera(raw_camera: RawCamera | None, *, camera=None, resolution=None, bounds=None,
                   where: str = "", left_handed: bool = False) -> RawCamera:
    """Apply the `camera=` and `resolution=` overrides that every spec accepts.

    camera: a RawCamera, or a dict with eye, target, up (default +y) and fov (degrees, default the
    scene's or 40). The dict is a look-at in the scene's own handedness: pbrt's left-handed LookAt
    for pbrt files (`left_handed`), the unmirrored right-handed one for everything else. With
    neither a camera in the scene nor an override, frame the bounds: look at their centre along -z
    from far enough that the bounding sphere fills the fov.
    """
    look = look_at if left_handed else look_at_rh
    cam = raw_camera
    if isinstance(camera, RawCamera):
        cam = camera
    elif camera is not None:
        try:
            eye, target = camera["eye"], camera["target"]
        except (TypeError, KeyError):
            raise SceneError(where, f"camera= must be a RawCamera or dict(eye=, target=, up=, fov=), got {camera!r}")
        bad = [k for k in ("eye", "target", "up", "fov") if k in camera and not _finite(camera[k])]
        if bad:
            raise SceneError("camera", f"{bad[0]}={camera[bad[0]]!r}; expected finite numbers")
        fov = float(camera.get("fov", cam.fov if cam else 40.0))
        res = cam.resolution if cam else (512, 512)
        cam = RawCamera(look(eye, target, camera.get("up", (0, 1, 0))), fov, res, source="camera=")
    if cam is None:
        lo, hi = bounds if bounds is not None else (np.zeros(3), np.ones(3))
        c, radius = (lo + hi) / 2, max(np.linalg.norm(hi - lo) / 2, 1e-3)
        fov = 40.0
        dist = radius / math.sin(math.radians(fov) / 2)
        cam = RawCamera(look(c + [0, 0, dist], c, (0, 1, 0)), fov, (512, 512), source="auto-framing")
    if resolution is not None:
        try:
            W, H = (int(v) for v in resolution)
        except (TypeError, ValueError, OverflowError):
            raise SceneError(where, f"resolution must be (W, H), got {resolution!r}")
        if W < 1 or H < 1 or W * H > MAX_PIXELS:
            raise SceneError(where, f"resolution must be positive and at most 2^28 pixels, got {W}x{H}")
        cam = RawCamera(cam.camera_to_world, cam.fov, (W, H), cam.source)
    try:
        W, H = (int(v) for v in cam.resolution)
    except (TypeError, ValueError, OverflowError):
        raise SceneError(cam.source or where, f"camera resolution must be (W, H), got {cam.resolution!r}") from None
    if W < 1 or H < 1 or W * H > MAX_PIXELS:
        raise SceneError(cam.source or where, f"camera resolution {W}x{H}; expected positive sizes and at most "
                                              f"2^28 ({MAX_PIXELS}) pixels")
    if not 0 < cam.fov < 180:
        raise SceneError(cam.source or where, f"fov must be in (0, 180) degrees, got {cam.fov}")
    M = np.asarray(cam.camera_to_world, dtype=np.float64)
    if M.shape != (4, 4) or not np.isfinite(M).all() or abs(np.linalg.det(M[:3, :3])) < 1e-12:
        raise SceneError(cam.source or where, "camera transform must be a finite, invertible 4x4 matrix")
    if not np.all(np.abs(M[:3, 3]) <= CAMERA_MAX):
        raise SceneError(cam.source or where, f"the camera stands at {M[:3, 3].tolist()}; expected a position within "
                                              "±1e11 (the renderer's float32 ray tests overflow beyond that)")
    return cam


def radiance_range(dtype) -> tuple[float, float]:
    """(lo, hi): the brightest emitter's radiance a render in `dtype` supports.

    The variance estimates square the sample values, and a sample is the radiance times the BSDF,
    geometry and 1/pdf factors, which can reach many times the radiance: hi = √max / 10⁴ and
    lo = √tiny · 10⁴ keep those squares inside the float range, with 8 decades of headroom
    (float32: 1.8e15 and 1.1e-15).
    """
    f = np.finfo(dtype)
    return float(np.sqrt(f.tiny) * 1e4), float(np.sqrt(f.max) / 1e4)


def _check_radiance_range(L: np.ndarray, where, dtype=None) -> None:
    """SceneError when the brightest emitter lies outside `radiance_range` of ``dtype`` (default L's)."""
    if L.size == 0:
        return
    dtype = np.dtype(L.dtype if dtype is None else dtype)
    lo, hi = radiance_range(dtype)
    top = float(np.max(L))
    if lo <= top <= hi:
        return
    name = dtype.name
    side = f"above {hi:.2g}, the brightest" if top > hi else f"below {lo:.2g}, the dimmest"
    raise SceneError(str(where), f"the brightest emitter's radiance {top:.3g} is {side} a {name} render supports "
                     f"(its variance squares the samples; {name} spans {np.finfo(dtype).tiny:.2g} to "
                     f"{np.finfo(dtype).max:.2g}): rescale the emission (built-in scenes: emission_scale=)"
                     + (" or enable float64 (JAX_ENABLE_X64=1)" if name == "float32" else ""))


def build_scene(raw: RawScene, *, camera=None, resolution=None, tracer: str = "jax",
                emitter_sampling: str = "solid_angle") -> m.Scene:
    """Validate a RawScene and assemble the device Scene (see module docstring).

    camera / resolution: overrides, see `resolve_camera`. tracer: "jax" (default; the one that runs
    on GPU) or "embree" (CPU, `pip install 'jaxmcv[embree]'`). emitter_sampling: "solid_angle"
    (default) or "area", how points on the area lights are sampled (`Lights.emitter_sampling`).
    """
    if tracer not in ("jax", "embree"):
        raise SceneError(raw.source, f"tracer={tracer!r}; expected 'jax' or 'embree'")
    if emitter_sampling not in EMITTER_SAMPLING:
        raise SceneError(raw.source, f"emitter_sampling={emitter_sampling!r}; expected 'solid_angle' or 'area'")
    warnings = list(raw.warnings)
    tri, ns, uv, mat, L_tri, two_tri = _mesh_arrays(raw)
    a_val, a_tex, a_uv = _mesh_alpha(raw, uv)
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # The device's normal is cross(e1, e2) over its float32 length: a triangle whose squared length
    # flushes to 0 in float32 (too small, or collapsed by float32 rounding) is never hit and shades
    # black, so it is zero-area too.
    t32 = tri.astype(np.float32)
    with np.errstate(under="ignore", over="ignore", invalid="ignore"):
        c32 = np.cross(t32[:, 1] - t32[:, 0], t32[:, 2] - t32[:, 0])
        n2_32 = np.einsum("ij,ij->i", c32, c32)
    keep = (area2 > 0) & (n2_32 >= F32_TINY)
    dropped_emitters = int((~keep & (L_tri > 0).any(axis=1)).sum())
    if not keep.all():
        parts = [f"{dropped_emitters} of them emitters"] if dropped_emitters else []
        if (only32 := int((~keep & (area2 > 0)).sum())):
            parts.append(f"{only32} of them zero-area only in float32, the renderer's precision: too small or "
                         "too thin for their distance from the origin")
        of_them = f" ({'; '.join(parts)})" if parts else ""
        warnings.append(f"{raw.source}: dropped {int((~keep).sum())} zero-area triangles{of_them}")
        tri, ns, uv, mat, L_tri, two_tri = (a[keep] for a in (tri, ns, uv, mat, L_tri, two_tri))
        a_val, a_tex = a_val[keep], a_tex[keep]
        a_uv = None if a_uv is None else a_uv[keep]
    # Shading normals: unit length, and the geometric normal where the file gave a zero normal.
    ng = np.repeat(_unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))[:, None], 3, axis=1)
    ns = _unit(ns)
    ns = np.where((np.linalg.norm(ns, axis=-1, keepdims=True) > 0), ns, ng)
    shape_data = _shapes(raw)
    shapes, lo_s, hi_s = shape_data[0], shape_data[7], shape_data[8]
    lights, light_of = _lights(tri, L_tri, two_tri, shape_data, raw.source)
    lights = dataclasses.replace(lights, emitter_sampling=emitter_sampling)
    extra = _extra_lights(raw, lights.area.shape[0] > 0)
    if lights.area.shape[0] == 0 and extra is None:
        n = dropped_emitters
        why = f" (dropped {n} zero-area emitter{'s' * (n != 1)})" if n else ""
        warnings.append(f"{raw.source}: the scene has no lights{why}; it loads, but rendering it is an error")
    pts = [tri.reshape(-1, 3), lo_s, hi_s]
    allp = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) else np.zeros((1, 3))
    bounds = (allp.min(axis=0), allp.max(axis=0))
    cam = resolve_camera(raw.camera, camera=camera, resolution=resolution, bounds=bounds, where=raw.source,
                         left_handed=str(raw.source).lower().endswith(".pbrt"))
    M = np.asarray(cam.camera_to_world, dtype=np.float64)

    tri32 = tri.astype(np.float32)  # the BVH and Embree are float32 structures (jaxmcv.geometry)
    fd = jnp.result_type(float)  # the enabled default float: float64 under jax_enable_x64
    handle = -1
    if tracer == "embree":
        from ..geometry import _embree  # optional dependency (embreex): imported only when asked for

        handle = _embree.register(tri32)
    info = m.SceneInfo(name=raw.name, source=str(raw.source), warnings=tuple(warnings),
                       bounds=(tuple(map(float, bounds[0])), tuple(map(float, bounds[1]))), handle=handle)
    return m.Scene(
        vertices=jnp.asarray(tri, fd), normals=jnp.asarray(ns, fd), uvs=jnp.asarray(uv, fd),
        material=jnp.asarray(mat, jnp.int32), shapes=shapes, materials=_materials(raw), textures=_textures(raw),
        lights=lights, light_of=jnp.asarray(light_of),
        camera=m.Camera(camera_to_world=jnp.asarray(M, fd),
                        tan_half_fov=jnp.asarray(math.tan(math.radians(cam.fov) / 2), fd),
                        resolution=tuple(cam.resolution)),
        bvh=build_bvh(tri32), tracer=tracer, info=info,
        power_table=power_table(lights.power) if lights.area.shape[0] else None, extra_lights=extra,
        alpha=_alpha(a_val, a_tex, a_uv, raw),
        light_tree=build_light_tree(lights) if lights.area.shape[0] else None)
