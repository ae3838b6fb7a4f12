"""pbrt-v4 scene files (a subset, DESIGN §7) → `RawScene`.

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
"""

from __future__ import annotations

import gzip
import math
import re
from pathlib import Path

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._raw import (RawCamera, RawDisk, RawMaterial, RawMesh, RawScene, RawSphere,
                               RawTexture, look_at)

__all__ = ["load_pbrt"]

SHAPES = ("trianglemesh", "plymesh", "sphere", "disk")
MATERIALS = ("diffuse", "conductor", "coateddiffuse", "dielectric", "thindielectric", "interface")
_INTERFACE = -2  # material index of pbrt's invisible "interface" material
_MAX_INCLUDE_DEPTH = 32
_GENERIC_FOLDERS = {"pbrt", "pbrt-v3", "pbrt-v4", "pbrt4", "scene", "scenes"}

# RGB fits of pbrt-v4's named metal spectra (sRGB primaries), the values Tungsten/Mitsuba use.
_METALS = {
    "Cu": ((0.200438, 0.924033, 1.102212), (3.912949, 2.452848, 2.142188)),
    "Au": ((0.143119, 0.374957, 1.442479), (3.983160, 2.385721, 1.603215)),
    "Ag": ((0.155265, 0.116723, 0.138342), (4.828350, 3.122250, 2.146960)),
    "Al": ((1.657460, 0.880369, 0.521229), (9.223869, 6.269523, 4.837001)),
}

# ============================================================================================
# Tokens and parameter lists
# ============================================================================================

_SKIP = re.compile(r"(?:\s+|#[^\n]*)+")
_TOKEN = re.compile(r'"((?:[^"\\\n]|\\.)*)"|(\[)|(\])|([^\s"\[\]#]+)')
_ESCAPES = {"b": "\b", "f": "\f", "n": "\n", "r": "\r", "t": "\t", "\\": "\\", "'": "'", '"': '"'}


class _Tok:
    __slots__ = ("kind", "value", "line")

    def __init__(self, kind, value, line):
        self.kind, self.value, self.line = kind, value, line  # kind: "str" | "word" | "[" | "]"

    def show(self):
        return f'"{self.value}"' if self.kind == "str" else str(self.value)


class _Lexer:
    """Tokens of one file, with line numbers: quoted strings, brackets, bare words and numbers."""

    def __init__(self, text: str, display: str):
        self.text, self.display, self.pos, self.line, self._peeked = text, display, 0, 1, None

    def where(self, line) -> str:
        return f"{self.display}:{line}"

    def next(self) -> _Tok | None:
        if self._peeked is not None:
            tok, self._peeked = self._peeked, None
            return tok
        m = _SKIP.match(self.text, self.pos)
        if m:
            self.line += self.text.count("\n", m.start(), m.end())
            self.pos = m.end()
        if self.pos >= len(self.text):
            return None
        m = _TOKEN.match(self.text, self.pos)
        if m is None:
            raise SceneError(self.where(self.line), "unterminated quoted string")
        self.pos = m.end()
        if m.group(1) is not None:
            s = m.group(1)
            if "\\" in s:
                s = re.sub(r"\\(.)", lambda e: _ESCAPES.get(e.group(1), e.group(1)), s)
            return _Tok("str", s, self.line)
        if m.group(2):
            return _Tok("[", "[", self.line)
        if m.group(3):
            return _Tok("]", "]", self.line)
        return _Tok("word", m.group(4), self.line)

    def peek(self) -> _Tok | None:
        if self._peeked is None:
            self._peeked = self.next()
        return self._peeked

    def fast_numbers(self) -> np.ndarray | None:
        """After a "[": the numbers up to the matching "]" in one go, or None (then tokenise)."""
        if self._peeked is not None:
            return None
        j = self.text.find("]", self.pos)
        chunk = self.text[self.pos:j] if j >= 0 else ""
        if j < 0 or '"' in chunk or "#" in chunk or "[" in chunk:
            return None
        try:
            values = np.array(chunk.split(), dtype=np.float64)
        except ValueError:
            return None
        self.line += chunk.count("\n")
        self.pos = j + 1
        return values


def _number(tok: _Tok) -> float | None:
    try:
        return float(tok.value) if tok.kind == "word" else None
    except ValueError:
        return None


_TYPE_ALIASES = {"point": "point3", "vector": "vector3", "normal3": "normal", "color": "rgb"}
_NUMERIC = {"integer", "float", "point2", "vector2", "point3", "vector3", "normal", "rgb",
            "blackbody"}
_TYPES = _NUMERIC | {"spectrum", "bool", "string", "texture"}


class _Param:
    __slots__ = ("type", "name", "values", "where")

    def __init__(self, type_, name, values, where):
        self.type, self.name, self.values, self.where = type_, name, values, where

    @property
    def decl(self):
        return f'"{self.type} {self.name}"'


def _read_param(lex: _Lexer, decl: _Tok) -> _Param:
    where = lex.where(decl.line)
    parts = decl.value.split()
    if len(parts) != 2:
        raise SceneError(where, f'malformed parameter declaration "{decl.value}"; expected '
                                '"type name", e.g. "float radius"')
    type_, name = _TYPE_ALIASES.get(parts[0], parts[0]), parts[1]
    if type_ not in _TYPES:
        raise SceneError(where, f'parameter "{decl.value}" has unknown type "{parts[0]}"; expected '
                                f"one of {', '.join(sorted(_TYPES))}")
    tok = lex.next()
    if tok is None:
        raise SceneError(where, f'parameter "{decl.value}" has no value')
    if tok.kind == "[":
        fast = lex.fast_numbers()
        if fast is not None:
            items = fast
        else:
            items = []
            while True:
                t = lex.next()
                if t is None:
                    raise SceneError(where, f'parameter "{decl.value}": "[" is never closed')
                if t.kind == "]":
                    break
                if t.kind == "[":
                    raise SceneError(lex.where(t.line), f'parameter "{decl.value}": nested "["')
                items.append(t)
    elif tok.kind in ("str", "word"):
        items = [tok]  # a bare single value: "string filter" "trilinear"
    else:
        raise SceneError(lex.where(tok.line), f'parameter "{decl.value}": unexpected "]"')
    return _Param(type_, name, _convert(type_, decl.value, items, where), where)


