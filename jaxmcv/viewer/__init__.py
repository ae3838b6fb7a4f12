"""The offline HTML viewer of `jaxmcv compare`: one self-contained index.html.

`build_html` fills the template (template.html, viewer.css, viewer.js, this package's data) with
the images and returns the page. Everything is inline: the CSS, the JavaScript, the images and the
plots, so the page works opened from file:// with no network and no other file (the PNGs written
beside it are for other tools; the page does not read them).

Images are embedded as linear float16 (little-endian, base64) with a power-of-two scale per image
(`encode_image`), so that the exposure slider scales linear radiance before the sRGB encoding, as
`jaxmcv.io.write_png` does; false-colour maps (relative error, CVs per pixel) as float16 scalars
with their colour table (256 sRGB entries of the matplotlib colour map) and range, coloured in the
page the way `jaxmcv.io.write_colormap_png` colours the PNGs. A map with ``"log10": true`` holds
log10 of its quantity (the log-scaled relative squared error, ``logerr``): coloured the same way,
its legend and the value under the cursor show 10^value.

Outliers: a panel may list its worst pixels (``"outliers": {"pixels": [{"x", "y", "error",
"share"}, ...] largest first, "count": k, "worst_share"}``, the first k being the worst 0.1%,
`jaxmcv.metrics.worst_pixels`). The page lists them under the panel's image with their
coordinates and share of the relMSE (click one: the view centres on it, zoomed in, and the
panel shows its log-error map), and marks them with squares on the log-error map (solid: the
worst 0.1%; dashed: the others listed).

The page: one panel per image (the reference first), zoom (mouse wheel, about the cursor) and pan
(drag) shared by all panels, double-click to reset, an exposure slider (EV), per panel and global
toggles between the image and its maps, pixelated rendering when zoomed in, the pixel values under
the cursor. URL options: ``?selftest=1`` (below), ``?mirror=1`` (every panel shows the reference:
for a screenshot check that the panels show the same region), ``?mode=relerr``, ``?mode=logerr`` or
``?mode=cvs`` (the maps shown first, where a panel has them), ``#view=ZOOM,CX,CY`` (the initial view: zoom over
the fitted size, centre in image pixels).

Self-test (``?selftest=1``): once loaded, the page dispatches a wheel event on the first panel's
viewport and a drag on the last one (the listeners a user's input reaches), toggles every map and
the exposure, clicks the worst pixel listed under the last panel that lists any and checks that
the view centres on it, its square on the log-error map sits on it, it is the largest value of
that map and every listed pixel has its square, and writes into ``<pre id="selftest">`` either
``selftest: ok, N images loaded, M maps drawn, transforms in sync (...), P outliers marked`` or
``selftest: FAIL: reasons`` (including any script error); its
``data-view`` attribute holds the final view and each viewport's rectangle (CSS pixels) as JSON.
"""

from __future__ import annotations

import base64
import html
import json
import re
from importlib import resources

import numpy as np

_TEMPLATE_FILES = ("template.html", "viewer.css", "viewer.js")


def _read(name: str) -> str:
    return resources.files(__name__).joinpath(name).read_text(encoding="utf-8")


def encode_image(values) -> dict:
    """An (H, W, C) or (H, W) float array as {"w", "h", "c", "scale_log2", "data"}: data is base64
    of float16 little-endian values / 2^scale_log2, the scale chosen so the largest finite
    magnitude is below 2^15 (float16's range ends at 65504); non-finite values stay non-finite."""
    v = np.asarray(values, np.float64)
    if v.ndim == 2:
        v = v[..., None]
    if v.ndim != 3:
        raise ValueError(f"expected an (H, W) or (H, W, C) array, got shape {v.shape}")
    finite = np.abs(v[np.isfinite(v)])
    top = float(finite.max()) if finite.size else 0.0
    scale = int(np.floor(np.log2(top))) - 14 if top > 0 else 0
    half = (v / 2.0**scale).astype("<f2")
    return {"h": int(v.shape[0]), "w": int(v.shape[1]), "c": int(v.shape[2]), "scale_log2": scale,
            "data": base64.b64encode(half.tobytes()).decode("ascii")}


def colour_table(cmap: str) -> list[int]:
    """The 256 entries of a matplotlib colour map as flat 8-bit sRGB [r0, g0, b0, r1, ...]."""
    from matplotlib import colormaps

    rgb = colormaps[cmap](np.arange(256))[:, :3]
    return [int(x) for x in np.round(rgb * 255).astype(np.uint8).ravel()]


def _finite(x):
    """A float for JSON: None where not finite."""
    return float(x) if x is not None and np.isfinite(x) else None


def _png_uri(data: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(data).decode("ascii")


def build_html(*, title: str, panels: list[dict], plots=(), table: str = "", notes: str = "") -> str:
    """The page for `panels` [{"label", "info", "image": (H, W, 3) linear, "maps": {name: {"values":
    (H, W), "cmap", "vmin", "vmax", "title", optionally "log10"}}, optionally "outliers" (module
    doc)}], the first being the reference; all panels the same size. plots: [(title, PNG bytes)];
    table, notes: preformatted text shown below the panels."""
    if not panels:
        raise ValueError("build_html: no panels")
    shapes = {np.asarray(p["image"]).shape[:2] for p in panels}
    if len(shapes) != 1:
        raise ValueError(f"build_html: the panels' images differ in size: {sorted(shapes)}")
    luts, out = {}, []
    for p in panels:
        maps = {}
        for name, m in p.get("maps", {}).items():
            luts.setdefault(m["cmap"], colour_table(m["cmap"]))
            maps[name] = {"data": encode_image(m["values"]), "cmap": m["cmap"], "vmin": float(m["vmin"]),
                          "vmax": float(m["vmax"]), "title": m.get("title", name), "log10": bool(m.get("log10"))}
        panel = {"label": str(p["label"]), "info": str(p.get("info", "")), "image": encode_image(p["image"]),
                 "maps": maps}
        if p.get("outliers"):
            o = p["outliers"]
            panel["outliers"] = {"count": int(o["count"]), "worst_share": _finite(o.get("worst_share")),
                                 "pixels": [{"x": int(q["x"]), "y": int(q["y"]), "error": _finite(q["error"]),
                                             "share": _finite(q["share"])} for q in o["pixels"]]}
        out.append(panel)
    H, W = shapes.pop()
    data = {"title": title, "width": W, "height": H, "panels": out, "luts": luts,
            "plots": [{"title": t, "src": _png_uri(b)} for t, b in plots], "table": table, "notes": notes}
    # "<" escaped everywhere (valid JSON), so no label can end the script element early
    blob = json.dumps(data, separators=(",", ":")).replace("<", "\\u003c")
    parts = {"TITLE": html.escape(title), "CSS": _read("viewer.css"), "JS": _read("viewer.js"), "DATA": blob}
    return re.sub(r"\{\{(TITLE|CSS|JS|DATA)\}\}", lambda m: parts[m.group(1)], _read("template.html"))
