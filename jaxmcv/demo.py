"""`jaxmcv demo`: every estimator on a built-in many-light scene, at equal render time.

`run_demo` loads `cornell-box:lights=1494`, renders a reference (MC with the light tree at high
spp, from a key stream of its own so that its error is independent of the renders it judges),
then gives each estimator of `ESTIMATORS` the same render-time budget (`jaxmcv.progressive.
render_passes(seconds=...)`: passes of `pass_spp` samples per pixel until the budget is spent, so
an estimator may overrun it by up to one pass; the efficiency uses the time actually spent).

Compilation is not part of the budget. Each estimator is compiled, and run once to warm up,
before its timed passes. The MC tree renders share one compilation with the reference.

Files under `out_dir`:
    <name>.exr, <name>.png        each estimator's image (linear float32 EXR; sRGB preview)
    reference.png                 a preview of the reference
    results.json                  the table, the reference's provenance and the timings
    cache/reference-*.exr, .json  the reference, keyed by scene, resolution, spp, seed and version;
                                  reused when present (delete it to render it again)
    cache/xla/                    compiled programs, when `compile_cache` is set (as by the CLI)

The table gives relMSE against the reference (docs/design.md §2), what sees its outliers
(`jaxmcv.metrics.outliers`: the share of it held by the worst pixel and by the worst 0.1% of the
pixels, ⌈N / 1000⌉ of N, and the relMSE without that 0.1%, "trimmed") and the efficiency
1 / (relMSE · s). The reference has noise of its own, which adds about its `noise_floor` (the mean
over pixels and channels of Var(ref) / (ref² + ε), from its variance estimate) to every relMSE;
it is taken off none of these figures (the trimmed relMSE still holds about it).
"""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

DEFAULT_SCENE = "cornell-box:lights=1494"
DEFAULT_RESOLUTION = (32, 32)
DEFAULT_SECONDS = 2.0
# Samples per pixel of one pass. Every estimator fits its CVs on all the samples of a render, so
# the pass size only sets how finely the time budget is cut (and the per-pass overhead).
DEFAULT_PASS_SPP = 64
# The reference's own noise adds about 1.0e-3 to each relMSE at 32x32 (4.2e-3 at 1024 spp).
DEFAULT_REFERENCE_SPP = 4096
# The reference's keys: fold_in(key(seed), REFERENCE_STREAM), then one fold_in per pass. The
# estimators' passes use fold_in(key(seed), pass), so no render shares its random numbers.
REFERENCE_STREAM = 0x5EF
WARMUP_STREAM = 0x3A2


def _estimators():
    from .estimators._mc import MC
    from .estimators._mcv import MCV
    from .estimators._rmc import RMC

    # name -> (label, estimator). RMC uses the light tree, like the MC tree rows it builds on.
    return {
        "mc-uniform": ("MC uniform", MC(light_sampler="uniform", sampler="independent")),
        "mc-power": ("MC power", MC(light_sampler="power", sampler="independent")),
        "mc-tree": ("MC tree", MC(light_sampler="tree", sampler="independent")),
        "mc-tree-stratified": ("MC tree stratified", MC(light_sampler="tree", sampler="stratified")),
        "rmc-o1": ("RMC O1 (tree)", RMC(order=1, light_sampler="tree", sampler="independent")),
        "rmc-o3": ("RMC O3 (tree)", RMC(order=3, light_sampler="tree", sampler="independent")),
        "mcv": ("MCV", MCV(sampler="independent")),
        # the configuration benchmarks/mcv.py measures best at equal time on many-light scenes
        "mcv-stratified": ("MCV stratified", MCV(sampler="stratified")),
    }


ESTIMATORS = ("mc-uniform", "mc-power", "mc-tree", "mc-tree-stratified", "rmc-o1", "rmc-o3", "mcv",
              "mcv-stratified")
REFERENCE_ESTIMATOR = "mc-tree"


def _log(progress: bool, message: str) -> None:
    if progress:
        print(f"[demo] {message}", file=sys.stderr, flush=True)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.=-]+", "_", text).strip("_")