def _convert(type_, decl, items, where):
    if isinstance(items, np.ndarray):
        if type_ in ("string", "texture", "bool"):
            raise SceneError(where, f'parameter "{decl}" expects {_kind_of(type_)}; got numbers')
        return items
    if type_ == "bool":
        out = []
        for t in items:
            if t.value not in ("true", "false"):
                raise SceneError(where, f'parameter "{decl}" expects true or false; got {t.show()}')
            out.append(t.value == "true")
        return out
    if type_ in ("string", "texture") or (type_ == "spectrum" and items and items[0].kind == "str"):
        if any(t.kind != "str" for t in items):
            raise SceneError(where, f'parameter "{decl}" expects quoted strings')
        return [t.value for t in items]
    nums = [_number(t) for t in items]
    if any(v is None for v in nums):
        bad = next(t for t, v in zip(items, nums) if v is None)
        raise SceneError(where, f'parameter "{decl}" expects numbers; got {bad.show()}')
    return np.array(nums, dtype=np.float64)


def _kind_of(type_):
    return {"bool": "true or false", "string": "quoted strings", "texture": "a texture name"}.get(
        type_, "numbers")


class _Params:
    """The parameter list of one directive: typed look-ups that mark what was used."""

    def __init__(self, owner: str, params: list[_Param], defaults: dict | None = None):
        self.owner, self.own, self.defaults, self.used = owner, {}, defaults or {}, set()
        for p in params:
            if p.name in self.own:
                raise SceneError(p.where, f'{owner}: parameter "{p.name}" is given twice')
            self.own[p.name] = p

    def find(self, name, types) -> _Param | None:
        p = self.own.get(name) or self.defaults.get(name)
        if p is None:
            return None
        self.used.add(name)
        if p.type not in types:
            want = " or ".join(f'"{t} {name}"' for t in types)
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} has the wrong type; "
                                      f"expected {want}")
        return p

    def has(self, name) -> bool:
        return name in self.own or name in self.defaults

    def at(self, name) -> str | None:
        """file:line of parameter ``name`` (given on the directive or by an Attribute)."""
        p = self.own.get(name) or self.defaults.get(name)
        return p.where if p is not None else None

    def one(self, name, type_, default):
        p = self.find(name, (type_,))
        if p is None:
            return default
        if len(p.values) != 1:
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} takes 1 value; "
                                      f"got {len(p.values)}")
        v = p.values[0]
        if type_ == "integer":
            if v != int(v):
                raise SceneError(p.where, f"{self.owner}: parameter {p.decl} expects an integer; "
                                          f"got {v}")
            return int(v)
        return float(v) if type_ == "float" else v

    def array(self, name, type_, width, *, integer=False) -> np.ndarray | None:
        p = self.find(name, (type_,))
        if p is None:
            return None
        v = np.asarray(p.values, dtype=np.float64)
        if v.size == 0 or v.size % width:
            raise SceneError(p.where, f"{self.owner}: parameter {p.decl} needs a non-empty "
                                      f"multiple of {width} values; got {v.size}")
        if integer:
            if not np.all(v == np.round(v)):
                raise SceneError(p.where, f"{self.owner}: parameter {p.decl} expects integers")
            return v.astype(np.int64).reshape(-1, width) if width > 1 else v.astype(np.int64)
        return v.reshape(-1, width) if width > 1 else v

    def ignore(self, *names):
        self.used.update(n for n in names if n in self.own)

    def unused(self) -> list[_Param]:
        return [p for n, p in self.own.items() if n not in self.used]


# ============================================================================================
# Colour: spectra the subset can turn into RGB
# ============================================================================================


def _cmf(lam):
    """CIE 1931 colour matching functions, the multi-lobe Gaussian fit of Wyman et al. (2013)."""
    def g(mu, s1, s2):
        s = np.where(lam < mu, s1, s2)
        return np.exp(-0.5 * ((lam - mu) / s) ** 2)
    x = 1.056 * g(599.8, 37.9, 31.0) + 0.362 * g(442.0, 16.0, 26.7) - 0.065 * g(501.1, 20.4, 26.2)
    y = 0.821 * g(568.8, 46.9, 40.5) + 0.286 * g(530.9, 16.3, 31.1)
    z = 1.217 * g(437.0, 11.8, 36.0) + 0.681 * g(459.0, 26.0, 13.8)
    return x, y, z


_XYZ_TO_SRGB = np.array([[3.2404542, -1.5371385, -0.4985314],
                         [-0.9692660, 1.8760108, 0.0415560],
                         [0.0556434, -0.2040259, 1.0572252]])


def _emission_rgb(lam, s):
    """Linear sRGB of an emission spectrum normalised to luminance 1, as pbrt-v4 scales area
    lights (``scale /= SpectrumToPhotometric(L)``), so that ``scale`` sets the luminance."""
    xyz = np.array([np.trapezoid(c * s, lam) for c in _cmf(lam)])
    if not xyz[1] > 0:
        return None
    return tuple(float(v) for v in np.maximum(_XYZ_TO_SRGB @ (xyz / xyz[1]), 0.0))


def _blackbody_rgb(T):
    lam = np.linspace(360.0, 830.0, 471)
    return _emission_rgb(lam, 1.0 / (lam ** 5 * np.expm1(1.4387769e7 / (lam * T))))


# ============================================================================================
# PLY
# ============================================================================================

