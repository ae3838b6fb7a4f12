"""Image and metadata files: EXR (primary, float32 linear RGB), PNG preview, JSON sidecar.

Every write is atomic: the bytes go to a temporary file in the target's folder, which is then
renamed over the target (os.replace), so an interrupted render never leaves a truncated file.
A render's files are written as a set (`OutputSet`): the sidecar JSON is removed first, the images
are renamed into place, and the JSON, naming each image's SHA-256, is renamed last; so a JSON that
exists describes the images beside it (`check_outputs` verifies this). Files get the mode the umask
allows (0666 & ~umask), as `open` would give them.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import RenderError

TMP_TAG = ".jaxmcv-tmp."  # in every temporary name, so that stale ones can be found and removed


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _folder(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def temp_path(path, suffix: str = "") -> str:
    """Create an empty temporary file beside `path` (mode 0666 & ~umask) and return its name.

    Raises RenderError naming `path` when its folder is missing or cannot take a file."""
    path = Path(path)
    folder = _folder(path)
    if not folder.is_dir():
        raise RenderError(f"{path}: cannot write, folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise RenderError(f"{path}: cannot write, folder {folder} is not writable")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}{TMP_TAG}", suffix=suffix or path.suffix, dir=folder)
    except OSError as e:
        long = e.errno == errno.ENAMETOOLONG and len(path.name.encode()) < 256
        raise RenderError(f"{path}: cannot write in {folder}: {e.strerror}"
                          + (f" (each file is written through a temporary beside it, .{path.name}{TMP_TAG}XXXXXXXX"
                             f"{suffix or path.suffix}, which is longer: shorten the name)" if long else "")) from None
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    return tmp


def output_folder(out, name: str, writer: str) -> Path:
    """The folder `out`, created if missing, checked to take a file (results.json): a RenderError
    starting with `name` (e.g. "--out DIR") if it is a file or cannot be made; `writer` says what
    writes into it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RenderError(f"{name}: exists and is not a folder; expected the folder {writer} writes into")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RenderError(f"{name}: cannot create the output folder: {e.strerror}") from None
    check_writable(out / "results.json")
    return out


def check_writable(path) -> None:
    """Raise RenderError naming `path` unless a file can be created beside it (tried and removed)."""
    os.unlink(temp_path(path))


def remove_stale_temps(path) -> list[Path]:
    """Remove the temporary files a killed writer of `path` left behind (`.NAME.jaxmcv-tmp.*`)."""
    path = Path(path)
    stale = sorted(_folder(path).glob(f".{path.name}{TMP_TAG}*"))
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return stale


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path next to `path`; on success rename it over `path`."""
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _target(path, suffix: str, atomic: bool):
    """Where a writer puts its bytes: a temporary renamed over `path`, or `path` itself (a file an
    `OutputSet` staged)."""
    return atomic_path(path, suffix) if atomic else contextlib.nullcontext(str(path))


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class OutputSet:
    """A render's files, written so that its JSON sidecar always describes the images beside it.

    Usage::

        with OutputSet(json_path) as out:
            write_exr(out.stage(exr_path), rgb, atomic=False)   # each writer gets a temporary name
            write_png(out.stage(png_path), rgb, atomic=False)
            out.commit(metadata)                      # the set lands; the JSON comes last

    `commit` removes the old JSON, renames each staged file over its target, and then writes the
    JSON with `"files": {path relative to the JSON's folder: sha256}`. A kill at any moment leaves either no JSON (the set is
    incomplete) or a JSON whose hashes match the files. Temporary files of an exception are removed;
    those of an earlier killed writer are removed when the set is opened.
    """

    def __init__(self, sidecar):
        self.sidecar = Path(sidecar)
        self._staged: list[tuple[str, Path]] = []

    def __enter__(self):
        remove_stale_temps(self.sidecar)
        return self

    def stage(self, path) -> str:
        path = Path(path)
        remove_stale_temps(path)
        tmp = temp_path(path)
        self._staged.append((tmp, path))
        return tmp

    def commit(self, data: dict) -> None:
        here = _folder(self.sidecar)
        files = {os.path.relpath(path, here): sha256(tmp) for tmp, path in self._staged}
        with contextlib.suppress(FileNotFoundError):
            self.sidecar.unlink()
        for tmp, path in self._staged:
            os.replace(tmp, path)
        self._staged = []
        write_json(self.sidecar, {**data, "files": files})

    def __exit__(self, *exc):
        for tmp, _ in self._staged:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        self._staged = []
        return False


def check_outputs(sidecar) -> dict:
    """Read a render's JSON sidecar and check that each file it names matches its SHA-256.

    Returns the metadata; raises RenderError naming the file that is missing or differs."""
    sidecar = Path(sidecar)
    try:
        data = json.loads(sidecar.read_text())
    except FileNotFoundError:
        raise RenderError(f"{sidecar}: no such sidecar (the render's files were never completed)") from None
    except (OSError, ValueError) as e:
        raise RenderError(f"{sidecar}: not a readable JSON sidecar ({e})") from None
    files = data.get("files")
    if not isinstance(files, dict):
        raise RenderError(f"{sidecar}: names no files (expected a 'files' entry of SHA-256 hashes)")
    for name, digest in files.items():
        p = _folder(sidecar) / name
        if not p.is_file():
            raise RenderError(f"{p}: missing; {sidecar} describes it")
        if sha256(p) != digest:
            raise RenderError(f"{p}: does not match {sidecar} (its SHA-256 differs: written by another render)")
    return data


def _as_image(rgb, what: str) -> np.ndarray:
    img = np.asarray(rgb, dtype=np.float32)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[2] != 3:
        raise RenderError(f"{what}: expected an (H, W, 3) or (H, W) image, got shape {img.shape}")
    return np.ascontiguousarray(img)


def write_exr(path, rgb, channels: dict | None = None, *, atomic: bool = True) -> None:
    """Write linear RGB (H, W, 3) as a float32 EXR (ZIP). `channels`: extra float layers, (H, W) or (H, W, 3) (e.g. the RGB variance)."""
    import OpenEXR

    img = _as_image(rgb, str(path))
    layers = {"RGB": img}
    for name, value in (channels or {}).items():
        layers[name] = np.ascontiguousarray(np.asarray(value, dtype=np.float32))
    header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION}
    with _target(path, ".exr", atomic) as tmp:
        with OpenEXR.File(header, layers) as f:
            f.write(tmp)


def read_exr(path) -> np.ndarray:
    """Read the RGB layer of an EXR as float32 (H, W, 3)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise RenderError(f"{path}: no such EXR file")
    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            return np.asarray(ch["RGB"].pixels, dtype=np.float32)
        if all(c in ch for c in "RGB"):
            return np.stack([np.asarray(ch[c].pixels, np.float32) for c in "RGB"], axis=-1)
        raise RenderError(f"{path}: expected R, G, B channels, found {sorted(ch)}")


