"""The `jaxmcv` command line: info, stats, render, reference, demo, compare."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import warnings
from pathlib import Path

from . import interrupt
from ._argtypes import interval, positive, seconds, seed, size, spp
from .errors import RenderError, SceneError


def parse_resolution(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H); argparse turns the ValueError into a usage error naming --resolution."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH with positive integers, e.g. 256x256, got {text!r}")
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"expected positive width and height, got {text!r}")
    return w, h


def scene_summary(scene) -> dict:
    """The facts `jaxmcv info` prints, as plain Python values."""
    import numpy as np

    cam = scene.camera
    M = np.asarray(cam.camera_to_world, dtype=np.float64)
    from .model import MATERIAL_KINDS

    kinds = {v: k for k, v in MATERIAL_KINDS.items()}
    light_kinds = np.bincount(np.asarray(scene.lights.kind), minlength=3) if scene.num_lights else [0, 0, 0]
    return {
        "name": scene.info.name,
        "source": scene.info.source,
        "triangles": scene.num_triangles,
        "analytic_shapes": scene.num_shapes,
        "lights": scene.num_lights,
        "lights_by_kind": {"triangle": int(light_kinds[0]), "sphere": int(light_kinds[1]),
                           "disk": int(light_kinds[2])},
        "total_light_power": float(np.asarray(scene.lights.power).sum()),
        "other_lights": _other_lights(scene),
        "materials": [{"name": n, "kind": kinds[int(k)]}
                      for n, k in zip(scene.materials.names, np.asarray(scene.materials.kind))],
        "bounds": {"min": list(scene.info.bounds[0]), "max": list(scene.info.bounds[1])},
        "camera": {"eye": M[:3, 3].tolist(), "forward": M[:3, 2].tolist(), "up": M[:3, 1].tolist(),
                   "fov_deg": float(2 * np.degrees(np.arctan(float(cam.tan_half_fov)))),
                   "resolution": list(cam.resolution)},
        "tracer": scene.tracer,
        "warnings": list(scene.info.warnings),
    }


def _other_lights(scene) -> dict:
    """Counts of the lights outside the area-light table, by kind (jaxmcv.lights._infinite)."""
    ex = scene.extra_lights
    if ex is None:
        return {}
    out = ex.by_kind()
    if ex.environment is not None:
        out["infinite_resolution"] = ex.environment.resolution
    return out


def _print_summary(s: dict) -> None:
    print(f"scene      {s['name']}  ({s['source']})")
    print(f"triangles  {s['triangles']}" + (f"  + {s['analytic_shapes']} analytic shapes" if s["analytic_shapes"] else ""))
    if s["lights"]:
        k = s["lights_by_kind"]
        print(f"lights     {s['lights']}  (triangles {k['triangle']}, spheres {k['sphere']}, disks {k['disk']}; "
              f"total power {s['total_light_power']:.4g})")
    elif not s["other_lights"]:
        print("lights     0  -- this scene has no lights: it loads, but rendering it is an error")
    if s["other_lights"]:
        o = dict(s["other_lights"])
        res = o.pop("infinite_resolution", None)
        print("lights     " + ", ".join(f"{n} {c}" for n, c in o.items()) + (f" (image {res}x{res})" if res else "")
              + "  (MCV: one cluster each)")
    print(f"materials  {len(s['materials'])}  " + ", ".join(f"{m['name'] or '?'}:{m['kind']}" for m in s["materials"]))
    b = s["bounds"]
    print("bounds     min (" + ", ".join(f"{v:.4g}" for v in b["min"]) + ")  max ("
          + ", ".join(f"{v:.4g}" for v in b["max"]) + ")")
    c = s["camera"]
    fmt = lambda v: "(" + ", ".join(f"{x:.4g}" for x in v) + ")"  # noqa: E731
    print(f"camera     eye {fmt(c['eye'])}  forward {fmt(c['forward'])}  up {fmt(c['up'])}  "
          f"fov {c['fov_deg']:.4g} deg  {c['resolution'][0]}x{c['resolution'][1]}")
    from .scene._load import group_warnings

    for w in group_warnings(s["warnings"]):
        print(f"warning    {w}")


def _cmd_info(args) -> int:
    scene = _load(args)
    summary = scene_summary(scene)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
    return 0


def _cmd_stats(args) -> int:
    from . import io
    from .estimators._mcv import MCV

    if args.out:
        _check_writable(args.out)
    scene = _load(args)
    if not scene.has_lights:
        raise RenderError(f"{scene.info.source}: the scene has no lights, so it has no light cuts or CVs to report")
    mcv = MCV(rep_points=args.rep_points, max_cut=args.max_cut, threshold=args.threshold,
              per_light_max=args.per_light_max)
    from .estimators import cut_stats

    st = cut_stats(scene, mcv)
    maps = st.pop("maps")
    if args.out:
        exr, png, _ = _outputs(args.out)
        io.write_exr(exr, maps["num_clusters"], channels={k: v for k, v in maps.items()})
        io.write_colormap_png(png, maps["num_clusters"], vmin=0.0)
        st["outputs"] = [str(exr), str(png)]
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    W, H = scene.resolution
    print(f"{args.scene} at {W}x{H}: {st['lights']} lights, {st['regime']} regime "
          f"(rep points {mcv.rep_points}, max_cut {mcv.max_cut}, threshold {float(mcv.threshold):g})")
    if st["extra_lights"]:
        print(f"  + {st['extra_lights']} infinite, distant, point or spot lights, one cluster each in every pixel "
              "(counted in the CVs per pixel)")
    print(f"  pixels whose rep points hit: {st['pixels_with_a_hit']} of {st['pixels']}")
    print(f"  mean cut size: {st['mean_cut_size']:.2f} (range {st['cut_size_range'][0]:.2f}–{st['cut_size_range'][1]:.2f})")
    print(f"  CVs per pixel: mean {st['mean_cvs']:.2f}, range {st['cv_range'][0]}–{st['cv_range'][1]}")
    print(f"  max_clusters resolves to {st['max_clusters']} (worst case {st['max_clusters_bound']}): "
          f"{st['coefficient_bytes_per_pixel']} B of float32 coefficients (order {mcv.order}) per pixel instead of "
          f"{st['worst_case_bytes_per_pixel']} B")
    print(f"  render state (statistics of every sample, MCV {mcv.solver}, order {mcv.order}): "
          f"{st['render_state_bytes_per_pixel']} B per pixel, {st['render_state_bytes'] / 1e6:.3g} MB for the image")
    if args.out:
        print(f"  wrote {st['outputs'][0]} (layers num_clusters, mean_cut_size, rep_hits) and {st['outputs'][1]}")
    return 0


def parse_look_at(text: str):
    """'ex,ey,ez,tx,ty,tz,ux,uy,uz' -> dict(eye=, target=, up=)."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 9:
        raise argparse.ArgumentTypeError(f"expected 9 comma-separated numbers ex,ey,ez,tx,ty,tz,ux,uy,uz, got {text!r}")
    return dict(eye=v[0:3], target=v[3:6], up=v[6:9])


