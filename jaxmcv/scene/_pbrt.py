"""pbrt-v4 scene files (a subset, docs/design.md §7) → `RawScene`.

`load_pbrt(path, resolution=None)` reads a ``.pbrt`` file and the files it includes. What the subset
holds, and how each part maps to the raw scene:

- Film "rgb" (``xresolution`` × ``yresolution``, default 1280 × 720) and Camera "perspective"
  (``fov``, default 90°, spanning the shorter image axis). The CTM at Camera is world-to-camera;
  `RawCamera.camera_to_world` is its inverse.
- Transforms (Transform, ConcatTransform, Identity, Translate, Scale, Rotate, LookAt,
  CoordinateSystem, CoordSysTransform), AttributeBegin/End, TransformBegin/End, ReverseOrientation,
  Attribute (default parameters), ObjectBegin/End/ObjectInstance (instances carry no area lights,
  as in pbrt-v4). Transform numbers are column-major, as pbrt reads them.
- Shapes trianglemesh, plymesh (triangles and quads), full spheres and full disks, in world space.
- Materials diffuse, conductor, coateddiffuse, dielectric (thindielectric becomes dielectric;
  "interface" surfaces are invisible, so their shapes are dropped); image and constant textures.
- AreaLightSource "diffuse": emission ``L * scale`` on the shapes that follow in the block.

Orientation follows pbrt-v4, and the loader re-winds triangles so that ``cross(p1 - p0, p2 - p0)``
(`RawMesh`'s emitting side) says it: a triangle without normals faces its world-space winding,
reversed when ReverseOrientation is set or the CTM swaps handedness (not both); a triangle with
normals ``N`` faces the side of its normals, and ReverseOrientation has no effect on it (as in
pbrt-v4). A sphere under ReverseOrientation emits inwards (`RawSphere.flip_normal`); a disk's
normal is its object-space +z through the inverse transpose, flipped by ReverseOrientation.

Rendering settings (Integrator, Sampler, PixelFilter, Accelerator, media, ColorSpace, Option) and
non-area lights are parsed and dropped with a warning in `RawScene.warnings`. Anything the loader
would otherwise get wrong raises `SceneError("file:line", what was found and what was expected)`.
Files (Include, Import, PLY meshes, images) resolve against the main file's folder, as in pbrt,
and must lie inside it.

The loader is split by the seams of the format: `_pbrt_lexer` (tokens and typed parameter lists),
`_pbrt_files` (gzip, PLY and image files), `_pbrt_materials` (spectra, textures, materials and
lights) and `_pbrt_shapes` (transforms, shapes and instancing); this module interprets the
directives, keeps the graphics state and the options block, and assembles the `RawScene`.
"""

from __future__ import annotations

import math
import re
import zlib
from pathlib import Path

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._pbrt_files import file_problem, read_bytes
from jaxmcv.scene._pbrt_lexer import Lexer, Params, Tok, number, read_param
from jaxmcv.scene._pbrt_materials import MaterialDirectives
from jaxmcv.scene._pbrt_shapes import ShapeDirectives
from jaxmcv.scene._raw import MAX_PIXELS, RawCamera, RawScene, clip

__all__ = ["load_pbrt"]

_MAX_INCLUDE_DEPTH = 32
_GENERIC_FOLDERS = {"pbrt", "pbrt-v3", "pbrt-v4", "pbrt4", "scene", "scenes"}

# ============================================================================================
# The loader
# ============================================================================================


class _State:
    """pbrt's graphics state: what AttributeBegin/End push and pop."""

    def __init__(self):
        self.ctm = np.eye(4)
        self.reverse = False
        self.material = None  # index into materials, None: pbrt's default diffuse 0.5
        self.area_light = None  # (emission rgb, two_sided, where) or None
        self.attributes = {}  # target -> {name: Param}
        self.moving = False  # ActiveTransform EndTime: transforms do not change the start CTM

    def copy(self):
        s = _State()
        s.ctm, s.reverse, s.material, s.area_light = self.ctm.copy(), self.reverse, self.material, \
            self.area_light
        s.attributes = {k: dict(v) for k, v in self.attributes.items()}
        s.moving = self.moving
        return s