def read_exr_layers(path) -> dict[str, np.ndarray]:
    """Every layer of an EXR as float32 arrays: "RGB" (H, W, 3) and each extra layer, (H, W) or (H, W, 3):
    e.g. a render's "variance" (RGB) and "stats.*" (one channel) layers."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise RenderError(f"{path}: no such EXR file")
    with OpenEXR.File(str(path)) as f:
        return {name: np.asarray(c.pixels, np.float32) for name, c in f.channels().items()}


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function on [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def write_png(path, rgb, exposure: float = 0.0, *, atomic: bool = True) -> None:
    """A tone-mapped preview: scale by 2^exposure, clip to [0, 1], sRGB-encode, 8 bits."""
    from PIL import Image

    img = _as_image(rgb, str(path))
    img = np.nan_to_num(img, nan=0.0, posinf=1.0, neginf=0.0) * (2.0**exposure)
    out = np.round(srgb_encode(img) * 255).astype(np.uint8)
    with _target(path, ".png", atomic) as tmp:
        Image.fromarray(out, "RGB").save(tmp, format="PNG")


def write_colormap_png(path, values, vmin: float | None = None, vmax: float | None = None,
                       cmap: str = "viridis", *, atomic: bool = True) -> tuple[float, float]:
    """A false-colour PNG of a scalar map (H, W), e.g. the CVs per pixel (paper Fig. 5).

    Values are mapped linearly from [vmin, vmax] (default: the map's finite range) through the
    matplotlib colour map `cmap`; non-finite values are black. Returns the (vmin, vmax) used.
    """
    from matplotlib import colormaps
    from PIL import Image

    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise RenderError(f"{path}: expected an (H, W) map, got shape {v.shape}")
    finite = np.isfinite(v)
    lo = float(np.min(v[finite])) if vmin is None and finite.any() else float(vmin or 0.0)
    hi = float(np.max(v[finite])) if vmax is None and finite.any() else float(vmax if vmax is not None else 1.0)
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(v)
    rgb = colormaps[cmap](np.where(finite, t, 0.0))[..., :3]
    rgb[~finite] = 0.0
    out = np.round(rgb * 255).astype(np.uint8)
    with _target(path, ".png", atomic) as tmp:
        Image.fromarray(out, "RGB").save(tmp, format="PNG")
    return lo, hi


def write_json(path, data: dict) -> None:
    with atomic_path(path, ".json") as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