def _given_options(argv: list[str]) -> set[str]:
    """The estimator options (dests) that `argv` gives explicitly (abbreviations resolved by argparse):
    the same parse with those options' defaults suppressed."""
    parser = build_parser()
    dests = set(_estimators().OPTIONS)
    subcommands = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    for sub in (p for a in subcommands for p in a.choices.values()):
        for a in sub._actions:
            if a.dest in dests:
                a.default = argparse.SUPPRESS
    return set(vars(parser.parse_args(argv))) & dests


def _estimators():
    """The estimator registry (`jaxmcv.estimators._registry`), imported on first use: it loads JAX,
    which a command should start doing only inside `main`'s interrupt handling."""
    from .estimators import _registry

    return _registry


def make_estimator(args):
    """The estimator named on the command line, with its options (a registry lookup)."""
    return _estimators().make_estimator(args)


def check_estimator_options(args, argv: list[str]) -> None:
    """A SceneError naming the first estimator option in `argv` that the chosen estimator (or its
    solver) does not take (`jaxmcv.estimators.registry`)."""
    _estimators().check_given(args, _given_options(argv))


def _prepared(estimator, scene, args=None):
    """The estimator resolved for the scene (MCV: its cluster slots from a pre-pass, and with
    ``--order auto`` its order from a pilot render, `jaxmcv.pilot`); a state that cannot fit the
    memory budget is refused before the pre-pass (`progressive.refuse_early`)."""
    prepare = getattr(estimator, "prepare", None)
    if args is not None:
        from .progressive import refuse_early

        refuse_early(estimator, scene, getattr(args, "memory", None))
    if prepare is None:
        return estimator
    if args is not None and getattr(args, "order", None) == "auto":
        import jax

        from .pilot import choose_order, with_order

        spp = args.spp or 64
        if not getattr(args, "size_to_budget", False):   # the pilot's pre-pass is then the render's too
            estimator = estimator.prepare(scene)
        order, rows = choose_order(scene, estimator, key=jax.random.key(args.seed + 0x9170), pilot_spp=spp)
        for r in rows:
            print(f"pilot order {r.order}: relative variance {r.relvar:.3e} x {r.seconds:.2f} s = {r.cost:.3e}"
                  + ("  <- chosen" if r.order == order else ""))
        estimator = with_order(estimator, order)
    if args is not None and getattr(args, "size_to_budget", False):   # only MCV takes it
        if not getattr(args, "spp", None):
            raise RenderError("--size-to-budget sizes the clusters to --spp; give --spp, not --time")
        return estimator.prepare(scene, spp=args.spp)
    return estimator.prepare(scene)


