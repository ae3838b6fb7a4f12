"""Files a pbrt-v4 scene names (for `_pbrt`): gzip, PLY meshes and texture images.

`read_bytes` gunzips ``.gz`` files as pbrt-v4 does; `read_ply` reads ASCII and binary PLY
(triangles and quads); `read_image` decodes EXR, PFM and what Pillow reads into linear RGB; and
`substitute_image` finds the ``.jpg``/``.png`` copy that scene archives often ship in place of a
missing ``.tga`` or ``.exr`` texture.
"""

from __future__ import annotations

import gzip
import re
import zlib
from pathlib import Path

import numpy as np

from jaxmcv.errors import SceneError
from jaxmcv.scene._raw import clip
from jaxmcv.scene._trimesh import srgb_to_linear

# ============================================================================================
# PLY
# ============================================================================================


# The most bytes a gzipped file (.pbrt.gz, .ply.gz) may decompress to: a few KB of gzip can
# expand to gigabytes (a "zip bomb"), so decompression stops here. Files that are not gzipped have
# no such limit.
MAX_GUNZIPPED = 2**30
_CHUNK = 1 << 20


def read_bytes(path: Path, *, text: bool = False, magic: bytes | None = None) -> bytes:
    """A file's bytes, gunzipped when it ends in .gz (pbrt-v4 reads .pbrt.gz and .ply.gz).

    Decompression runs in chunks and stops with a ValueError as soon as the data cannot be what is
    asked for: a NUL byte in a ``text`` file (a pbrt file is text), a start other than ``magic``,
    or more than `MAX_GUNZIPPED` bytes. Raises OSError, EOFError or zlib.error on unreadable files.
    """
    def check(data: bytes, start: int):
        if text and (i := data.find(b"\0")) >= 0:
            raise ValueError(f"binary data (a NUL byte at offset {start + i}); expected a pbrt-v4 text file")
        if magic is not None and start == 0 and not data.startswith(magic):
            raise ValueError(f"it does not start with {magic.decode()!r}")

    if path.suffix != ".gz":
        data = path.read_bytes()
        check(data, 0)
        return data
    out = bytearray()
    with gzip.open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            check(chunk, len(out))
            out += chunk
            if len(out) > MAX_GUNZIPPED:
                raise ValueError(f"it decompresses to more than {MAX_GUNZIPPED} bytes ({MAX_GUNZIPPED / 2**30:g} "
                                 "GiB), the most a gzipped file may hold here; expected a smaller file (or "
                                 "gunzip it: a file that is not gzipped has no such limit)")
    return bytes(out)


def file_problem(path: Path) -> str | None:
    """Why ``path`` cannot be read as a file: "not found", "is not a regular file ..." or the
    system's reason (a name too long, ...); None when it is a regular file."""
    try:
        if path.is_file():
            return None
        if path.exists():
            return "is not a regular file (a folder, FIFO or device); expected a file"
    except (OSError, ValueError) as e:
        return f"cannot be read ({clip(getattr(e, 'strerror', None) or e)})"
    return "not found"


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def read_ply(path: Path, where: str, warn):
    """A PLY file → positions (V, 3), normals or None, uvs or None, triangles (F, 3)."""
    def bad(msg):
        return SceneError(where, f"malformed PLY file {path}: {msg}")

    try:
        data = read_bytes(path, magic=b"ply")
    except (OSError, EOFError, ValueError, zlib.error) as e:
        raise bad(getattr(e, "strerror", None) or str(e)) from None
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
            if len(w[2]) > 18:  # no file holds that many rows (and int() refuses 4300 digits)
                raise bad(f'element "{clip(w[1])}" declares {clip(w[2])} rows, more than any file can hold')
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) == 3 and w[1] in _PLY_TYPES:
            elements[-1][2].append((w[2], _PLY_TYPES[w[1]], None))
        elif (w[0] == "property" and elements and len(w) == 5 and w[1] == "list"
              and w[2] in _PLY_TYPES and w[3] in _PLY_TYPES):
            elements[-1][2].append((w[4], _PLY_TYPES[w[3]], _PLY_TYPES[w[2]]))
        else:
            raise bad(f'unexpected header line "{clip(line)}"')
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise bad(f'format "{clip(fmt)}"; expected ascii, binary_little_endian or binary_big_endian')
    read = _ply_ascii_element if fmt == "ascii" else _ply_binary_element
    endian = ">" if fmt == "binary_big_endian" else "<"
    source = data[body:].decode("ascii", "replace").split() if fmt == "ascii" else data
    offset = 0 if fmt == "ascii" else body
    found = {}
    unit = "values" if fmt == "ascii" else "bytes"
    total = len(source) - offset  # values or bytes after the header
    for name, count, props in elements:
        # every row holds at least one value (ASCII) or its scalars and list counts (binary)
        least = len(props) if fmt == "ascii" else sum(np.dtype(t if c is None else c).itemsize
                                                      for _, t, c in props)
        left = len(source) - offset
        if least and count * least > left:
            if count > total:  # not a truncation: no file of this size could hold that count
                raise bad(f'element "{clip(name)}" declares {count} rows, more than the file can hold ({total} '
                          f"{unit} after the header: room for at most {total // least} rows)")
            if all(c is None for _, _, c in props):
                raise bad(f'the file is truncated: element "{clip(name)}" has {left // least} of its '
                          f"{count} rows")
        try:
            found[name], offset = read(source, offset, count, props, endian)
        except _Truncated as e:
            raise bad(f'the file is truncated: element "{clip(name)}" has {e.rows} of its {count} rows') from None
        except (ValueError, IndexError) as e:
            raise bad(f'element "{clip(name)}" is unreadable ({clip(e, 200)})') from None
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