def _read_bytes(path: Path) -> bytes:
    """A file's bytes, gunzipped when it ends in .gz (pbrt-v4 reads .pbrt.gz and .ply.gz)."""
    data = path.read_bytes()
    return gzip.decompress(data) if path.suffix == ".gz" else data


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _read_ply(path: Path, where: str, warn):
    """A PLY file → positions (V, 3), normals or None, uvs or None, triangles (F, 3)."""
    def bad(msg):
        return SceneError(where, f"malformed PLY file {path}: {msg}")

    try:
        data = _read_bytes(path)
    except (OSError, EOFError) as e:
        raise bad(str(e)) from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise bad('expected a "ply" header ending in "end_header"')
    body = end + len(b"end_header")
    body += 2 if data[body:body + 2] == b"\r\n" else 1
    fmt, elements = None, []
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) >= 2:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3 and w[2].isdigit():
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _PLY_TYPES:
            elements[-1][2].append((w[2], _PLY_TYPES[w[1]], None))
        elif (w[0] == "property" and elements and len(w) == 5 and w[1] == "list"
              and w[2] in _PLY_TYPES and w[3] in _PLY_TYPES):
            elements[-1][2].append((w[4], _PLY_TYPES[w[3]], _PLY_TYPES[w[2]]))
        else:
            raise bad(f'unexpected header line "{line}"')
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise bad(f'format "{fmt}"; expected ascii, binary_little_endian or binary_big_endian')
    read = _ply_ascii_element if fmt == "ascii" else _ply_binary_element
    endian = ">" if fmt == "binary_big_endian" else "<"
    source = data[body:].decode("ascii", "replace").split() if fmt == "ascii" else data
    offset = 0 if fmt == "ascii" else body
    found = {}
    for name, count, props in elements:
        try:
            found[name], offset = read(source, offset, count, props, endian)
        except (ValueError, IndexError) as e:
            raise bad(f'element "{name}" is truncated or unreadable ({e})') from None
    vertex, face = found.get("vertex"), found.get("face")
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise bad('needs an element "vertex" with properties x, y, z')
    P = np.stack([vertex[k] for k in "xyz"], axis=1).astype(np.float64)
    N = (np.stack([vertex[k] for k in ("nx", "ny", "nz")], 1).astype(np.float64)
         if all(k in vertex for k in ("nx", "ny", "nz")) else None)
    uv = None
    for a, b in (("u", "v"), ("s", "t"), ("texture_u", "texture_v"), ("texture_s", "texture_t")):
        if a in vertex and b in vertex:
            uv = np.stack([vertex[a], vertex[b]], axis=1).astype(np.float64)
            break
    lists = face and (face.get("vertex_indices") or face.get("vertex_index"))
    if not isinstance(lists, tuple):
        raise bad('needs an element "face" with a list property vertex_indices')
    counts, flat = lists
    starts = np.cumsum(counts) - counts
    flat = flat.astype(np.int64)
    tri, quad = starts[counts == 3], starts[counts == 4]
    F = np.concatenate([flat[tri[:, None] + np.arange(3)],
                        flat[quad[:, None] + np.array([0, 1, 2])],
                        flat[quad[:, None] + np.array([0, 2, 3])]]).reshape(-1, 3)
    if np.any((counts != 3) & (counts != 4)):
        warn(where, f"{path.name}: {int(np.sum((counts != 3) & (counts != 4)))} faces that are "
                    "neither triangles nor quads are dropped (as pbrt-v4 does)")
    if F.size and (F.min() < 0 or F.max() >= len(P)):
        raise bad(f"a face refers to vertex {int(F.max() if F.max() >= len(P) else F.min())}; "
                  f"the file has {len(P)} vertices")
    return P, N, uv, F


def _ply_binary_element(data, off, count, props, endian):
    dts = [np.dtype(endian + t) for _, t, _ in props]
    lists = [i for i, p in enumerate(props) if p[2] is not None]
    if not lists:
        dt = np.dtype([(n, d) for (n, _, _), d in zip(props, dts)])
        arr = np.frombuffer(data, dt, count, off)
        return {n: arr[n] for n, _, _ in props}, off + count * dt.itemsize
    if len(lists) > 1:
        raise ValueError("more than one list property per element is not supported")
    k = lists[0]
    name, _, ctype = props[k]
    cdt, idt = np.dtype(endian + ctype), dts[k]
    sizes = [d.itemsize for d in dts]
    pre, post, cs, isz = sum(sizes[:k]), sum(sizes[k + 1:]), cdt.itemsize, idt.itemsize
    buf = np.frombuffer(data, np.uint8)

    def gather(at, dt):
        return buf[at[:, None] + np.arange(dt.itemsize)].reshape(-1).view(dt)

    c0 = int(gather(np.array([off + pre]), cdt)[0]) if count else 0
    row = pre + cs + c0 * isz + post
    if c0 > 0 and off + count * row <= len(data):  # same-size rows: one strided read
        fields = [(n, d, sum(sizes[:i]) if i < k else pre + cs + c0 * isz + sum(sizes[k + 1:i]))
                  for i, ((n, _, _), d) in enumerate(zip(props, dts)) if i != k]
        dt = np.dtype({"names": ["#count", "#items"] + [f[0] for f in fields],
                       "formats": [cdt, (idt, (c0,))] + [f[1] for f in fields],
                       "offsets": [pre, pre + cs] + [f[2] for f in fields], "itemsize": row})
        arr = np.frombuffer(data, dt, count, off)
        if np.all(arr["#count"] == c0):
            out = {f[0]: arr[f[0]] for f in fields}
            out[name] = (np.full(count, c0, np.int64), arr["#items"].reshape(-1))
            return out, off + count * row
    starts, counts, pos = np.empty(count, np.int64), np.empty(count, np.int64), off
    order = "big" if endian == ">" else "little"
    for i in range(count):  # mixed sizes (triangles and quads): walk the counts, then gather
        c = int.from_bytes(data[pos + pre:pos + pre + cs], order, signed=cdt.kind == "i")
        if c < 0 or pos + pre + cs + c * isz + post > len(data):
            raise ValueError(f"row {i} runs past the end of the file")
        starts[i], counts[i] = pos, c
        pos += pre + cs + c * isz + post
    first = np.cumsum(counts) - counts
    item_at = np.repeat(starts + pre + cs, counts) + isz * (
        np.arange(int(counts.sum())) - np.repeat(first, counts))
    out = {name: (counts, gather(item_at, idt))}
    for i, ((n, _, _), d) in enumerate(zip(props, dts)):
        if i != k:
            rel = sum(sizes[:i]) if i < k else pre + cs + counts * isz + sum(sizes[k + 1:i])
            at = starts + rel
            out[n] = gather(at, d)
    return out, pos


def _ply_ascii_element(tokens, off, count, props, endian):
    if all(p[2] is None for p in props):
        vals = np.array(tokens[off:off + count * len(props)], dtype=np.float64)
        if vals.size != count * len(props):
            raise ValueError("too few values")
        vals = vals.reshape(count, len(props))
        return {n: vals[:, i] for i, (n, _, _) in enumerate(props)}, off + vals.size
    cols = {n: [] for n, _, _ in props}
    for _ in range(count):
        for n, _, lst in props:
            if lst is None:
                cols[n].append(float(tokens[off]))
                off += 1
            else:
                c = int(tokens[off])
                cols[n].append([float(v) for v in tokens[off + 1:off + 1 + c]])
                if len(cols[n][-1]) != c:
                    raise ValueError("too few values")
                off += 1 + c
    out = {}
    for n, _, lst in props:
        if lst is None:
            out[n] = np.array(cols[n])
        else:
            counts = np.array([len(r) for r in cols[n]], dtype=np.int64)
            flat = np.array([v for r in cols[n] for v in r], dtype=np.float64)
            if not np.all(flat == np.round(flat)):
                raise ValueError(f"list {n} holds non-integers")
            out[n] = (counts, flat.astype(np.int64))
    return out, off