def _load(args):
    from .scene import load_scene

    options = {"resolution": args.resolution} if args.resolution else {}
    camera = None
    if getattr(args, "look_at", None):
        camera = dict(args.look_at, **({"fov": args.fov} if args.fov else {}))
    elif getattr(args, "fov", None):
        raise SceneError("--fov", "--fov needs --look-at (it sets the camera of OBJ, PLY and glTF scenes)")
    return load_scene(args.scene, camera=camera, tracer=args.tracer, strict=args.strict, **options)


def _outputs(out: str):
    path = Path(out)
    if path.suffix.lower() != ".exr":
        raise SceneError("--out", f"expected a path ending in .exr, got {out!r}")
    return path, path.with_suffix(".png"), path.with_suffix(".json")


def _check_writable(out: str, checkpoint: Path | None = None, scene: str | None = None) -> None:
    """Fail before any rendering if the outputs (and the checkpoint) cannot be written: the folder
    must exist and take a file, no output path may be a folder, and the checkpoint may be neither an
    output nor the scene file (the render would delete it). Removes temporary files a killed run
    left."""
    from . import io

    outputs = _outputs(out) + (Path(out).with_suffix(".cvs.png"),)
    try:
        for p in outputs[:3]:
            if p.is_dir():
                raise SceneError("--out", f"{p} is a folder; expected a file path")
        _writable(out, "--out")
        if checkpoint is not None:
            for p in outputs + ((Path(scene),) if scene and Path(scene).is_file() else ()):
                if _same_file(checkpoint, p):
                    what = "the scene file" if p not in outputs else "one of the render's outputs"
                    raise SceneError("--checkpoint", f"{checkpoint} is {what} ({p}), which the render would "
                                                     f"overwrite and then delete; give another path, such as the "
                                                     f"default {out}.partial.npz")
            if checkpoint.is_dir():
                raise SceneError("--checkpoint", f"{checkpoint} is a folder; expected a file path")
            _writable(checkpoint, "--checkpoint")
        for p in outputs:
            io.remove_stale_temps(p)
    except OSError as e:   # a name or path longer than the filesystem takes, ...
        option = "--checkpoint" if checkpoint is not None and str(checkpoint) in str(e.filename or "") else "--out"
        raise SceneError(option, f"{_short(e.filename or out)}: cannot write: {e.strerror or e}") from None


def _writable(path, option: str) -> None:
    """`io.check_writable`, its refusal naming `option`."""
    from . import io

    try:
        io.check_writable(path)
    except RenderError as e:
        raise SceneError(option, str(e)) from None


def _os_reason(e: Exception) -> str:
    """What the system said, without the paths (the message names them): an OSError's strerror, or
    the system's words inside a library's message (OpenEXR's RuntimeError quotes them after its own
    temporary file's name), else the message's first line."""
    import errno
    import os

    if getattr(e, "strerror", None):
        return e.strerror
    text = str(e)
    for code in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EIO):
        if os.strerror(code) in text:
            return os.strerror(code)
    return text.splitlines()[0][:200]


def _short(path, most: int = 200) -> str:
    """A path for a message, its middle cut out when it is long."""
    p = str(path)
    return p if len(p) <= most else f"{p[:most // 2]}...{p[-most // 2:]} ({len(p)} characters)"


def _same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file (the same path once resolved, or the same inode)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:   # either does not exist
        return False


def _checkpoint_path(args) -> Path:
    return Path(args.checkpoint) if getattr(args, "checkpoint", None) else Path(str(args.out) + ".partial.npz")


def _render_config(args, scene) -> dict:
    """What identifies a render in its checkpoint (the estimator, key and budget are added by
    `render_passes`)."""
    spec = os.path.realpath(args.scene) if os.path.isfile(args.scene) else args.scene   # ./a.pbrt = /x/a.pbrt
    return {"scene": spec, "resolution": list(scene.resolution), "seed": args.seed, "tracer": scene.tracer}


