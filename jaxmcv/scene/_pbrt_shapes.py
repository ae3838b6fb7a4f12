"""Where things are in a pbrt-v4 scene (for `_pbrt`): transforms, shapes and instances.

`ShapeDirectives` holds the directives that change the current transform (Translate, Rotate,
LookAt, Transform, CoordSysTransform, ReverseOrientation, ...) and those that place geometry:
Shape (trianglemesh, plymesh, full spheres and disks; pbrt-v4's "alpha" cut-outs on meshes and
disks) and ObjectBegin/End/ObjectInstance. Every shape is taken to world space here, re-wound so
that ``cross(p1 - p0, p2 - p0)`` is pbrt-v4's normal (see `_pbrt`). It is a mixin of the loader in
`_pbrt`, whose state and helpers (``state``, ``stack``, ``named_cs``, ``materials``, ``objects``,
``object_def``, ``ply_cache``; ``numbers``, ``string_arg``, ``params``, ``need_world``,
``resolve``, ``pop``, ``warn``, ``unused``, ``alpha_param``) it uses.
"""

from __future__ import annotations

import math

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._pbrt_files import file_problem, read_ply
from jaxmcv.scene._pbrt_materials import INTERFACE
from jaxmcv.scene._raw import (ALPHA_ON_LIGHT, F32_MAX, RawDisk, RawMaterial, RawMesh, RawSphere, clip, emits,
                               far_vertex_message, first_bad_vertex, look_at, shape_range_message)

SHAPES = ("trianglemesh", "plymesh", "sphere", "disk")


def _rotate(angle, axis):
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    m = np.eye(4)
    m[:3, :3] = c * np.eye(3) + s * K + (1 - c) * np.outer(a, a)
    return m


def _scale_of(L, cols, where, what):
    """The common length of columns ``cols`` of the 3×3 ``L`` if they are orthogonal and of equal
    length (a similarity on them), else a SceneError."""
    C = L[:, cols]
    G = C.T @ C
    s2 = float(np.trace(G)) / len(cols)
    if not s2 > 0 or np.max(np.abs(G - s2 * np.eye(len(cols)))) > 1e-4 * s2:
        raise SceneError(where, f"{what} under a non-uniform scale or shear is not supported; "
                                "expected a rotation, translation and uniform scale")
    return math.sqrt(s2)