# ============================================================================================
# Images
# ============================================================================================


def _to_linear(v, encoding, where):
    """8- or 16-bit code values in [0, 1] → linear, by pbrt-v4's encoding names."""
    enc = encoding.lower()
    if enc == "srgb":
        return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    if enc == "linear":
        return v
    m = re.fullmatch(r"gamma\s+([0-9.eE+-]+)", enc)
    if m:
        return v ** float(m.group(1))
    raise SceneError(where, f'unknown image encoding "{encoding}"; expected sRGB, linear or '
                            '"gamma <value>"')


def _read_image(path: Path, encoding: str, where: str) -> np.ndarray:
    """An image file → linear float32 RGB (H, W, 3), row 0 at the top."""
    ext = path.suffix.lower()
    if ext == ".exr":
        try:
            import OpenEXR
            with OpenEXR.File(str(path)) as f:
                ch = f.channels()
                key = next((k for k in ("RGB", "RGBA", "Y") if k in ch), None)
                if key is None:
                    raise ValueError(f"no RGB or Y channels (has {', '.join(ch)})")
                img = np.asarray(ch[key].pixels, dtype=np.float32)
        except Exception as e:  # noqa: BLE001 - any reader failure is a scene error
            raise SceneError(where, f"cannot read image {path}: {e}") from None
    elif ext == ".pfm":
        img = _read_pfm(path, where)
    else:
        try:
            from PIL import Image
            with Image.open(path) as im:
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L", "I"):
                    arr = np.asarray(im, dtype=np.float64) / 65535.0
                    img = _to_linear(np.clip(arr, 0, 1), encoding, where)
                elif im.mode == "F":
                    img = np.asarray(im, dtype=np.float64)
                else:
                    im = im.convert("L" if im.mode in ("L", "LA", "1") else "RGB")
                    lut = _to_linear(np.arange(256) / 255.0, encoding, where)
                    img = lut[np.asarray(im, dtype=np.uint8)]
        except SceneError:
            raise
        except Exception as e:  # noqa: BLE001
            raise SceneError(where, f"cannot read image {path}: {e}") from None
    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img[:, :, :3])


def _read_pfm(path: Path, where: str) -> np.ndarray:
    data = path.read_bytes()
    head = data.split(maxsplit=4) if data[:2] in (b"PF", b"Pf") else []
    try:
        channels = 3 if head[0] == b"PF" else 1
        w, h, scale = int(head[1]), int(head[2]), float(head[3])
        start = len(data) - w * h * channels * 4
        img = np.frombuffer(data, "<f4" if scale < 0 else ">f4", w * h * channels, start)
    except (IndexError, ValueError) as e:
        raise SceneError(where, f"malformed PFM image {path}: {e}") from None
    return img.reshape(h, w, channels)[::-1]  # PFM rows run bottom to top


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
        self.attributes = {}  # target -> {name: _Param}
        self.moving = False  # ActiveTransform EndTime: transforms do not change the start CTM

    def copy(self):
        s = _State()
        s.ctm, s.reverse, s.material, s.area_light = self.ctm.copy(), self.reverse, self.material, \
            self.area_light
        s.attributes = {k: dict(v) for k, v in self.attributes.items()}
        s.moving = self.moving
        return s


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