def reference_path(out_dir, scene_spec: str, resolution, spp: int, seed: int) -> Path:
    """Where the cached reference for this scene, resolution, spp and seed lives."""
    from . import __version__

    W, H = resolution
    return Path(out_dir) / "cache" / f"reference-{_slug(scene_spec)}-{W}x{H}-{spp}spp-seed{seed}-v{__version__}.exr"


def noise_floor(ref_rgb, ref_variance) -> float:
    """The relMSE that the reference's own noise adds: mean of Var(ref) / (ref² + ε)."""
    import numpy as np

    from .metrics import EPSILON

    ref = np.asarray(ref_rgb, np.float64)
    return float(np.mean(np.asarray(ref_variance, np.float64) / (ref**2 + EPSILON)))


def _reference(scene, scene_spec, *, out_dir, spp, pass_spp, seed, progress):
    """The cached reference (rgb, metadata), rendered and written if absent or stale."""
    import jax
    import numpy as np

    from . import __version__, io
    from .progressive import render_reference

    estimator = _estimators()[REFERENCE_ESTIMATOR][1]
    exr = reference_path(out_dir, scene_spec, scene.resolution, spp, seed)
    sidecar = exr.with_suffix(".json")
    config = {"scene": scene_spec, "resolution": list(scene.resolution), "spp": spp, "seed": seed,
              "key_stream": REFERENCE_STREAM, "estimator": repr(estimator), "jaxmcv_version": __version__}
    if exr.is_file() and sidecar.is_file():
        try:  # a sidecar whose hashes do not match the EXR was left by a killed writer: re-render
            meta = io.check_outputs(sidecar)
            rgb = io.read_exr(exr)
        except (ValueError, OSError):
            meta, rgb = {}, None
        W, H = scene.resolution
        if meta.get("config") == config and rgb is not None and rgb.shape == (H, W, 3):
            _log(progress, f"reference: reusing {exr}")
            return rgb, {**meta, "path": str(exr), "reused": True}
    exr.parent.mkdir(parents=True, exist_ok=True)
    _log(progress, f"reference: MC tree, {spp} spp -> {exr}")
    key = jax.random.fold_in(jax.random.key(seed), REFERENCE_STREAM)
    report = render_reference(scene, estimator, key=key, spp=spp, out=exr, config=config,
                              pass_spp=min(pass_spp, spp), progress=progress)
    meta = {"config": config, "spp": report.spp, "render_seconds": report.seconds,
            "compile_seconds": report.compile_seconds,
            "noise_floor": noise_floor(report.rgb, report.variance),
            "mean_rgb": [float(x) for x in np.asarray(report.rgb).reshape(-1, 3).mean(0)]}
    with io.OutputSet(sidecar) as files:
        io.write_exr(files.stage(exr), report.rgb, channels={"variance": report.variance}, atomic=False)
        files.commit(meta)
    Path(str(exr) + ".partial.npz").unlink(missing_ok=True)
    return report.rgb, {**meta, "path": str(exr), "reused": False}


def _prepare(scene, estimator, pass_spp: int, seed: int) -> float:
    """Compile the programs of a render in passes and run one pass, off the clock; returns the
    seconds taken (`render_passes` then finds the programs compiled)."""
    import jax

    from .progressive import Passes
    from .sampling import stream_seed

    t0 = time.perf_counter()
    prog = Passes(scene, estimator, pass_spp=pass_spp)
    state = prog.step(prog.init(), stream_seed(jax.random.fold_in(jax.random.key(seed), WARMUP_STREAM)), 0, pass_spp)
    prog.finalize(state)
    return time.perf_counter() - t0