def _sidecar(args, scene, estimator, report) -> dict:
    import dataclasses

    import jax
    import numpy as np

    replicates = estimator.count if estimator.base is not estimator else None   # a Replicates
    estimator = estimator.base
    config = {f.name: getattr(estimator, f.name) for f in dataclasses.fields(estimator)}
    if replicates is not None:
        config["replicates"] = replicates
    if config.get("mis") == "auto":   # what "auto" chose for this scene (`estimators._mis.resolve_mis`)
        from .estimators._mis import resolve_mis

        config["mis_resolved"] = resolve_mis("auto", scene)
    return {
        "scene": args.scene, "resolution": list(scene.resolution), "estimator": type(estimator).__name__,
        "estimator_config": config, "spp": report.spp, "passes": report.passes, "seed": args.seed,
        "render_seconds": report.seconds, "compile_seconds": report.compile_seconds,
        "render_state_bytes": report.state_bytes,
        "jax_version": jax.__version__, "device": str(jax.devices()[0]), "tracer": scene.tracer,
        "samples_per_second": report.spp * scene.resolution[0] * scene.resolution[1] / max(report.seconds, 1e-9),
        "mean_rgb": [float(x) for x in report.rgb.reshape(-1, 3).mean(0)],
        "stats": {k: {"mean": float(np.mean(v)), "min": float(np.min(v)), "max": float(np.max(v))}
                  for k, v in report.stats.items()},
    }


def _write_outputs(args, scene, estimator, report):
    """The EXR, its PNG preview (and MCV's CV map) and the JSON sidecar, as one `io.OutputSet`."""
    import numpy as np

    from . import io

    exr, png, sidecar = _outputs(args.out)
    layers = {"variance": report.variance}
    layers.update({f"stats.{k}": v for k, v in report.stats.items()})
    written = [exr, png]
    try:
        with io.OutputSet(sidecar) as out:
            io.write_exr(out.stage(exr), report.rgb, channels=layers, atomic=False)
            io.write_png(out.stage(png), report.rgb, atomic=False)
            if "num_clusters" in report.stats:  # MCV: the CVs per pixel (paper Fig. 5)
                n = report.stats["num_clusters"]
                cv_png = exr.with_suffix(".cvs.png")
                lo, hi = io.write_colormap_png(out.stage(cv_png), n, vmin=0.0, atomic=False)
                written.append(cv_png)
            out.commit(_sidecar(args, scene, estimator, report))
    except (OSError, RuntimeError, RenderError) as e:   # a full disk (OpenEXR: RuntimeError), a folder gone, ...
        ckpt = _checkpoint_path(args)
        keep = (f"; its checkpoint {ckpt} is kept: free the space and re-run the same command to resume"
                if ckpt.exists() else "")
        raise RenderError(f"{exr}: the outputs could not be written ({_os_reason(e)}); any earlier output set "
                          f"there is intact{keep}") from None
    print(f"wrote {', '.join(map(str, written + [sidecar]))}: {report.spp} spp in {report.seconds:.2f} s "
          f"(+ {report.compile_seconds:.1f} s compile)")
    inner = estimator.base   # a Replicates' estimator
    if "num_clusters" in report.stats:
        fitted = np.asarray(report.stats["fitted_clusters"])
        print(f"{cv_png}: control variates per pixel, mean {np.mean(n):.2f}, range {np.min(n):g}–{np.max(n):g} "
              f"(colour scale {lo:g}–{hi:g}, viridis; also the EXR layer stats.num_clusters); fitted "
              f"{fitted.sum() / max(np.minimum(n, inner.num_slots(scene)).sum(), 1):.1%} of them "
              "(stats.fitted_clusters; the others use their plain mean)")
    if "cv_used" in report.stats:   # RMC's fit test (estimators._rmc module doc)
        print(f"{exr}: the fit test kept the CV of {np.mean(np.asarray(report.stats['cv_used'])) / 2:.1%} of the "
              "pixels' cross-fit halves (stats.cv_used; the others use their plain mean)")
    if "pooled" in report.stats:
        print(f"{exr}: {np.mean(np.asarray(report.stats['pooled'])):.1%} of the pixels fit their CVs on their "
              f"{inner.block}x{inner.block} block's samples (stats.pooled; the others, at an edge, on their own)")