class ShapeDirectives:
    """The loader's transform, shape and instancing directives (a mixin of `_pbrt._Loader`)."""

    # -- transforms ------------------------------------------------------------------------

    def apply(self, m, where=None, name="the transform"):
        """CTM = CTM · m, unless transforms are for the end time (no motion blur). The product must
        stay finite (Scale 1e200 twice overflows float64)."""
        if not self.state.moving:
            with np.errstate(over="ignore", invalid="ignore"):
                ctm = self.state.ctm @ m
            if not np.all(np.isfinite(ctm)):
                raise SceneError(where, f"{name}: the current transform overflows (its entries are no longer "
                                        "finite numbers); expected transforms of a reasonable scale")
            self.state.ctm = ctm

    def d_Identity(self, lex, tok, where):
        if not self.state.moving:
            self.state.ctm = np.eye(4)

    def d_Translate(self, lex, tok, where):
        m = np.eye(4)
        m[:3, 3] = self.numbers(lex, tok, 3)
        self.apply(m, where, "Translate")

    def d_Scale(self, lex, tok, where):
        self.apply(np.diag(self.numbers(lex, tok, 3) + [1.0]), where, "Scale")

    def d_Rotate(self, lex, tok, where):
        a, x, y, z = self.numbers(lex, tok, 4)
        if not math.hypot(x, y, z) > 0:
            raise SceneError(where, "Rotate: the axis is zero; expected angle x y z with a "
                                    "non-zero axis")
        self.apply(_rotate(a, (x, y, z)), where, "Rotate")

    def d_LookAt(self, lex, tok, where):
        v = self.numbers(lex, tok, 9)
        try:
            world_from_camera = look_at(v[0:3], v[3:6], v[6:9])
        except ValueError as e:
            raise SceneError(where, f"LookAt: {str(e).removeprefix('look-at: ')}") from None
        self.apply(np.linalg.inv(world_from_camera), where, "LookAt")

    def d_Transform(self, lex, tok, where):
        m = np.array(self.numbers(lex, tok, 16)).reshape(4, 4).T  # column-major in the file
        if not self.state.moving:
            self.state.ctm = m

    def d_ConcatTransform(self, lex, tok, where):
        self.apply(np.array(self.numbers(lex, tok, 16)).reshape(4, 4).T, where, "ConcatTransform")

    def d_CoordinateSystem(self, lex, tok, where):
        self.named_cs[self.string_arg(lex, tok)] = self.state.ctm.copy()

    def d_CoordSysTransform(self, lex, tok, where):
        n = self.string_arg(lex, tok)
        if n not in self.named_cs:
            raise SceneError(where, f'CoordSysTransform: unknown coordinate system "{clip(n)}"; '
                                    f"expected one of {clip(', '.join(sorted(self.named_cs)) or 'none', 200)}")
        self.state.ctm = self.named_cs[n].copy()

    def d_ActiveTransform(self, lex, tok, where):
        t = lex.next()
        if t is None or t.value not in ("StartTime", "EndTime", "All"):
            raise SceneError(where, "ActiveTransform expects StartTime, EndTime or All")
        self.state.moving = t.value == "EndTime"
        if self.state.moving:
            self.warn(where, "ActiveTransform EndTime: motion blur is not supported; transforms "
                             "for the end time are ignored")

    def d_TransformTimes(self, lex, tok, where):
        self.numbers(lex, tok, 2)
        self.warn(where, "TransformTimes is ignored (no motion blur)")

    def d_ReverseOrientation(self, lex, tok, where):
        self.state.reverse = not self.state.reverse

    # -- shapes ----------------------------------------------------------------------------

    def d_Shape(self, lex, tok, where):
        kind = self.string_arg(lex, tok, "a quoted shape type")
        ps = self.params(lex, f'Shape "{kind}"', "shape")
        self.need_world("Shape", where)
        if kind not in SHAPES:
            raise SceneError(where, f'Shape "{kind}" is not supported; expected one of '
                                    f"{', '.join(SHAPES)}")
        st = self.state
        if st.material is None:
            if self.default_material is None:
                self.materials.append(RawMaterial("diffuse", "pbrt default", source=where))
                self.default_material = len(self.materials) - 1
            st.material = (self.default_material, None)
        material, uvmap = st.material
        alpha = self.alpha_param(ps)
        emission, two_sided = None, False
        if st.area_light is not None:
            emission, two_sided, _ = st.area_light
            if self.object_def is not None:
                self.warn(where, f'Shape "{kind}": area lights inside ObjectBegin are dropped '
                                 "(as in pbrt-v4)")
                emission, two_sided = None, False
        textured = material >= 0 and max(self.materials[material].reflectance_texture,
                                          self.materials[material].transmittance_texture) >= 0
        cutout = alpha[:2] not in ((1.0, -1), (0.0, -1))  # alpha 0: dropped below, lights included
        if cutout and emits(emission):
            raise SceneError(ps.at("alpha"), f'Shape "{kind}": {ALPHA_ON_LIGHT}')
        shape = getattr(self, "shape_" + kind)(ps, where, st.ctm, st.reverse, material, uvmap, emission,
                                               two_sided, textured, alpha if cutout else (1.0, -1, None))
        self.unused(ps)
        if material == INTERFACE:
            self.warn(where, f'Shape "{kind}" has the "interface" material and is dropped (it is '
                             "invisible)")
            return
        if alpha[:2] == (0.0, -1):  # pbrt-v4 ignores every hit on it and masks all its emission
            self.warn(ps.at("alpha"), f'Shape "{kind}" has alpha 0 and is dropped (it is invisible, and '
                                      "emits nothing)")
            return
        if self.object_def is not None:
            self.objects[self.object_def[0]].append(shape)
        else:
            self.add(shape)

    def add(self, shape):
        {RawMesh: self.meshes, RawSphere: self.spheres, RawDisk: self.disks}[type(shape)].append(
            shape)

    def shape_trianglemesh(self, ps, where, *rest):
        P = ps.array("P", "point3", 3)
        if P is None:
            raise SceneError(where, 'Shape "trianglemesh": needs "point3 P"')
        idx = ps.array("indices", "integer", 3, integer=True)
        if idx is None:
            if len(P) != 3:
                raise SceneError(where, 'Shape "trianglemesh": "integer indices" may be left out '
                                        f"only for exactly 3 vertices; P has {len(P)}")
            idx = np.array([[0, 1, 2]])
        N, uv = ps.array("N", "normal", 3), ps.array("uv", "point2", 2)
        for arr, name, decl in ((N, "N", '"normal N"'), (uv, "uv", '"point2 uv"')):
            if arr is not None and not np.all(np.abs(arr) <= F32_MAX):
                i = int(np.argmax(~np.all(np.abs(arr) <= F32_MAX, axis=1)))
                raise SceneError(ps.at(name), f'Shape "trianglemesh": {decl}, entry {i} is {arr[i].tolist()}; '
                                              "expected finite numbers within float32 range (|x| <= 3.4e38)")
        if ps.has("S"):
            ps.ignore("S")
            self.warn(ps.at("S"), 'Shape "trianglemesh": tangents "S" are ignored')
        ps.ignore("faceIndices")
        _check_vertices(P, ps.at("P"), 'Shape "trianglemesh": "point3 P"')
        return self.mesh(P, idx, N, uv, where, 'Shape "trianglemesh"', *rest)

    def shape_plymesh(self, ps, where, *rest):
        fname = ps.one("filename", "string", None)
        if not fname:
            raise SceneError(where, 'Shape "plymesh": needs "string filename"')
        if ps.has("displacement"):
            raise SceneError(ps.at("displacement"), 'Shape "plymesh": "displacement" is '
                                                    "not supported")
        ps.ignore("edgelength")
        fwhere = ps.at("filename")
        full, shown = self.resolve(fname, fwhere, "PLY file")
        if (why := file_problem(full)) is not None:
            raise SceneError(fwhere, f'Shape "plymesh": file {clip(shown, 200)} {why}')
        if full not in self.ply_cache:
            self.ply_cache[full] = read_ply(full, fwhere, self.warn)
        P, N, uv, F = self.ply_cache[full]
        _check_vertices(P, fwhere, f'Shape "plymesh": file {shown}')
        return self.mesh(P, F, N, uv, where, f'Shape "plymesh" ({shown})', *rest)

    def mesh(self, P, idx, N, uv, where, owner, ctm, reverse, material, uvmap, emission,
             two_sided, textured, alpha):
        nv = len(P)
        if idx.size == 0:
            raise SceneError(where, f"{owner}: has no triangles")
        if idx.min() < 0 or idx.max() >= nv:
            bad = int(idx.max() if idx.max() >= nv else idx.min())
            raise SceneError(where, f"{owner}: index {bad} is out of range; P has {nv} vertices")
        for arr, what in ((N, '"normal N"'), (uv, '"point2 uv"')):
            if arr is not None and len(arr) != nv:
                raise SceneError(where, f"{owner}: {what} has {len(arr)} entries; expected one "
                                        f"per vertex ({nv})")
        idx = idx.copy()
        a, atex, amap = alpha
        if (textured or atex >= 0) and uv is None:  # pbrt's default triangle uvs (0,0), (1,0), (1,1)
            P, N = P[idx.reshape(-1)], None if N is None else N[idx.reshape(-1)]
            idx = np.arange(idx.size).reshape(-1, 3)
            uv = np.tile([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], (len(idx), 1))
        ident = (1.0, 1.0, 0.0, 0.0)
        auv = None  # the alpha texture's own uvs, where its mapping is not the material's
        if atex >= 0 and (amap or ident) != (uvmap or ident):
            auv = uv * np.array(amap[:2]) + np.array(amap[2:])
        if uv is not None and uvmap is not None and uvmap != ident:
            uv = uv * np.array(uvmap[:2]) + np.array(uvmap[2:])
        if reverse and N is not None and emission is not None:
            self.warn(where, f"{owner}: ReverseOrientation has no effect on a mesh with normals "
                             "N (pbrt-v4 orients it by N)")
        out = _transform_mesh(RawMesh(P, idx, material, N, uv, emission, two_sided, where, alpha=a,
                                      alpha_texture=atex, alpha_uvs=auv), ctm, reverse)
        if (far := far_vertex_message(out.positions, P, "the current transform")) is not None:
            raise SceneError(where, f"{owner}: {far}")
        return out

    def shape_sphere(self, ps, where, ctm, reverse, material, uvmap, emission, two_sided, textured,
                     alpha):
        r = ps.one("radius", "float", 1.0)
        for n, d in (("zmin", -r), ("zmax", r), ("phimax", 360.0)):
            v = ps.one(n, "float", d)
            if (n == "zmin" and v > -r) or (n == "zmax" and v < r) or (n == "phimax" and v < 360):
                raise SceneError(ps.at(n), f'Shape "sphere": "{n}" {v} is not supported; '
                                           "only full spheres are (leave zmin, zmax and "
                                           "phimax out)")
        if not r > 0:
            raise SceneError(where, f'Shape "sphere": radius {r}; expected a positive radius')
        self.no_texture(textured, "sphere", where)
        if alpha[:2] != (1.0, -1):
            raise SceneError(ps.at("alpha"), 'Shape "sphere": alpha cut-outs are supported on triangle '
                                             "meshes and disks only (not modelled on spheres)")
        s = RawSphere((0.0, 0.0, 0.0), r, material, emission, two_sided, reverse, where)
        return _checked(_transform_sphere(s, ctm, where), where, 'Shape "sphere"', "the current transform")

    def shape_disk(self, ps, where, ctm, reverse, material, uvmap, emission, two_sided, textured,
                   alpha):
        r, h = ps.one("radius", "float", 1.0), ps.one("height", "float", 0.0)
        if ps.one("innerradius", "float", 0.0) != 0:
            raise SceneError(ps.at("innerradius"), 'Shape "disk": "innerradius" must be 0 '
                                                   "(annuli are not supported)")
        if ps.one("phimax", "float", 360.0) < 360:
            raise SceneError(ps.at("phimax"), 'Shape "disk": "phimax" < 360 is not '
                                              "supported; only full disks are")
        if not r > 0:
            raise SceneError(where, f'Shape "disk": radius {r}; expected a positive radius')
        self.no_texture(textured, "disk", where)
        if alpha[1] >= 0:
            raise SceneError(ps.at("alpha"), 'Shape "disk": a textured alpha is supported on triangle '
                                             "meshes only (disks carry no uvs); expected a constant alpha")
        d = RawDisk((0.0, 0.0, h), (0.0, 0.0, -1.0 if reverse else 1.0), r, material, emission,
                    two_sided, where, alpha=alpha[0])
        return _checked(_transform_disk(d, ctm, where), where, 'Shape "disk"', "the current transform")

    def no_texture(self, textured, kind, where):
        if textured:
            raise SceneError(where, f'Shape "{kind}": textured materials are supported on '
                                    "triangle meshes only (spheres and disks carry no uvs)")

    # -- instancing ------------------------------------------------------------------------

    def d_ObjectBegin(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted object name")
        self.need_world("ObjectBegin", where)
        if self.object_def is not None:
            raise SceneError(where, f"ObjectBegin inside ObjectBegin \"{self.object_def[0]}\" "
                                    f"(opened at {self.object_def[1]})")
        if name in self.objects:
            raise SceneError(where, f'ObjectBegin: object "{name}" is already defined')
        self.stack.append(("AttributeBegin", self.state.copy(), where))
        self.objects[name], self.object_def = [], (name, where)

    def d_ObjectEnd(self, lex, tok, where):
        if self.object_def is None:
            raise SceneError(where, "ObjectEnd without a matching ObjectBegin")
        self.pop("AttributeBegin", "ObjectEnd", where)
        self.object_def = None

    def d_ObjectInstance(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted object name")
        self.need_world("ObjectInstance", where)
        if self.object_def is not None:
            raise SceneError(where, "ObjectInstance inside ObjectBegin is not allowed")
        if name not in self.objects:
            raise SceneError(where, f'ObjectInstance: object "{name}" is not defined')
        how = f'the instance\'s transform (ObjectInstance "{clip(name)}" at {where})'
        for s in self.objects[name]:
            if isinstance(s, RawMesh):
                out = _transform_mesh(s, self.state.ctm, False, where)
                if (far := far_vertex_message(out.positions, s.positions, how)) is not None:
                    raise SceneError(s.source, f"instanced shape: {far}")
                self.add(out)
            elif isinstance(s, RawSphere):
                self.add(_checked(_transform_sphere(s, self.state.ctm, where), s.source, "instanced sphere", how))
            else:
                self.add(_checked(_transform_disk(s, self.state.ctm, where), s.source, "instanced disk", how))


def _check_vertices(P, where, what):
    """SceneError naming the vertex unless every coordinate (as in the file) is finite and within
    float32 range, the device's."""
    if (i := first_bad_vertex(P)) >= 0:
        raise SceneError(where, f"{what}, vertex {i} is {P[i].tolist()}; expected finite numbers "
                                "within float32 range (|x| <= 3.4e38)")


# ============================================================================================
# World-space transforms of raw shapes
# ============================================================================================


def _transform_mesh(m: RawMesh, ctm, reverse, where=None) -> RawMesh:
    """Object → world. Re-winds triangles so that cross(p1 - p0, p2 - p0) is pbrt's normal."""
    L = _invertible(ctm, where or m.source, "a triangle mesh")
    with np.errstate(over="ignore", invalid="ignore"):  # overflows are refused by the caller, by name
        P = m.positions @ L.T + ctm[:3, 3]
    N = None
    if m.normals is not None:
        N = m.normals @ np.linalg.inv(L)  # n' = L^{-T} n, as rows
        length = np.linalg.norm(N, axis=1, keepdims=True)
        N = np.divide(N, length, out=np.zeros_like(N), where=length > 0)
    idx = np.array(m.indices, dtype=np.int64)
    p0, p1, p2 = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    if N is not None:
        with np.errstate(over="ignore", invalid="ignore"):
            flip = np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), N[idx].sum(axis=1)) < 0
    else:
        flip = np.full(len(idx), bool(reverse) != bool(np.linalg.det(L) < 0))
    idx[flip] = idx[flip][:, [0, 2, 1]]
    uv = None if m.uvs is None else np.array(m.uvs, dtype=np.float64)
    return RawMesh(P, idx, m.material, N, uv, m.emission, m.two_sided, m.source, alpha=m.alpha,
                   alpha_texture=m.alpha_texture, alpha_uvs=m.alpha_uvs)