class _Truncated(ValueError):
    """A PLY element ends after ``rows`` complete rows."""

    def __init__(self, rows: int):
        super().__init__(f"{rows} rows")
        self.rows = rows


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

    def rel(i, c):  # offset of property i in a row whose list holds c items
        return sum(sizes[:i]) if i < k else pre + cs + c * isz + sum(sizes[k + 1:i])

    c0 = int(gather(np.array([off + pre]), cdt)[0]) if count else 0
    row = pre + cs + c0 * isz + post
    if c0 > 0 and off + count * row <= len(data):  # same-size rows: one strided read
        fields = [(n, d, rel(i, c0)) for i, ((n, _, _), d) in enumerate(zip(props, dts)) if i != k]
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
        if c < 0:
            raise ValueError(f"row {i} has a list of {c} items")
        if pos + pre + cs + c * isz + post > len(data):
            raise _Truncated(i)
        starts[i], counts[i] = pos, c
        pos += pre + cs + c * isz + post
    first = np.cumsum(counts) - counts
    item_at = np.repeat(starts + pre + cs, counts) + isz * (
        np.arange(int(counts.sum())) - np.repeat(first, counts))
    out = {name: (counts, gather(item_at, idt))}
    for i, ((n, _, _), d) in enumerate(zip(props, dts)):
        if i != k:
            out[n] = gather(starts + rel(i, counts), d)
    return out, pos


def _ply_ascii_element(tokens, off, count, props, endian):
    if all(p[2] is None for p in props):
        vals = np.array(tokens[off:off + count * len(props)], dtype=np.float64)
        if vals.size != count * len(props):
            raise ValueError("too few values")
        vals = vals.reshape(count, len(props))
        return {n: vals[:, i] for i, (n, _, _) in enumerate(props)}, off + vals.size
    cols = {n: [] for n, _, _ in props}
    for row in range(count):
        if off >= len(tokens):
            raise _Truncated(row)
        for n, _, lst in props:
            if off >= len(tokens):
                raise _Truncated(row)
            if lst is None:
                cols[n].append(float(tokens[off]))
                off += 1
            else:
                c = int(tokens[off])
                if c < 0:
                    raise ValueError(f"row {row} has a list of {c} items")
                cols[n].append([float(v) for v in tokens[off + 1:off + 1 + c]])
                if len(cols[n][-1]) != c:
                    raise _Truncated(row)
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
        return srgb_to_linear(v)
    if enc == "linear":
        return v
    m = re.fullmatch(r"gamma\s+([0-9.eE+-]+)", enc)
    if m:
        return v ** float(m.group(1))
    raise SceneError(where, f'unknown image encoding "{encoding}"; expected sRGB, linear or '
                            '"gamma <value>"')


def read_image(path: Path, encoding: str, where: str) -> np.ndarray:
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


def substitute_image(full: Path, shown: str) -> tuple[Path, str] | None:
    """A missing image's stand-in: the first of its .jpg, .png or .jpeg siblings that exists, as
    (path, display name), or None."""
    for ext in (".jpg", ".png", ".jpeg"):
        alt = full.with_suffix(ext)
        if alt != full and alt.is_file():
            return alt, str(Path(shown).with_suffix(ext))
    return None