def _run_passes(args, *, spp, seconds, reference: bool) -> int:
    import numpy as np

    ckpt = _checkpoint_path(args)
    _check_writable(args.out, ckpt, args.scene)  # fail before rendering, not after
    from . import distributed

    if args.distributed:   # first: JAX's runtime must start before anything runs on a device
        if args.order == "auto":
            raise SceneError("--order", "'auto' times a pilot render on each process, which may then choose "
                                        "differently; give the order with --distributed")
        distributed.initialize(args.coordinator, args.num_processes, args.process_id,
                               timeout=args.distributed_timeout or distributed.DEFAULT_TIMEOUT, checkpoint=ckpt)
    else:
        given = [f"--{d.replace('_', '-')}" for d in ("coordinator", "num_processes", "process_id", "distributed_timeout")
                 if getattr(args, d) is not None]
        if given:
            raise SceneError(given[0], "--coordinator, --num-processes, --process-id and --distributed-timeout need "
                                       "--distributed")
    if not args.no_compile_cache:  # before anything is compiled (jaxmcv.compile_cache)
        from . import compile_cache

        why = compile_cache.enable(args.compile_cache or compile_cache.default_dir())
        if why:
            print(f"jaxmcv: warning: {why}", file=sys.stderr)
    import jax

    from .progressive import render_passes

    interrupt.check()   # a Ctrl-C Python dropped while importing: stop at each phase's end
    scene = _load(args)
    from .scene._load import group_warnings

    for w in group_warnings(scene.info.warnings):
        print(f"jaxmcv: warning: {w}", file=sys.stderr)
    interrupt.check()
    if args.replicates > 1:
        for flag, given in (("--order auto", getattr(args, "order", None) == "auto"),
                            ("--size-to-budget", getattr(args, "size_to_budget", False))):
            if given:   # both size the estimator to the whole spp, where each replicate has spp / R
                raise SceneError("--replicates", f"does not combine with {flag} yet: choose the order or the "
                                                 "cluster cap explicitly")
    estimator = _prepared(make_estimator(args), scene, args)
    if args.replicates > 1:   # after the pre-pass, which prepares the estimator itself
        from .estimators import Replicates

        estimator = Replicates(estimator, args.replicates)   # render_passes checks its R states' memory
    from ._rendering import resolve_devices

    try:
        devices = resolve_devices(args.devices, scene.tracer)
    except RenderError as e:
        raise SceneError("--devices", str(e).removeprefix("devices ")) from None
    main_process = distributed.is_main()
    if main_process and (devices > 1 or jax.default_backend() != "cpu"):
        procs = f" of {jax.process_count()} processes" if jax.process_count() > 1 else ""
        print(f"jaxmcv: rendering on {devices} {jax.default_backend()} device{'s' * (devices != 1)}{procs} "
              f"with the {scene.tracer} tracer", file=sys.stderr)
    report = render_passes(scene, estimator, key=jax.random.key(args.seed), spp=spp, seconds=seconds, devices=devices,
                           memory=args.memory,
                           pass_spp=64 if reference else args.pass_spp, progress=not args.quiet, checkpoint=ckpt,
                           config={**_render_config(args, scene), "devices": devices}, checkpoint_every=0.0 if reference else args.checkpoint_every,
                           log=lambda m: print(m, file=sys.stderr))
    merged = int(np.count_nonzero(report.stats.get("merged", 0)))
    inner = estimator.base   # a Replicates' estimator
    if merged and getattr(args, "size_to_budget", False):
        print(f"{merged} pixels merged clusters down to --size-to-budget's {inner.max_clusters} "
              "(the stats.merged layer shows where)")
    elif merged:
        print(f"jaxmcv: warning: {merged} pixels had more clusters than --max-clusters {inner.max_clusters} and "
              "merged some (their CVs are coarser; the stats.merged layer shows where)", file=sys.stderr)
    if main_process:   # a distributed render: every process has the image, process 0 writes it
        with interrupt.deferred():   # a signal now does not cut the output set short: the work is done
            _write_outputs(args, scene, estimator, report)
            ckpt.unlink(missing_ok=True)  # the outputs are written: the checkpoint is done with
    return 0


def _cmd_render(args) -> int:
    return _run_passes(args, spp=args.spp, seconds=args.time, reference=False)


def _cmd_reference(args) -> int:
    return _run_passes(args, spp=args.spp, seconds=None, reference=True)


def _cmd_demo(args) -> int:
    from pathlib import Path

    from .demo import run_demo

    cache = None if args.no_compile_cache else Path(args.out) / "cache" / "xla"
    run_demo(args.out, seconds_per_estimator=args.seconds, resolution=args.resolution, progress=not args.quiet,
             reference_spp=args.reference_spp, compile_cache=cache)
    return 0


