"""Image and metadata files: EXR (primary, float32 linear RGB), PNG preview, JSON sidecar.

Every write is atomic: the bytes go to a temporary file in the target's folder, which is then
renamed over the target (os.replace), so an interrupted render never leaves a truncated file.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import RenderError


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path next to `path`; on success rename it over `path`."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise RenderError(f"{path}: cannot write, folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise RenderError(f"{path}: cannot write, folder {folder} is not writable")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or path.suffix, dir=folder)
    except OSError as e:
        raise RenderError(f"{path}: cannot write in {folder}: {e.strerror}") from None
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _as_image(rgb, what: str) -> np.ndarray:
    img = np.asarray(rgb, dtype=np.float32)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[2] != 3:
        raise RenderError(f"{what}: expected an (H, W, 3) or (H, W) image, got shape {img.shape}")
    return np.ascontiguousarray(img)


def write_exr(path, rgb, channels: dict | None = None) -> None:
    """Write linear RGB (H, W, 3) as a float32 EXR (ZIP). `channels`: extra (H, W) float layers."""
    import OpenEXR

    img = _as_image(rgb, str(path))
    layers = {"RGB": img}
    for name, value in (channels or {}).items():
        layers[name] = np.ascontiguousarray(np.asarray(value, dtype=np.float32))
    header = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION}
    with atomic_path(path, ".exr") as tmp:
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


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function on [0, 1]."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def write_png(path, rgb, exposure: float = 0.0) -> None:
    """A tone-mapped preview: scale by 2^exposure, clip to [0, 1], sRGB-encode, 8 bits."""
    from PIL import Image

    img = _as_image(rgb, str(path))
    img = np.nan_to_num(img, nan=0.0, posinf=1.0, neginf=0.0) * (2.0**exposure)
    out = np.round(srgb_encode(img) * 255).astype(np.uint8)
    with atomic_path(path, ".png") as tmp:
        Image.fromarray(out, "RGB").save(tmp, format="PNG")


def write_colormap_png(path, values, vmin: float | None = None, vmax: float | None = None,
                       cmap: str = "viridis") -> tuple[float, float]:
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
    with atomic_path(path, ".png") as tmp:
        Image.fromarray(out, "RGB").save(tmp, format="PNG")
    return lo, hi


def write_json(path, data: dict) -> None:
    with atomic_path(path, ".json") as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