def format_table(rows) -> str:
    """The result table as text; speed-up is the efficiency relative to the first row; worst px
    and worst 0.1% the shares of relMSE held by the worst pixel and the worst 0.1% of the pixels,
    trimmed the relMSE without them ("-" where a row lacks them)."""
    base = rows[0]["efficiency"] if rows else 1.0
    head = (f"{'estimator':<22} {'spp':>6} {'seconds':>8} {'relMSE':>10} {'worst px':>8} {'worst 0.1%':>10} "
            f"{'trimmed':>10} {'efficiency':>11} {'speed-up':>9}")
    lines = [head, "-" * len(head)]

    def pct(x):
        return f"{100 * x:.1f}%" if isinstance(x, (int, float)) and math.isfinite(x) else "-"

    for r in rows:
        trimmed = r.get("trimmed_relmse", math.nan)
        trimmed = format(trimmed, ".3e") if isinstance(trimmed, (int, float)) and math.isfinite(trimmed) else "-"
        lines.append(f"{r['label']:<22} {r['spp']:>6d} {r['seconds']:>8.2f} {r['relmse']:>10.3e} "
                     f"{pct(r.get('worst_pixel_share')):>8} {pct(r.get('worst_share')):>10} "
                     f"{trimmed:>10} "
                     f"{r['efficiency']:>11.3e} {r['efficiency'] / base:>8.2f}x")
    return "\n".join(lines)