def _cmd_compare(args) -> int:
    """`jaxmcv compare` (`jaxmcv.compare`): specs and outputs checked before anything is loaded or
    rendered; the table on stdout, the folder written."""
    from .compare import check_out_dir, compare, parse_specs, write

    specs = parse_specs(args.estimators)
    labels = [s.label for s in specs]
    if args.baseline is not None and args.baseline not in labels:
        raise RenderError(f"--baseline {args.baseline!r}: not one of the labels of --estimators: "
                          f"{', '.join(map(repr, labels))}")
    out = check_out_dir(args.out)
    progress = not args.quiet
    if not args.no_compile_cache:
        import jax

        (out / "cache" / "xla").mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(out / "cache" / "xla"))
    from .scene._load import group_warnings

    scene = _load(args)
    for w in group_warnings(scene.info.warnings):
        print(f"jaxmcv: warning: {w}", file=sys.stderr)
    estimators = {}
    for s in specs:
        s.namespace.seed = args.seed
        estimators[s.label] = _prepared(s.estimator, scene, s.namespace)
    result = compare(scene, estimators, budgets=args.budgets, reps=args.reps, seed=args.seed,
                     reference=args.reference_spp, baseline=args.baseline, pass_spp=args.pass_spp, progress=progress,
                     cache_dir=out)
    result.scene = args.scene
    write(result, out)
    print(result.report(), flush=True)
    print(f"\nwrote {out}/: results.csv, summary.csv, results.json, convergence.png, efficiency.png, images/, "
          f"index.html (open it in a browser: it needs no network)", flush=True)
    return 0


def _add_compare_parser(sub) -> None:
    """`jaxmcv compare`: equal-time convergence curves of several estimators (`jaxmcv.compare`)."""
    from . import compare as _cmp

    cmp = sub.add_parser("compare", help="equal-time convergence of several estimators: relMSE vs seconds, "
                                         "efficiency vs a baseline, plots, images and an offline HTML viewer")
    _add_scene_args(cmp)
    cmp.add_argument("--estimators", nargs="+", required=True, metavar="SPEC",
                     type=_cmp.spec_arg,
                     help="[LABEL=]mc|rmc|mcv[:OPTIONS], OPTIONS comma-separated key=value (the render options, "
                          "e.g. light_sampler=tree, sampler=stratified, order=2) or shorthands (uniform, power, tree, "
                          "independent, stratified, ls, sgd, cross_fit, no_emission_cv): 'mc:tree,stratified' "
                          "'mcv:sampler=stratified'; the label defaults to the spec")
    cmp.add_argument("--budgets", type=_cmp.parse_budgets, default=list(_cmp.DEFAULT_BUDGETS), metavar="S,S,...",
                     help="render-time budgets in seconds, compilation excluded (default "
                          + ",".join(f"{b:g}" for b in _cmp.DEFAULT_BUDGETS) + ")")
    cmp.add_argument("--reps", type=positive(int), default=_cmp.DEFAULT_REPS,
                     help=f"independent renders per estimator and budget (default {_cmp.DEFAULT_REPS})")
    cmp.add_argument("--baseline", metavar="LABEL", help="the label efficiency ratios are relative to (default: the first)")
    cmp.add_argument("--reference-spp", type=_cmp.parse_reference_spp, default=_cmp.DEFAULT_REFERENCE_SPP,
                     help=f"samples per pixel of the MC-tree reference, two halves (default {_cmp.DEFAULT_REFERENCE_SPP})")
    cmp.add_argument("--pass-spp", type=spp, default=_cmp.DEFAULT_PASS_SPP,
                     help=f"samples per pixel of one pass (default {_cmp.DEFAULT_PASS_SPP})")
    cmp.add_argument("--seed", type=seed, default=0, help="the renders' keys derive from jax.random.key(SEED)")
    cmp.add_argument("--out", default=_cmp.DEFAULT_OUT, metavar="DIR",
                     help=f"output folder (default {_cmp.DEFAULT_OUT}); the reference is cached in DIR/cache")
    cmp.add_argument("--no-compile-cache", action="store_true",
                     help="do not keep compiled programs in DIR/cache/xla (JAX's persistent compilation cache)")
    cmp.add_argument("--quiet", action="store_true", help="no progress bar or step messages")
    cmp.set_defaults(run=_cmd_compare)


def _add_scene_args(p, look_at: bool = True):
    p.add_argument("scene", help="a .pbrt/.obj/.ply/.gltf/.glb path, or a built-in such as "
                                 "cornell-box, cornell-box:lights=1494, veach-mis, lit-plane:lights=1000")
    p.add_argument("--resolution", type=parse_resolution, help="override the resolution, WxH")
    p.add_argument("--tracer", choices=("jax", "embree"), default="jax")
    p.add_argument("--strict", action="store_true",
                   help="make every loader warning (approximated, ignored, dropped) an error")
    if look_at:
        p.add_argument("--look-at", type=parse_look_at, metavar="ex,ey,ez,tx,ty,tz,ux,uy,uz",
                       help="camera for OBJ, PLY and glTF scenes (right-handed look-at)")
        p.add_argument("--fov", type=positive(float), help="field of view in degrees (shorter axis), with --look-at")


def _add_cluster_args(p):
    """The light-cut knobs of MCV's many-light regime (for `stats`; render and reference take them
    as MCV's options)."""
    for dest in ("rep_points", "max_cut", "threshold"):
        opt = _estimators().OPTIONS[dest]
        p.add_argument(opt.flag, **dict(opt.kwargs, help="mcv: " + opt.kwargs["help"]))