class _Loader(MaterialDirectives, ShapeDirectives):
    """Reads directives into raw shapes, materials and textures; `finish` makes the `RawScene`.

    A directive ``Name`` is the method ``d_Name``, here (the graphics state, includes, the
    options block) or in the mixins (appearance in `_pbrt_materials`, geometry in
    `_pbrt_shapes`)."""

    def __init__(self, path: Path, options: dict):
        self.path, self.base = path, path.parent.resolve()
        self.display_base = str(path.parent)
        self.resolution_override = options.get("resolution")
        self.meshes, self.spheres, self.disks = [], [], []
        self.materials, self.textures, self.warnings = [], [], []
        self.named_materials, self.named_textures, self.named_cs = {}, {}, {}
        self.image_cache, self.ply_cache = {}, {}
        self.state, self.stack = _State(), []
        self.in_world = False
        self.camera = None  # (camera_from_world, fov, where)
        self.film = ((1280, 720), None)
        self.default_material = None
        self.objects, self.object_def = {}, None  # ObjectBegin name -> shapes in world space
        self.lights = []  # RawLight: infinite, distant, point, spot
        self.include_stack = []
        self.directives = 0

    # -- helpers ---------------------------------------------------------------------------

    def warn(self, where, msg):
        self.warnings.append(f"{where}: {msg}")

    def resolve(self, name: str, where: str, what: str) -> tuple[Path, str]:
        """A file named in the scene → (path, display name); inside the scene's folder only."""
        try:
            p = Path(name)
            full = (p if p.is_absolute() else self.base / p).resolve()
        except (OSError, ValueError) as e:  # a NUL byte, a loop of symbolic links, ...
            raise SceneError(where, f'{what} "{clip(name)}" is not a usable file name ({clip(e)})') from None
        if not full.is_relative_to(self.base):
            raise SceneError(where, f'{what} "{clip(name)}" lies outside the scene folder {self.base}; '
                                    "files must be inside the folder of the main scene file")
        shown = name if p.is_absolute() else str(Path(self.display_base) / p)
        return full, shown

    def unused(self, ps: Params, owner=None):
        for p in ps.unused():
            self.warn(p.where, f"{owner or ps.owner}: parameter {p.decl} is not supported and is "
                               "ignored")

    def warn_ignored(self, ps: Params, names, owner, why):
        """Mark each of ``names`` given in ``ps`` used, with a warning that it is ignored."""
        for n in names:
            if ps.has(n):
                ps.ignore(n)
                self.warn(ps.at(n), f'{owner}: "{n}" is ignored; {why}')

    # -- parsing ---------------------------------------------------------------------------

    def parse_file(self, full: Path, display: str, where: str | None):
        if full in self.include_stack:
            raise SceneError(where, f"{display} includes itself (directly or through other "
                                    "files)")
        if len(self.include_stack) >= _MAX_INCLUDE_DEPTH:
            raise SceneError(where, f"Include/Import nests more than {_MAX_INCLUDE_DEPTH} files deep; "
                                    "expected fewer levels")
        try:
            text = read_bytes(full, text=True).decode("utf-8", errors="replace")
        except (OSError, EOFError, ValueError, zlib.error) as e:
            raise SceneError(where or display, f"cannot read scene file {display}: "
                                               f"{clip(getattr(e, 'strerror', None) or e, 300)}") from None
        self.include_stack.append(full)
        lex = Lexer(text, display)
        while (tok := lex.next()) is not None:
            self.directive(lex, tok)
        self.include_stack.pop()

    def string_arg(self, lex, tok, what="a quoted name"):
        t = lex.next()
        if t is None or t.kind != "str":
            raise SceneError(lex.where(tok.line), f"{tok.value} expects {what}; got "
                                                  f"{t.show() if t else 'end of file'}")
        return t.value

    def numbers(self, lex, tok, n):
        t = lex.peek()
        bracket = t is not None and t.kind == "["
        if bracket:
            lex.next()
        vals = []
        while len(vals) < n or bracket:
            t = lex.next()
            if bracket and t is not None and t.kind == "]":
                break
            v = number(t) if t is not None else None
            if v is None:
                raise SceneError(lex.where(tok.line), f"{tok.value} expects {n} numbers; got "
                                                      f"{t.show() if t else 'end of file'}")
            if not math.isfinite(v):  # "nan", "inf", or beyond float64 range (1e400)
                raise SceneError(lex.where(tok.line), f"{tok.value}: {t.show()} is not a finite number; "
                                                      f"expected {n} finite numbers")
            vals.append(v)
        if len(vals) != n:
            raise SceneError(lex.where(tok.line), f"{tok.value} expects {n} numbers; got "
                                                  f"{len(vals)}")
        return vals

    def params(self, lex, owner, target=None):
        plist = []
        while (t := lex.peek()) is not None and t.kind == "str":
            lex.next()
            plist.append(read_param(lex, t))
        defaults = self.state.attributes.get(target, {}) if target else {}
        return Params(owner, plist, defaults)

    def need_world(self, name, where, world=True):
        if world and not self.in_world:
            raise SceneError(where, f"{name} is only allowed after WorldBegin")
        if not world and self.in_world:
            raise SceneError(where, f"{name} is only allowed before WorldBegin")

    def directive(self, lex: Lexer, tok: Tok):
        where = lex.where(tok.line)
        name = tok.value
        if tok.kind != "word" or number(tok) is not None:
            raise SceneError(where, f"expected a directive (Shape, Material, AttributeBegin, ...); "
                                    f"got {tok.show()}")
        handler = getattr(self, "d_" + name, None) if len(name) < 64 else None
        if handler is None or not name[:1].isupper():
            raise SceneError(where, f'unknown directive "{clip(name)}"; expected a pbrt-v4 directive '
                                    "such as Shape, Material, Texture, AttributeBegin")
        self.directives += 1
        handler(lex, tok, where)

    # -- graphics state (transforms: _pbrt_shapes) -----------------------------------------

    def d_AttributeBegin(self, lex, tok, where):
        self.stack.append(("AttributeBegin", self.state.copy(), where))

    def d_AttributeEnd(self, lex, tok, where):
        self.pop("AttributeBegin", "AttributeEnd", where)

    def d_TransformBegin(self, lex, tok, where):
        self.stack.append(("TransformBegin", self.state.ctm.copy(), where))

    def d_TransformEnd(self, lex, tok, where):
        self.pop("TransformBegin", "TransformEnd", where)

    def pop(self, opener, closer, where):
        if not self.stack or self.stack[-1][0] != opener:
            got = f"; the open block is {self.stack[-1][0]} at {self.stack[-1][2]}" if self.stack \
                else ""
            raise SceneError(where, f"{closer} without a matching {opener}{got}")
        _, saved, _ = self.stack.pop()
        if opener == "TransformBegin":
            self.state.ctm = saved
        else:
            self.state = saved

    def d_Attribute(self, lex, tok, where):
        target = self.string_arg(lex, tok, 'a target ("shape", "light", "material", "medium" '
                                           'or "texture")')
        if target not in ("shape", "light", "material", "medium", "texture"):
            raise SceneError(where, f'Attribute: unknown target "{target}"; expected shape, light, '
                                    "material, medium or texture")
        ps = self.params(lex, f'Attribute "{target}"')
        self.state.attributes.setdefault(target, {}).update(ps.own)

    # -- options block ---------------------------------------------------------------------

    def ignored(self, lex, tok, where, why, world=None):
        arg = self.string_arg(lex, tok, "a quoted type")
        self.params(lex, tok.value)
        if world is not None:
            self.need_world(tok.value, where, world)
        self.warn(where, f'{tok.value} "{arg}" is ignored ({why})')

    def d_Integrator(self, lex, tok, where):
        self.ignored(lex, tok, where, "jaxmcv renders direct illumination only", world=False)

    def d_Sampler(self, lex, tok, where):
        self.ignored(lex, tok, where, "jaxmcv chooses its own samples", world=False)

    def d_PixelFilter(self, lex, tok, where):
        self.ignored(lex, tok, where, "jaxmcv box-filters each pixel", world=False)

    def d_Accelerator(self, lex, tok, where):
        self.ignored(lex, tok, where, "jaxmcv builds its own BVH", world=False)

    def d_MakeNamedMedium(self, lex, tok, where):
        self.ignored(lex, tok, where, "participating media are not supported")

    def d_MediumInterface(self, lex, tok, where):
        self.string_arg(lex, tok)
        if (t := lex.peek()) is not None and t.kind == "str":
            lex.next()
        self.warn(where, "MediumInterface is ignored (participating media are not supported)")

    def d_ColorSpace(self, lex, tok, where):
        cs = self.string_arg(lex, tok)
        if cs.lower() != "srgb":
            self.warn(where, f'ColorSpace "{cs}" is ignored; RGB values are read as linear sRGB')

    def d_Option(self, lex, tok, where):
        t = lex.next()
        if t is None or t.kind != "str":
            raise SceneError(where, 'Option expects a declaration such as "bool wavefront" true')
        p = read_param(lex, t)
        self.warn(where, f"Option {p.decl} is ignored")

    def d_Camera(self, lex, tok, where):
        kind = self.string_arg(lex, tok, "a quoted camera type")
        ps = self.params(lex, f'Camera "{kind}"')
        self.need_world("Camera", where, world=False)
        if kind != "perspective":
            raise SceneError(where, f'Camera "{kind}" is not supported; expected "perspective"')
        fov = ps.one("fov", "float", 90.0)
        if not 0.0 < fov < 180.0:
            raise SceneError(ps.at("fov"), f"Camera: fov {fov} is out of range; expected "
                                           "degrees in (0, 180)")
        if ps.one("lensradius", "float", 0.0) > 0:
            raise SceneError(ps.at("lensradius"), "Camera: lensradius > 0 (depth of "
                                                  "field) is not supported; expected 0")
        for n in ("frameaspectratio", "screenwindow"):
            if ps.has(n):
                raise SceneError(ps.at(n), f'Camera: "{n}" is not supported; the image '
                                           "frame follows the Film resolution")
        ps.ignore("focaldistance", "shutteropen", "shutterclose")
        self.unused(ps)
        ctm = self.state.ctm.copy()
        if not np.all(np.isfinite(ctm)):
            raise SceneError(where, "Camera: the current transform has non-finite entries; "
                                    "expected finite numbers in the transforms before Camera")
        if abs(np.linalg.det(ctm)) < 1e-300:
            raise SceneError(where, "Camera: the current transform is singular; expected an "
                                    "invertible world-to-camera transform")
        self.camera = (ctm, fov, where)
        self.named_cs["camera"] = np.linalg.inv(ctm)

    def d_Film(self, lex, tok, where):
        kind = self.string_arg(lex, tok, "a quoted film type")
        ps = self.params(lex, f'Film "{kind}"')
        self.need_world("Film", where, world=False)
        if kind not in ("rgb", "gbuffer", "spectral"):
            raise SceneError(where, f'Film "{kind}" is not supported; expected "rgb"')
        if kind != "rgb":
            self.warn(where, f'Film "{kind}" is read as Film "rgb"')
        res = (ps.one("xresolution", "integer", 1280), ps.one("yresolution", "integer", 720))
        if min(res) < 1:
            raise SceneError(where, f"Film: resolution {res[0]}x{res[1]}; expected positive sizes")
        for n in ("cropwindow", "pixelbounds"):
            if ps.has(n):
                raise SceneError(ps.at(n), f'Film: "{n}" is not supported; jaxmcv renders '
                                           "the whole image")
        self.warn_ignored(ps, ("iso", "whitebalance", "sensor", "exposuretime"), "Film",
                          "the image may be scaled or white-balanced differently from pbrt's")
        ps.ignore("filename", "savefp16", "diagonal", "maxcomponentvalue", "writefp16",
                  "coordinatesystem")
        self.unused(ps)
        self.film = (res, ps.at("xresolution") or ps.at("yresolution") or where)

    def d_WorldBegin(self, lex, tok, where):
        self.need_world("WorldBegin", where, world=False)
        self.in_world = True
        self.state.ctm = np.eye(4)
        self.named_cs["world"] = np.eye(4)

    def d_WorldEnd(self, lex, tok, where):
        pass  # pbrt-v3 syntax; nothing to do

    # -- files -----------------------------------------------------------------------------

    def d_Include(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted file name")
        full, shown = self.resolve(name, where, "Include")
        if (why := file_problem(full)) is not None:
            raise SceneError(where, f"Include: file {clip(shown, 200)} {why}")
        self.parse_file(full, shown, where)

    def d_Import(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted file name")
        full, shown = self.resolve(name, where, "Import")
        self.need_world("Import", where)
        if (why := file_problem(full)) is not None:
            raise SceneError(where, f"Import: file {clip(shown, 200)} {why}")
        saved, depth = self.state.copy(), len(self.stack)
        self.parse_file(full, shown, where)
        if len(self.stack) != depth:
            raise SceneError(where, f"Import: {shown} leaves AttributeBegin/TransformBegin "
                                    "blocks open")
        self.state = saved  # an imported file cannot change the importer's graphics state

    # -- result ----------------------------------------------------------------------------

    def finish(self) -> RawScene:
        if self.object_def is not None:
            raise SceneError(self.object_def[1], f'ObjectBegin "{self.object_def[0]}" is never '
                                                 "closed with ObjectEnd")
        for opener, _, where in self.stack:
            self.warn(where, f"{opener} is never closed")
        if not self.directives:
            raise SceneError(str(self.path), "the file is empty; expected a pbrt-v4 scene")
        res = self.film[0]
        self.warnings = [bound_message(w) for w in self.warnings]
        if self.resolution_override is not None:
            r = self.resolution_override
            ok = (isinstance(r, (tuple, list)) and len(r) == 2
                  and all(isinstance(v, (int, np.integer)) and v > 0 for v in r))
            if not ok:
                raise SceneError(str(self.path), f"resolution={r!r}; expected (width, height), "
                                                 "two positive integers")
            res = (int(r[0]), int(r[1]))
        elif res[0] * res[1] > MAX_PIXELS:  # what --resolution takes (the image is int32-indexed)
            raise SceneError(self.film[1], f"Film: resolution {res[0]}x{res[1]} is {res[0] * res[1]:.4g} pixels; "
                                           f"expected at most 2^28 ({MAX_PIXELS}) pixels, as --resolution takes")
        if self.camera is None:
            self.warnings.append(f"{self.path}: no Camera; using pbrt's default (perspective, fov "
                                 "90, at the origin looking down +z)")
            ctm, fov, cwhere = np.eye(4), 90.0, str(self.path)
        else:
            ctm, fov, cwhere = self.camera
        camera = RawCamera(camera_to_world=np.linalg.inv(ctm), fov=float(fov), resolution=res,
                           source=cwhere)
        folder = self.path.resolve().parent
        name = folder.parent.name if folder.name.lower() in _GENERIC_FOLDERS else folder.name
        return RawScene(meshes=self.meshes, materials=self.materials, camera=camera,
                        spheres=self.spheres, disks=self.disks, textures=self.textures,
                        warnings=self.warnings, name=name, source=str(self.path), lights=self.lights)


# ============================================================================================
# Entry point
# ============================================================================================


def load_pbrt(path, **options) -> RawScene:
    """Load a pbrt-v4 scene file (the subset of docs/design.md §7) into a `RawScene`.

    options: ``resolution=(W, H)`` replaces the Film resolution (the fov still spans the shorter
    axis); there are no others (`load_scene` applies camera overrides).
    Raises `SceneError` ("file:line: ...") for anything outside the subset or an unknown option.
    """
    path = Path(path)
    if unknown := sorted(set(options) - {"resolution"}):
        raise SceneError(str(path), f"unknown option '{clip(unknown[0])}'; a .pbrt file accepts resolution")
    if (why := file_problem(path)) is not None:
        raise SceneError(clip(str(path), 200), f"scene file {why}")
    loader = _Loader(path, options)
    try:
        loader.parse_file(path.resolve(), str(path), None)
        return loader.finish()
    except SceneError as e:  # input quoted in a message is cut short, however it got there
        raise SceneError(_bound_where(e.where), bound_message(e.message)) from None


_LONG_QUOTE = re.compile(r'"([^"\n]{61,})"')
MESSAGE_MAX = 1000  # characters: the most of one message (its quoted input is cut first)


def bound_message(msg: str) -> str:
    """``msg``, if over 400 characters with every quoted run over 60 `clip`ped, and at most
    `MESSAGE_MAX` long (the loader clips what it quotes; this bounds what it missed)."""
    msg = str(msg)
    if len(msg) > 400:
        msg = _LONG_QUOTE.sub(lambda m: f'"{clip(m.group(1))}"', msg)
    return clip(msg, MESSAGE_MAX)


def _bound_where(where: str) -> str:
    if len(where) <= 200:
        return where
    head, sep, line = where.rpartition(":")
    if sep and line.isdigit():
        return f"{clip(head, 160)}:{line}"
    return clip(where, 200)