def _transform_sphere(s: RawSphere, ctm, where) -> RawSphere:
    scale = _scale_of(ctm[:3, :3], [0, 1, 2], where, 'Shape "sphere"')
    c = ctm[:3, :3] @ np.asarray(s.center) + ctm[:3, 3]
    return RawSphere(tuple(float(v) for v in c), float(s.radius * scale), s.material, s.emission,
                     s.two_sided, s.flip_normal, s.source)


def _invertible(ctm, where, what):
    L = ctm[:3, :3]
    if not np.all(np.isfinite(ctm)):
        raise SceneError(where, f"{what} under a transform whose entries are not finite numbers; expected "
                                "finite transforms")
    if not abs(np.linalg.det(L)) > 1e-300:
        raise SceneError(where, f"{what} under a singular transform (e.g. Scale 0); expected an "
                                "invertible CTM")
    return L


def _checked(shape, where, what, how):
    """A world-space sphere or disk, unless its centre and radius leave the range a render supports."""
    if (bad := shape_range_message(shape.center, shape.radius, how)) is not None:
        raise SceneError(where, f"{what}: {bad}")
    return shape


def _transform_disk(d: RawDisk, ctm, where) -> RawDisk:
    L = _invertible(ctm, where, 'Shape "disk"')
    n0 = np.asarray(d.normal)
    # in-plane axes of the disk: any two orthonormal vectors perpendicular to its normal
    a = np.cross(n0, [1.0, 0.0, 0.0] if abs(n0[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    frame = np.stack([a, np.cross(n0, a)], axis=1)
    scale = _scale_of(L @ frame, [0, 1], where, 'Shape "disk"')
    n = np.linalg.inv(L).T @ n0
    n /= np.linalg.norm(n)
    c = L @ np.asarray(d.center) + ctm[:3, 3]
    return RawDisk(tuple(float(v) for v in c), tuple(float(v) for v in n), float(d.radius * scale),
                   d.material, d.emission, d.two_sided, d.source, alpha=d.alpha)