def _add_estimator_args(p):
    _estimators().add_arguments(p)
    p.add_argument("--replicates", type=positive(int), default=1, metavar="R",
                   help="any estimator: the mean of R renders on independently scrambled, interleaved samples, "
                        "with the variance from their spread (unbiased for either sampler; jaxmcv.Replicates); "
                        "spp a multiple of R (default 1: the estimator's own variance estimate)")
    p.add_argument("--seed", type=seed, default=0, help="the render's key is jax.random.key(SEED) (0 .. 2^32 - 1)")
    p.add_argument("--out", required=True, help="output PATH.exr; PATH.png and PATH.json are written beside it")
    p.add_argument("--checkpoint", metavar="PATH.npz",
                   help="the resumable state (default PATH.exr.partial.npz): a killed render re-run with the same "
                        "command resumes from it; deleted once the outputs are written")
    p.add_argument("--devices", type=positive(int), default=None, metavar="N",
                   help="split the image's tiles over N local devices (default: all of them; the image does "
                        "not depend on it)")
    p.add_argument("--memory", type=size, default=None, metavar="SIZE",
                   help="memory budget, e.g. 4GB: the tile is sized to it, and a render whose state alone does "
                        "not fit is refused with its estimate (default: half the machine's memory)")
    p.add_argument("--distributed", action="store_true",
                   help="one of several processes of one render (jax.distributed; process 0 writes the outputs)")
    from ._argtypes import coordinator

    p.add_argument("--coordinator", type=coordinator, metavar="HOST:PORT", default=None,
                   help="--distributed: process 0's address, PORT 1 .. 65535 (default: JAX_COORDINATOR_ADDRESS or "
                        "the cluster's)")
    p.add_argument("--num-processes", type=positive(int), default=None, metavar="N",
                   help="--distributed: how many processes (default: JAX_NUM_PROCESSES or the cluster's)")
    p.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="--distributed: this process's index 0 .. N-1 (default: JAX_PROCESS_ID or the cluster's)")
    p.add_argument("--distributed-timeout", type=seconds, default=None, metavar="SECONDS",
                   help="--distributed: how long a process waits for the others, to join at the start, at each "
                        "exchange and at the end (default 300, at most 86400); past it, or when another process "
                        "dies, it stops with one line naming that process and the checkpoint to resume from")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_compile_cache_args(p) -> None:
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--compile-cache", metavar="DIR", default=None,
                       help="keep compiled programs in DIR (JAX's persistent compilation cache; default "
                            "$JAXMCV_COMPILE_CACHE or ~/.cache/jaxmcv/xla): a second run compiles little")
    cache.add_argument("--no-compile-cache", action="store_true", help="compile from scratch, keep nothing")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxmcv", description="Many-light direct illumination in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print a scene's counts, bounds, camera and loader warnings")
    _add_scene_args(info, look_at=False)
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(run=_cmd_info)

    stats = sub.add_parser("stats", help="the MCV clusters of a scene (paper Table 1): lights, mean cut size, "
                                          "CVs per pixel, memory; optionally their map as EXR and PNG")
    _add_scene_args(stats)
    _add_cluster_args(stats)
    stats.add_argument("--per-light-max", type=int, default=8,
                       help="scenes with at most this many lights get one CV per light (default 8)")
    stats.add_argument("--out", help="also write the CVs-per-pixel map: PATH.exr and PATH.png")
    stats.add_argument("--json", action="store_true", help="print JSON instead of text")
    stats.set_defaults(run=_cmd_stats)

    rend = sub.add_parser("render", help="render an image: EXR, PNG preview and JSON sidecar")
    _add_scene_args(rend)
    _add_estimator_args(rend)
    budget = rend.add_mutually_exclusive_group(required=True)
    budget.add_argument("--spp", type=spp, help="samples per pixel")
    budget.add_argument("--time", type=seconds, metavar="SECONDS",
                        help="render for this long (equal time; compilation excluded), every sample in the fits")
    rend.add_argument("--pass-spp", type=spp, default=32,
                      help="samples per pixel of one pass (default 32); the fits see every sample whatever the passes")
    rend.add_argument("--checkpoint-every", type=interval, default=10.0, metavar="SECONDS",
                      help="write the resumable state at most this often (default 10; 0: after every pass)")
    _add_compile_cache_args(rend)
    rend.set_defaults(run=_cmd_render)

    ref = sub.add_parser("reference", help="a high-spp reference in chunks, resumable after an interruption")
    _add_scene_args(ref)
    _add_estimator_args(ref)
    ref.add_argument("--spp", type=spp, required=True)
    _add_compile_cache_args(ref)
    ref.set_defaults(run=_cmd_reference)

    from . import demo as _demo

    dem = sub.add_parser("demo", help="every estimator on a many-light Cornell box at equal render time: "
                                      "a relMSE/efficiency table, images and results.json")
    dem.add_argument("--out", default="jaxmcv-demo", metavar="DIR",
                     help="output folder (default jaxmcv-demo); the reference is cached in DIR/cache")
    dem.add_argument("--seconds", type=seconds, default=_demo.DEFAULT_SECONDS,
                     help=f"render time per estimator, compilation excluded (default {_demo.DEFAULT_SECONDS:g})")
    dem.add_argument("--resolution", type=parse_resolution, default=_demo.DEFAULT_RESOLUTION,
                     help="WxH (default {}x{})".format(*_demo.DEFAULT_RESOLUTION))
    dem.add_argument("--reference-spp", type=spp, default=_demo.DEFAULT_REFERENCE_SPP,
                     help=f"samples per pixel of the MC-tree reference (default {_demo.DEFAULT_REFERENCE_SPP})")
    dem.add_argument("--no-compile-cache", action="store_true",
                     help="do not keep compiled programs in DIR/cache/xla (JAX's persistent compilation cache)")
    dem.add_argument("--quiet", action="store_true", help="no progress bars or step messages")
    dem.set_defaults(run=_cmd_demo)
    _add_compare_parser(sub)
    return parser