class _Loader:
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
        self.include_stack = []

    # -- helpers ---------------------------------------------------------------------------

    def warn(self, where, msg):
        self.warnings.append(f"{where}: {msg}")

    def resolve(self, name: str, where: str, what: str) -> tuple[Path, str]:
        """A file named in the scene → (path, display name); inside the scene's folder only."""
        p = Path(name)
        full = (p if p.is_absolute() else self.base / p).resolve()
        if not full.is_relative_to(self.base):
            raise SceneError(where, f'{what} "{name}" lies outside the scene folder {self.base}; '
                                    "files must be inside the folder of the main scene file")
        shown = name if p.is_absolute() else str(Path(self.display_base) / p)
        return full, shown

    def unused(self, ps: _Params, owner=None):
        for p in ps.unused():
            self.warn(p.where, f"{owner or ps.owner}: parameter {p.decl} is not supported and is "
                               "ignored")

    # -- parsing ---------------------------------------------------------------------------

    def parse_file(self, full: Path, display: str, where: str | None):
        if len(self.include_stack) >= _MAX_INCLUDE_DEPTH or full in self.include_stack:
            raise SceneError(where, f"{display} includes itself (directly or through other "
                                    "files)")
        try:
            text = _read_bytes(full).decode("utf-8", errors="replace")
        except (OSError, EOFError) as e:
            raise SceneError(where or display, f"cannot read scene file {display}: "
                                               f"{getattr(e, 'strerror', None) or e}") from None
        self.include_stack.append(full)
        lex = _Lexer(text, display)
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
            v = _number(t) if t is not None else None
            if v is None:
                raise SceneError(lex.where(tok.line), f"{tok.value} expects {n} numbers; got "
                                                      f"{t.show() if t else 'end of file'}")
            vals.append(v)
        if len(vals) != n:
            raise SceneError(lex.where(tok.line), f"{tok.value} expects {n} numbers; got "
                                                  f"{len(vals)}")
        return vals

    def params(self, lex, owner, target=None):
        plist = []
        while (t := lex.peek()) is not None and t.kind == "str":
            lex.next()
            plist.append(_read_param(lex, t))
        defaults = self.state.attributes.get(target, {}) if target else {}
        return _Params(owner, plist, defaults)

    def need_world(self, name, where, world=True):
        if world and not self.in_world:
            raise SceneError(where, f"{name} is only allowed after WorldBegin")
        if not world and self.in_world:
            raise SceneError(where, f"{name} is only allowed before WorldBegin")

    def apply(self, m):
        if not self.state.moving:
            self.state.ctm = self.state.ctm @ m

    def directive(self, lex: _Lexer, tok: _Tok):
        where = lex.where(tok.line)
        name = tok.value
        if tok.kind != "word" or _number(tok) is not None:
            raise SceneError(where, f"expected a directive (Shape, Material, AttributeBegin, ...); "
                                    f"got {tok.show()}")
        handler = getattr(self, "d_" + name, None)
        if handler is None or not name[:1].isupper():
            raise SceneError(where, f'unknown directive "{name}"; expected a pbrt-v4 directive '
                                    "such as Shape, Material, Texture, AttributeBegin")
        handler(lex, tok, where)

    # -- transforms ------------------------------------------------------------------------

    def d_Identity(self, lex, tok, where):
        if not self.state.moving:
            self.state.ctm = np.eye(4)

    def d_Translate(self, lex, tok, where):
        m = np.eye(4)
        m[:3, 3] = self.numbers(lex, tok, 3)
        self.apply(m)

    def d_Scale(self, lex, tok, where):
        self.apply(np.diag(self.numbers(lex, tok, 3) + [1.0]))

    def d_Rotate(self, lex, tok, where):
        a, x, y, z = self.numbers(lex, tok, 4)
        if not math.hypot(x, y, z) > 0:
            raise SceneError(where, "Rotate: the axis is zero; expected angle x y z with a "
                                    "non-zero axis")
        self.apply(_rotate(a, (x, y, z)))

    def d_LookAt(self, lex, tok, where):
        v = self.numbers(lex, tok, 9)
        try:
            world_from_camera = look_at(v[0:3], v[3:6], v[6:9])
        except ValueError as e:
            raise SceneError(where, f"LookAt: {e}") from None
        self.apply(np.linalg.inv(world_from_camera))

    def d_Transform(self, lex, tok, where):
        m = np.array(self.numbers(lex, tok, 16)).reshape(4, 4).T  # column-major in the file
        if not self.state.moving:
            self.state.ctm = m

    def d_ConcatTransform(self, lex, tok, where):
        self.apply(np.array(self.numbers(lex, tok, 16)).reshape(4, 4).T)

    def d_CoordinateSystem(self, lex, tok, where):
        self.named_cs[self.string_arg(lex, tok)] = self.state.ctm.copy()

    def d_CoordSysTransform(self, lex, tok, where):
        n = self.string_arg(lex, tok)
        if n not in self.named_cs:
            raise SceneError(where, f'CoordSysTransform: unknown coordinate system "{n}"; '
                                    f"expected one of {', '.join(sorted(self.named_cs)) or 'none'}")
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
        p = _read_param(lex, t)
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
        if abs(np.linalg.det(ctm)) < 1e-300 or not np.all(np.isfinite(ctm)):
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
        for n in ("iso", "whitebalance", "sensor", "exposuretime"):
            if ps.has(n):
                ps.ignore(n)
                self.warn(ps.at(n), f'Film: "{n}" is ignored; the image may be scaled or '
                                    "white-balanced differently from pbrt's")
        ps.ignore("filename", "savefp16", "diagonal", "maxcomponentvalue", "writefp16",
                  "coordinatesystem")
        self.unused(ps)
        self.film = (res, where)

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
        if not full.is_file():
            raise SceneError(where, f"Include: file {shown} not found")
        self.parse_file(full, shown, where)

    def d_Import(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted file name")
        full, shown = self.resolve(name, where, "Import")
        self.need_world("Import", where)
        if not full.is_file():
            raise SceneError(where, f"Import: file {shown} not found")
        saved, depth = self.state.copy(), len(self.stack)
        self.parse_file(full, shown, where)
        if len(self.stack) != depth:
            raise SceneError(where, f"Import: {shown} leaves AttributeBegin/TransformBegin "
                                    "blocks open")
        self.state = saved  # an imported file cannot change the importer's graphics state

    # -- lights ----------------------------------------------------------------------------

    def d_LightSource(self, lex, tok, where):
        kind = self.string_arg(lex, tok, "a quoted light type")
        self.params(lex, f'LightSource "{kind}"', "light")
        self.need_world("LightSource", where)
        self.warn(where, f'LightSource "{kind}" is not supported and is dropped (jaxmcv renders '
                         "area lights only)")

    def d_AreaLightSource(self, lex, tok, where):
        kind = self.string_arg(lex, tok, "a quoted area light type")
        ps = self.params(lex, f'AreaLightSource "{kind}"', "light")
        self.need_world("AreaLightSource", where)
        if kind != "diffuse":
            raise SceneError(where, f'AreaLightSource "{kind}" is not supported; expected '
                                    '"diffuse"')
        L = self.spectrum(ps, "L", (1.0, 1.0, 1.0), "illuminant")
        scale = ps.one("scale", "float", 1.0)
        two_sided = bool(ps.one("twosided", "bool", False))
        for n in ("filename", "power", "alpha"):
            if ps.has(n) and not (n == "alpha" and ps.one("alpha", "float", 1.0) == 1.0):
                raise SceneError(ps.at(n), f'AreaLightSource: "{n}" is not supported; '
                                           'expected "L" and "scale"')
        self.unused(ps)
        if not (math.isfinite(scale) and scale >= 0):
            raise SceneError(ps.at("scale"), f"AreaLightSource: scale {scale}; expected a "
                                             "non-negative number")
        self.state.area_light = (tuple(float(c) * scale for c in L), two_sided, where)

    def spectrum(self, ps: _Params, name, default, kind):
        """An RGB from an "rgb", "blackbody" or "spectrum" parameter; "texture" gives its name."""
        types = ("rgb", "spectrum", "blackbody") + (("texture",) if kind == "albedo" else ())
        p = ps.find(name, types)
        if p is None:
            return default
        owner = f"{ps.owner}: parameter {p.decl}"
        if p.type == "texture":
            if len(p.values) != 1:
                raise SceneError(p.where, f"{owner} takes 1 texture name")
            return ("texture", p.values[0], p.where)
        if p.type == "rgb":
            if len(p.values) != 3:
                raise SceneError(p.where, f"{owner} takes 3 values; got {len(p.values)}")
            rgb = tuple(float(v) for v in p.values)
        elif p.type == "blackbody":
            if kind != "illuminant" or len(p.values) != 1 or not p.values[0] > 0:
                raise SceneError(p.where, f"{owner}: expected one temperature in kelvin, for an "
                                          "emission")
            rgb = _blackbody_rgb(float(p.values[0]))
        elif isinstance(p.values, list):  # a named spectrum (or a file)
            rgb = self.named_spectrum(p, owner, kind)
        else:
            v = np.asarray(p.values)
            if v.size < 4 or v.size % 2 or np.any(np.diff(v[0::2]) <= 0):
                raise SceneError(p.where, f"{owner}: expected (wavelength nm, value) pairs with "
                                          "increasing wavelengths")
            if kind == "illuminant":  # pbrt-v4 normalises spectral emission to luminance 1
                lam = np.linspace(360.0, 830.0, 471)
                rgb = _emission_rgb(lam, np.interp(lam, v[0::2], v[1::2], left=0, right=0))
                if rgb is None:
                    raise SceneError(p.where, f"{owner}: the spectrum has no visible energy")
            elif np.all(v[1::2] == v[1]):
                rgb = (float(v[1]),) * 3
            else:
                raise SceneError(p.where, f"{owner}: spectral curves are supported for emission "
                                          "only; expected rgb values")
        lo = 1e-12 if kind in ("ior", "glass") else 0.0
        if not all(math.isfinite(c) and c >= lo for c in rgb) or (
                kind == "albedo" and max(rgb) > 1):
            want = "in [0, 1]" if kind == "albedo" else "positive" if lo > 0 else \
                "non-negative"
            raise SceneError(p.where, f"{owner} = {tuple(round(c, 6) for c in rgb)}; expected "
                                      f"values {want}")
        return rgb

    def named_spectrum(self, p, owner, kind):
        if len(p.values) != 1:
            raise SceneError(p.where, f"{owner} takes 1 name")
        n = p.values[0]
        m = re.fullmatch(r"metal-(\w+)-(eta|k)", n)
        if m and m.group(1) in _METALS and kind == "ior":
            self.warn(p.where, f'{owner} "{n}" is approximated by its RGB fit')
            return _METALS[m.group(1)][0 if m.group(2) == "eta" else 1]
        if n == "stdillum-D65" and kind == "illuminant":
            return (1.0, 1.0, 1.0)
        if n == "stdillum-A" and kind == "illuminant":
            return _blackbody_rgb(2856.0)
        if n.startswith("glass-") and kind == "glass":
            self.warn(p.where, f'{owner} "{n}" is read as eta 1.5 (dielectrics add no direct '
                               "light)")
            return (1.5, 1.5, 1.5)
        known = ", ".join(f"metal-{k}-eta/k" for k in _METALS) if kind == "ior" else \
            "stdillum-D65, stdillum-A" if kind == "illuminant" else "none"
        raise SceneError(p.where, f'{owner}: named spectrum or spectrum file "{n}" is not '
                                  f"supported; expected rgb values (named spectra known here: "
                                  f"{known})")

    # -- textures and materials ------------------------------------------------------------

    def d_Texture(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted texture name")
        ttype = self.string_arg(lex, tok, 'a quoted texture type ("spectrum" or "float")')
        tclass = self.string_arg(lex, tok, 'a quoted texture class ("imagemap", "constant")')
        owner = f'Texture "{name}" "{ttype}" "{tclass}"'
        ps = self.params(lex, owner, "texture")
        self.need_world("Texture", where)
        if ttype not in ("spectrum", "float", "color"):
            raise SceneError(where, f'{owner}: type "{ttype}" is unknown; expected "spectrum" or '
                                    '"float"')
        spectral = ttype != "float"
        if name in self.named_textures:
            self.warn(where, f'{owner} redefines texture "{name}"')
        if tclass == "constant":
            value = self.spectrum(ps, "value", (1.0,) * 3, "texture") if spectral else \
                ps.one("value", "float", 1.0)
            self.unused(ps)
            self.named_textures[name] = ("constant", spectral, value, where)
            return
        if tclass != "imagemap":
            raise SceneError(where, f'{owner}: class "{tclass}" is not supported; expected '
                                    "imagemap or constant")
        fname = ps.one("filename", "string", None)
        if not fname:
            raise SceneError(where, f'{owner}: needs "string filename"')
        mapping = ps.one("mapping", "string", "uv")
        if mapping != "uv":
            raise SceneError(ps.at("mapping"), f'{owner}: mapping "{mapping}" is not '
                                               'supported; expected "uv"')
        uvmap = tuple(ps.one(n, "float", d) for n, d in
                      (("uscale", 1.0), ("vscale", 1.0), ("udelta", 0.0), ("vdelta", 0.0)))
        wrap = ps.one("wrap", "string", "repeat")
        if wrap != "repeat":
            self.warn(ps.at("wrap"), f'{owner}: wrap "{wrap}" is ignored (textures repeat)')
        scale, invert = ps.one("scale", "float", 1.0), bool(ps.one("invert", "bool", False))
        full, shown = self.resolve(fname, ps.at("filename"), "texture file")
        if not full.is_file():
            for ext in (".jpg", ".png", ".jpeg"):
                alt = full.with_suffix(ext)
                if alt != full and alt.is_file():
                    self.warn(ps.at("filename"), f"{owner}: {shown} not found; using "
                                                 f"{Path(shown).with_suffix(ext)} instead")
                    full, shown = alt, str(Path(shown).with_suffix(ext))
                    break
            else:
                raise SceneError(ps.at("filename"), f"{owner}: image file {shown} not "
                                                    "found")
        # pbrt-v4 decodes 8-bit files as sRGB; "encoding" applies to PNG files only.
        png = full.suffix.lower() == ".png"
        encoding = ps.one("encoding", "string", "sRGB") if png else "sRGB"
        ps.ignore("filter", "maxanisotropy", "encoding")
        self.unused(ps)
        if not spectral:  # float image textures (roughness maps, ...) cannot be used: no pixels
            self.named_textures[name] = ("image", False, None, where)
            return
        key = (full, encoding, scale, invert)
        if key not in self.image_cache:
            img = _read_image(full, encoding, ps.at("filename")) * np.float32(scale)
            if invert:
                img = np.maximum(1.0 - img, 0.0).astype(np.float32)
            self.textures.append(RawTexture(image=img, source=str(full)))
            self.image_cache[key] = len(self.textures) - 1
        self.named_textures[name] = ("image", True, (self.image_cache[key], uvmap), where)

    def texture_ref(self, ref, spectral):
        _, tname, where = ref
        t = self.named_textures.get(tname)
        if t is None:
            raise SceneError(where, f'texture "{tname}" is not defined; define it with Texture '
                                    "before use")
        if t[1] != spectral:
            raise SceneError(where, f'texture "{tname}" is a {"spectrum" if t[1] else "float"} '
                                    f'texture; expected a {"spectrum" if spectral else "float"} '
                                    "texture")
        return t

    def float_param(self, ps: _Params, name, default):
        """A float parameter that may also name a constant float texture."""
        p = ps.find(name, ("float", "texture"))
        if p is None:
            return default
        if p.type == "float":
            return ps.one(name, "float", default)
        kind, _, value, _ = self.texture_ref(("texture", p.values[0], p.where), spectral=False)
        if kind != "constant":
            raise SceneError(p.where, f'{ps.owner}: a textured "{name}" is not supported; '
                                      "expected a float or a constant texture")
        return value

    def roughness(self, ps: _Params):
        r = self.float_param(ps, "roughness", 0.0)
        u, v = self.float_param(ps, "uroughness", r), self.float_param(ps, "vroughness", r)
        if not (u >= 0 and v >= 0):
            raise SceneError(ps.at("uroughness") or ps.at("roughness"),
                             f"{ps.owner}: roughness ({u}, {v}); expected non-negative values")
        if ps.one("remaproughness", "bool", True):  # TrowbridgeReitz RoughnessToAlpha: sqrt
            u, v = math.sqrt(u), math.sqrt(v)
        return (float(u), float(v))

    def reflectance(self, ps: _Params):
        """(rgb, texture index, uv mapping) of a material's "reflectance"."""
        r = self.spectrum(ps, "reflectance", (0.5, 0.5, 0.5), "albedo")
        if r[0] != "texture":
            return r, -1, None
        kind, _, value, _ = self.texture_ref(r, spectral=True)
        if kind == "constant":
            if not all(0 <= c <= 1 for c in value):
                raise SceneError(r[2], f"{ps.owner}: reflectance texture value {value}; "
                                       "expected values in [0, 1]")
            return tuple(value), -1, None
        index, uvmap = value
        return (0.5, 0.5, 0.5), index, uvmap

    def make_material(self, mtype, ps: _Params, where, name=""):
        """A material directive → (index into materials or _INTERFACE, uv mapping or None)."""
        for n in ("displacement", "normalmap"):
            if ps.has(n):
                raise SceneError(ps.at(n), f'{ps.owner}: "{n}" is not supported')
        uvmap, mat = None, None
        if mtype == "interface":
            self.unused(ps)
            return _INTERFACE, None
        if mtype == "diffuse":
            rgb, tex, uvmap = self.reflectance(ps)
            mat = RawMaterial("diffuse", name, reflectance=rgb, reflectance_texture=tex)
        elif mtype == "conductor":
            alpha = self.roughness(ps)
            if ps.has("reflectance"):  # pbrt-v4's artist mode: eta = 1, k from the reflectance
                r = self.spectrum(ps, "reflectance", None, "albedo")
                if r[0] == "texture":
                    raise SceneError(r[2], f"{ps.owner}: a textured reflectance is not supported "
                                           "on conductors")
                r = np.minimum(np.asarray(r), 0.9999)
                eta, k = (1.0, 1.0, 1.0), tuple(float(c) for c in 2 * np.sqrt(r) / np.sqrt(1 - r))
                ps.ignore("eta", "k")
            else:
                eta = self.spectrum(ps, "eta", None, "ior")
                k = self.spectrum(ps, "k", None, "ior")
                if eta is None or k is None:
                    self.warn(where, f"{ps.owner}: eta/k default to pbrt's copper (metal-Cu), "
                                     "approximated by its RGB fit")
                eta, k = eta or _METALS["Cu"][0], k or _METALS["Cu"][1]
            mat = RawMaterial("conductor", name, alpha=alpha, eta=eta, k=k)
        elif mtype == "coateddiffuse":
            rgb, tex, uvmap = self.reflectance(ps)
            alpha = self.roughness(ps)
            eta = self.eta(ps, "coateddiffuse")
            for n in ("thickness", "albedo", "g", "maxdepth", "nsamples"):
                if ps.has(n):
                    ps.ignore(n)
                    self.warn(ps.at(n), f'{ps.owner}: "{n}" is ignored; jaxmcv\'s coated '
                                        "diffuse model has a thin, clear coat")
            mat = RawMaterial("coateddiffuse", name, reflectance=rgb, reflectance_texture=tex,
                              alpha=alpha, eta=(eta,) * 3)
        elif mtype in ("dielectric", "thindielectric"):
            eta = self.eta(ps, "glass")
            ps.ignore("roughness", "uroughness", "vroughness", "remaproughness")
            if mtype == "thindielectric":
                self.warn(where, f"{ps.owner}: read as a dielectric (it adds no direct light "
                                 "either way)")
            mat = RawMaterial("dielectric", name, eta=(eta,) * 3)
        else:
            raise SceneError(where, f'material type "{mtype}" is not supported; expected one of '
                                    f"{', '.join(MATERIALS)}")
        self.unused(ps)
        mat.source = where
        self.materials.append(mat)
        return len(self.materials) - 1, uvmap

    def eta(self, ps: _Params, kind):
        p = ps.find("eta", ("float", "spectrum"))
        if p is None:
            return 1.5
        if p.type == "float":
            e = ps.one("eta", "float", 1.5)
        else:
            e = self.spectrum(ps, "eta", (1.5,) * 3, "glass" if kind == "glass" else "ior")[0]
        if not e > 0:
            raise SceneError(p.where, f"{ps.owner}: eta {e}; expected a positive number")
        return float(e)

    def d_Material(self, lex, tok, where):
        mtype = self.string_arg(lex, tok, "a quoted material type")
        ps = self.params(lex, f'Material "{mtype}"', "material")
        self.need_world("Material", where)
        self.state.material = self.make_material(mtype, ps, where) if mtype else (_INTERFACE, None)

    def d_MakeNamedMaterial(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted material name")
        ps = self.params(lex, f'MakeNamedMaterial "{name}"', "material")
        self.need_world("MakeNamedMaterial", where)
        if name in self.named_materials:
            raise SceneError(where, f'MakeNamedMaterial: "{name}" is already defined at '
                                    f"{self.named_materials[name][2]}")
        mtype = ps.one("type", "string", None)
        if mtype is None:
            raise SceneError(where, f'MakeNamedMaterial "{name}": needs "string type" (one of '
                                    f"{', '.join(MATERIALS)})")
        index, uvmap = self.make_material(mtype, ps, where, name)
        self.named_materials[name] = (index, uvmap, where)

    def d_NamedMaterial(self, lex, tok, where):
        name = self.string_arg(lex, tok, "a quoted material name")
        self.need_world("NamedMaterial", where)
        if name not in self.named_materials:
            raise SceneError(where, f'NamedMaterial: "{name}" is not defined; expected one of '
                                    f"{', '.join(sorted(self.named_materials)) or 'none'}")
        self.state.material = self.named_materials[name][:2]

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
        alpha = self.float_param(ps, "alpha", 1.0)
        if alpha != 1.0:
            raise SceneError(ps.at("alpha"), f'Shape "{kind}": alpha cut-outs are not '
                                             "supported; expected alpha 1")
        emission, two_sided = None, False
        if st.area_light is not None:
            emission, two_sided, _ = st.area_light
            if self.object_def is not None:
                self.warn(where, f'Shape "{kind}": area lights inside ObjectBegin are dropped '
                                 "(as in pbrt-v4)")
                emission, two_sided = None, False
        textured = material >= 0 and self.materials[material].reflectance_texture >= 0
        shape = getattr(self, "shape_" + kind)(ps, where, st.ctm, st.reverse, material, uvmap,
                                               emission, two_sided, textured)
        self.unused(ps)
        if material == _INTERFACE:
            self.warn(where, f'Shape "{kind}" has the "interface" material and is dropped (it is '
                             "invisible)")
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
        if ps.has("S"):
            ps.ignore("S")
            self.warn(ps.at("S"), 'Shape "trianglemesh": tangents "S" are ignored')
        ps.ignore("faceIndices")
        return self.mesh(P, idx, N, uv, where, f'Shape "trianglemesh"', *rest)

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
        if not full.is_file():
            raise SceneError(fwhere, f'Shape "plymesh": file {shown} not found')
        if full not in self.ply_cache:
            self.ply_cache[full] = _read_ply(full, fwhere, self.warn)
        P, N, uv, F = self.ply_cache[full]
        return self.mesh(P, F, N, uv, where, f'Shape "plymesh" ({shown})', *rest)

    def mesh(self, P, idx, N, uv, where, owner, ctm, reverse, material, uvmap, emission,
             two_sided, textured):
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
        if textured and uv is None:  # pbrt's default triangle uvs (0,0), (1,0), (1,1)
            P, N = P[idx.reshape(-1)], None if N is None else N[idx.reshape(-1)]
            idx = np.arange(idx.size).reshape(-1, 3)
            uv = np.tile([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]], (len(idx), 1))
        if uv is not None and uvmap is not None and uvmap != (1.0, 1.0, 0.0, 0.0):
            uv = uv * np.array(uvmap[:2]) + np.array(uvmap[2:])
        if reverse and N is not None and emission is not None:
            self.warn(where, f"{owner}: ReverseOrientation has no effect on a mesh with normals "
                             "N (pbrt-v4 orients it by N)")
        return _transform_mesh(RawMesh(P, idx, material, N, uv, emission, two_sided, where),
                               ctm, reverse)

    def shape_sphere(self, ps, where, ctm, reverse, material, uvmap, emission, two_sided, textured):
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
        s = RawSphere((0.0, 0.0, 0.0), r, material, emission, two_sided, reverse, where)
        return _transform_sphere(s, ctm, where)

    def shape_disk(self, ps, where, ctm, reverse, material, uvmap, emission, two_sided, textured):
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
        d = RawDisk((0.0, 0.0, h), (0.0, 0.0, -1.0 if reverse else 1.0), r, material, emission,
                    two_sided, where)
        return _transform_disk(d, ctm, where)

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
        for s in self.objects[name]:
            if isinstance(s, RawMesh):
                self.add(_transform_mesh(s, self.state.ctm, False, where))
            elif isinstance(s, RawSphere):
                self.add(_transform_sphere(s, self.state.ctm, where))
            else:
                self.add(_transform_disk(s, self.state.ctm, where))

    # -- result ----------------------------------------------------------------------------

    def finish(self) -> RawScene:
        if self.object_def is not None:
            raise SceneError(self.object_def[1], f'ObjectBegin "{self.object_def[0]}" is never '
                                                 "closed with ObjectEnd")
        for opener, _, where in self.stack:
            self.warn(where, f"{opener} is never closed")
        res = self.film[0]
        if self.resolution_override is not None:
            r = self.resolution_override
            ok = (isinstance(r, (tuple, list)) and len(r) == 2
                  and all(isinstance(v, (int, np.integer)) and v > 0 for v in r))
            if not ok:
                raise SceneError(str(self.path), f"resolution={r!r}; expected (width, height), "
                                                 "two positive integers")
            res = (int(r[0]), int(r[1]))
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
                        warnings=self.warnings, name=name, source=str(self.path))


# ============================================================================================
# World-space transforms of raw shapes
# ============================================================================================


def _transform_mesh(m: RawMesh, ctm, reverse, where=None) -> RawMesh:
    """Object → world. Re-winds triangles so that cross(p1 - p0, p2 - p0) is pbrt's normal."""
    L = _invertible(ctm, where or m.source, "a triangle mesh")
    P = m.positions @ L.T + ctm[:3, 3]
    N = None
    if m.normals is not None:
        N = m.normals @ np.linalg.inv(L)  # n' = L^{-T} n, as rows
        length = np.linalg.norm(N, axis=1, keepdims=True)
        N = np.divide(N, length, out=np.zeros_like(N), where=length > 0)
    idx = np.array(m.indices, dtype=np.int64)
    p0, p1, p2 = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    if N is not None:
        flip = np.einsum("ij,ij->i", np.cross(p1 - p0, p2 - p0), N[idx].sum(axis=1)) < 0
    else:
        flip = np.full(len(idx), bool(reverse) != bool(np.linalg.det(L) < 0))
    idx[flip] = idx[flip][:, [0, 2, 1]]
    uv = None if m.uvs is None else np.array(m.uvs, dtype=np.float64)
    return RawMesh(P, idx, m.material, N, uv, m.emission, m.two_sided, m.source)


def _transform_sphere(s: RawSphere, ctm, where) -> RawSphere:
    scale = _scale_of(ctm[:3, :3], [0, 1, 2], where, 'Shape "sphere"')
    c = ctm[:3, :3] @ np.asarray(s.center) + ctm[:3, 3]
    return RawSphere(tuple(float(v) for v in c), float(s.radius * scale), s.material, s.emission,
                     s.two_sided, s.flip_normal, s.source)


def _invertible(ctm, where, what):
    L = ctm[:3, :3]
    if not (np.all(np.isfinite(ctm)) and abs(np.linalg.det(L)) > 1e-300):
        raise SceneError(where, f"{what} under a singular transform (e.g. Scale 0); expected an "
                                "invertible CTM")
    return L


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
                   d.material, d.emission, d.two_sided, d.source)


# ============================================================================================
# Entry point
# ============================================================================================


def load_pbrt(path, **options) -> RawScene:
    """Load a pbrt-v4 scene file (the subset of DESIGN §7) into a `RawScene`.

    options: ``resolution=(W, H)`` replaces the Film resolution (the fov still spans the shorter
    axis). Other options are ignored here (the caller applies camera overrides).
    Raises `SceneError` ("file:line: ...") for anything outside the subset.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(str(path), "scene file not found")
    loader = _Loader(path, options)
    loader.parse_file(path.resolve(), str(path), None)
    return loader.finish()