def run_demo(out_dir="jaxmcv-demo", seconds_per_estimator: float = DEFAULT_SECONDS,
             resolution=DEFAULT_RESOLUTION, progress: bool = True, *, scene: str = DEFAULT_SCENE,
             estimators=None, reference_spp: int = DEFAULT_REFERENCE_SPP, pass_spp: int = DEFAULT_PASS_SPP,
             seed: int = 0, compile_cache=None) -> list[dict]:
    """Render `scene` with each estimator for `seconds_per_estimator` of render time; print a table.

    Args:
      out_dir: folder for the images, results.json and the reference cache (created).
      seconds_per_estimator: the equal-time budget, rendering only (compilation excluded).
      resolution: (W, H).
      progress: progress bars and step messages on stderr.
      scene: a built-in spec or a scene file.
      estimators: names from `ESTIMATORS` (default: all of them).
      reference_spp: samples per pixel of the reference (MC tree).
      pass_spp: samples per pixel of one pass, for every estimator.
      seed: the estimators' key is key(seed); the reference's is derived from it (REFERENCE_STREAM).
      compile_cache: a folder for JAX's persistent compilation cache, which makes a second run
        skip compilation. None (default) leaves JAX's configuration alone. It is process-wide and
        takes effect only if nothing has been compiled in the process before.

    Returns one dict per estimator: name, label, estimator, spp, passes, seconds, compile_seconds,
    relmse, efficiency, speedup (efficiency relative to the first row), relmse_minus_noise_floor
    (relMSE less the reference's noise floor: an estimate of the error against the true image),
    worst_pixel_share, worst_share, trimmed_relmse, worst_count (`jaxmcv.metrics.outliers`; no
    floor taken off), exr, png.
    """
    from . import io
    from .errors import RenderError

    v = seconds_per_estimator
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
        raise RenderError(f"seconds_per_estimator must be a positive number of seconds, got {v!r}")
    for what, v in (("reference_spp", reference_spp), ("pass_spp", pass_spp)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise RenderError(f"{what} must be a positive integer, got {v!r}")
    table = _estimators()
    names = list(ESTIMATORS if estimators is None else estimators)
    unknown = [n for n in names if n not in table]
    if unknown or not names:
        raise RenderError(f"unknown estimator(s) {unknown or names!r}; expected some of {', '.join(ESTIMATORS)}")
    W, H = (int(v) for v in resolution)
    if W < 1 or H < 1:
        raise RenderError(f"resolution must be positive, got {W}x{H}")
    out = io.output_folder(out_dir, str(out_dir), "the demo")

    t_start = time.perf_counter()
    import jax

    if compile_cache is not None:
        Path(compile_cache).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(compile_cache))

    import numpy as np

    from . import metrics
    from .progressive import render_passes
    from .scene import load_scene

    _log(progress, f"loading {scene} at {W}x{H}")
    sc = load_scene(scene, resolution=(W, H))
    if sc.num_lights == 0:
        raise RenderError(f"{scene}: the scene has no lights")

    prep = {}
    t = time.perf_counter()
    _log(progress, f"compiling {table[REFERENCE_ESTIMATOR][0]} (shared with the reference)")
    prep[REFERENCE_ESTIMATOR] = _prepare(sc, table[REFERENCE_ESTIMATOR][1], pass_spp, seed)
    ref_rgb, ref_meta = _reference(sc, scene, out_dir=out, spp=reference_spp, pass_spp=pass_spp, seed=seed,
                                   progress=progress)
    reference_seconds = time.perf_counter() - t - prep[REFERENCE_ESTIMATOR]
    with io.OutputSet(out / "results.json") as files:  # the images land with results.json, as a set
        io.write_png(files.stage(out / "reference.png"), ref_rgb, atomic=False)

        key = jax.random.key(seed)
        rows = []
        for name in names:
            label, estimator = table[name]
            if hasattr(estimator, "prepare"):  # MCV: its cluster slots from a pre-pass over the image
                estimator = estimator.prepare(sc)
            if name not in prep:
                _log(progress, f"compiling {label}")
                prep[name] = _prepare(sc, estimator, pass_spp, seed)
            _log(progress, f"rendering {label} for {seconds_per_estimator:g} s")
            report = render_passes(sc, estimator, key=key, seconds=float(seconds_per_estimator), pass_spp=pass_spp,
                                   progress=progress)
            err = float(metrics.relmse(report.rgb, ref_rgb))
            outl = metrics.outliers(report.rgb, ref_rgb)
            eff = float(metrics.efficiency(err, report.seconds)) if err > 0 else float("inf")
            exr, png = out / f"{name}.exr", out / f"{name}.png"
            io.write_exr(files.stage(exr), report.rgb, channels={"variance": np.asarray(report.variance)},
                         atomic=False)
            io.write_png(files.stage(png), report.rgb, atomic=False)
            rows.append({"name": name, "label": label, "estimator": repr(estimator), "spp": report.spp,
                         "passes": report.passes, "seconds": report.seconds,
                         "compile_seconds": prep[name] + report.compile_seconds, "relmse": err, "efficiency": eff,
                         "relmse_minus_noise_floor": err - ref_meta["noise_floor"],
                         "worst_pixel_share": outl.worst_pixel_share, "worst_share": outl.worst_share,
                         "trimmed_relmse": outl.trimmed_relmse, "worst_count": outl.worst_count,
                         "exr": str(exr), "png": str(png)})
        base = rows[0]["efficiency"]
        for r in rows:
            r["speedup"] = r["efficiency"] / base
        total = time.perf_counter() - t_start

        header = (f"jaxmcv demo: {scene} at {W}x{H}, {sc.num_lights} lights, {seconds_per_estimator:g} s of rendering "
                  f"per estimator, passes of {pass_spp} spp ({jax.devices()[0].platform}, JAX {jax.__version__})")
        ref_line = (f"reference: MC tree, {reference_spp} spp, {'reused' if ref_meta['reused'] else 'rendered'} "
                    f"({ref_meta['path']}); its own noise adds about {ref_meta['noise_floor']:.2e} to each relMSE")
        compile_total = sum(prep.values())
        foot = (f"worst px, worst 0.1%: the shares of relMSE held by the worst pixel and the worst "
                f"{rows[0]['worst_count']} ({100 * rows[0]['worst_count'] / (W * H):.2g}%) of the {W * H} pixels; "
                f"trimmed: relMSE without them.\n"
                f"speed-up: efficiency 1/(relMSE*s) relative to {rows[0]['label']}. Total {total:.1f} s: compile and "
                f"warm-up {compile_total:.1f} s, reference {0 if ref_meta['reused'] else reference_seconds:.1f} s, "
                f"equal-time renders {sum(r['seconds'] for r in rows):.1f} s")
        print("\n".join([header, ref_line, "", format_table(rows), "", foot]), flush=True)
        files.commit({
            "scene": scene, "resolution": [W, H], "lights": sc.num_lights,
            "seconds_per_estimator": seconds_per_estimator, "pass_spp": pass_spp, "seed": seed,
            "reference": dict(ref_meta), "rows": rows,
            "timings": {"total_seconds": total, "compile_and_warmup_seconds": compile_total,
                        "reference_seconds": 0.0 if ref_meta["reused"] else reference_seconds},
            "jax_version": jax.__version__, "device": str(jax.devices()[0]),
        })
    return rows