def _one_line_warnings(show):
    """A `warnings.showwarning` printing jaxmcv's own warnings as one line, like the loader's, and
    passing the others to `show`."""
    def showwarning(message, category, filename, lineno, file=None, line=None):
        if category.__module__.startswith("jaxmcv"):
            print(f"jaxmcv: warning: {message}", file=sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)
    return showwarning


def main(argv: list[str] | None = None) -> int:
    """Run one command; its exit code (2: bad input, 128 + N: stopped by signal N)."""
    code = None
    try:
        with interrupt.handled():   # first: a signal from here on is one line (jaxmcv.interrupt)
            code = _main(argv)
    except KeyboardInterrupt:   # a signal in the instant the handling ends, after the command's own
        pass
    return code if code is not None else interrupt.exit_code()


def _main(argv: list[str] | None) -> int:
    args, previous = None, warnings.showwarning
    try:
        argv = sys.argv[1:] if argv is None else list(argv)
        args = build_parser().parse_args(argv)
        if getattr(args, "estimator", None) is not None:
            check_estimator_options(args, argv)
        warnings.showwarning = _one_line_warnings(previous)
        return args.run(args)
    except (SceneError, RenderError, ValueError) as e:
        if interrupt.requested():   # an error raised by the interrupt itself (an import cut short)
            return _stopped(args)
        print(f"jaxmcv: error: {_bounded(str(e))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _stopped(args)
    except Exception:
        if interrupt.requested():   # e.g. an extension module's import failing on the interrupt
            return _stopped(args)
        raise
    finally:
        warnings.showwarning = previous


# The longest error message printed (characters): a message quoting its input is cut here.
MESSAGE_LIMIT = 2000


def _bounded(message: str) -> str:
    if len(message) <= MESSAGE_LIMIT:
        return message
    return message[:MESSAGE_LIMIT] + f"... ({len(message)} characters in all)"


def _stopped(args) -> int:
    print(_interrupted(args), file=sys.stderr)
    return interrupt.exit_code()


def _interrupted(args) -> str:
    """The line a signal prints: whether re-running resumes, if this command keeps a checkpoint."""
    what = "terminated (SIGTERM)" if interrupt.signal_number() == signal.SIGTERM else "interrupted"
    ckpt = _checkpoint_path(args) if args is not None and args.command in ("render", "reference") else None
    if ckpt is not None and ckpt.exists():
        return f"jaxmcv: {what}; re-run the same command to resume from its checkpoint {ckpt}"
    return f"jaxmcv: {what}"


def run() -> None:
    """The console script (and ``python -m jaxmcv``): `main`, then exit with its code.

    The process ends without the interpreter's finalisation (its exit hooks run first, JAX's
    among them): a signal can land in an extension's import or an XLA compile whose native threads
    then crash the finalisation (exit -11 after the one line, seen at 3 s into a render), and the
    finalisation gives SIGINT back its default action, so a Ctrl-C just after the outputs were
    written killed the process (-2) or printed a traceback from an exit hook. Until the end a
    signal exits at once with the command's code (`interrupt.after_command`): by then the line is
    printed, the checkpoint saved or the outputs written, so nothing is lost."""
    import atexit

    code = main()
    interrupt.after_command(code)
    atexit._run_exitfuncs()
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()
