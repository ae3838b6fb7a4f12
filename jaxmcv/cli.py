"""The `jaxmcv` command line: info, render, reference, demo."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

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
    kinds = {0: "diffuse", 1: "conductor", 2: "coateddiffuse", 3: "dielectric"}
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
        "materials": [{"name": n, "kind": kinds[int(k)]}
                      for n, k in zip(scene.materials.names, np.asarray(scene.materials.kind))],
        "bounds": {"min": list(scene.info.bounds[0]), "max": list(scene.info.bounds[1])},
        "camera": {"eye": M[:3, 3].tolist(), "forward": M[:3, 2].tolist(), "up": M[:3, 1].tolist(),
                   "fov_deg": float(2 * np.degrees(np.arctan(float(cam.tan_half_fov)))),
                   "resolution": list(cam.resolution)},
        "tracer": scene.tracer,
        "warnings": list(scene.info.warnings),
    }


def _print_summary(s: dict) -> None:
    print(f"scene      {s['name']}  ({s['source']})")
    print(f"triangles  {s['triangles']}" + (f"  + {s['analytic_shapes']} analytic shapes" if s["analytic_shapes"] else ""))
    if s["lights"]:
        k = s["lights_by_kind"]
        print(f"lights     {s['lights']}  (triangles {k['triangle']}, spheres {k['sphere']}, disks {k['disk']}; "
              f"total power {s['total_light_power']:.4g})")
    else:
        print("lights     0  -- this scene has no lights: it loads, but rendering it is an error")
    print(f"materials  {len(s['materials'])}  " + ", ".join(f"{m['name'] or '?'}:{m['kind']}" for m in s["materials"]))
    b = s["bounds"]
    print("bounds     min (" + ", ".join(f"{v:.4g}" for v in b["min"]) + ")  max ("
          + ", ".join(f"{v:.4g}" for v in b["max"]) + ")")
    c = s["camera"]
    fmt = lambda v: "(" + ", ".join(f"{x:.4g}" for x in v) + ")"  # noqa: E731
    print(f"camera     eye {fmt(c['eye'])}  forward {fmt(c['forward'])}  up {fmt(c['up'])}  "
          f"fov {c['fov_deg']:.4g} deg  {c['resolution'][0]}x{c['resolution'][1]}")
    for w in s["warnings"]:
        print(f"warning    {w}")


def _cmd_info(args) -> int:
    scene = _load(args)
    summary = scene_summary(scene)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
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


def _positive(kind):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        if not value > 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return value

    return parse


def make_estimator(args):
    """The estimator named on the command line, with its options."""
    from .estimators._mc import MC
    from .estimators._rmc import RMC

    if args.estimator == "mc":
        return MC(light_sampler=args.light_sampler, sampler=args.sampler, mis=args.mis)
    if args.mis != "none":
        raise SceneError("--mis", f"MIS is only available with --estimator mc, not {args.estimator}")
    if args.estimator == "rmc":
        return RMC(order=args.order, solver=args.solver, lr=args.lr, passes=args.passes,
                   alpha="optimal" if args.alpha == "optimal" else float(args.alpha),
                   light_sampler=args.light_sampler, sampler=args.sampler)
    raise SceneError("--estimator", f"unknown estimator {args.estimator!r}; expected one of: mc, rmc")


def _load(args):
    from .scene import load_scene

    options = {"resolution": args.resolution} if args.resolution else {}
    camera = None
    if getattr(args, "look_at", None):
        camera = dict(args.look_at, **({"fov": args.fov} if args.fov else {}))
    elif getattr(args, "fov", None):
        raise SceneError("--fov", "--fov needs --look-at (it sets the camera of OBJ, PLY and glTF scenes)")
    return load_scene(args.scene, camera=camera, tracer=args.tracer, **options)


def _outputs(out: str):
    path = Path(out)
    if path.suffix.lower() != ".exr":
        raise SceneError("--out", f"expected a path ending in .exr, got {out!r}")
    return path, path.with_suffix(".png"), path.with_suffix(".json")


def _sidecar(args, scene, estimator, report) -> dict:
    import dataclasses

    import jax

    config = {f.name: getattr(estimator, f.name) for f in dataclasses.fields(estimator)}
    return {
        "scene": args.scene, "resolution": list(scene.resolution), "estimator": type(estimator).__name__,
        "estimator_config": config, "spp": report.spp, "passes": report.passes, "seed": args.seed,
        "render_seconds": report.seconds, "compile_seconds": report.compile_seconds,
        "jax_version": jax.__version__, "device": str(jax.devices()[0]), "tracer": scene.tracer,
        "samples_per_second": report.spp * scene.resolution[0] * scene.resolution[1] / max(report.seconds, 1e-9),
        "mean_rgb": [float(x) for x in report.rgb.reshape(-1, 3).mean(0)],
    }


def _write_outputs(args, scene, estimator, report):
    from . import io

    exr, png, sidecar = _outputs(args.out)
    io.write_exr(exr, report.rgb, channels={"variance": report.variance.mean(axis=-1)})
    io.write_png(png, report.rgb)
    io.write_json(sidecar, _sidecar(args, scene, estimator, report))
    print(f"wrote {exr}, {png}, {sidecar}: {report.spp} spp in {report.seconds:.2f} s "
          f"(+ {report.compile_seconds:.1f} s compile)")


def _cmd_render(args) -> int:
    import jax

    from .progressive import render_passes

    _outputs(args.out)  # fail before rendering, not after
    scene = _load(args)
    estimator = make_estimator(args)
    report = render_passes(scene, estimator, key=jax.random.key(args.seed), spp=args.spp, seconds=args.time,
                           progress=not args.quiet)
    _write_outputs(args, scene, estimator, report)
    return 0


def _cmd_reference(args) -> int:
    import jax

    from .progressive import render_reference

    exr, _, _ = _outputs(args.out)
    scene = _load(args)
    estimator = make_estimator(args)
    config = {"scene": args.scene, "resolution": scene.resolution, "estimator": repr(estimator),
              "seed": args.seed, "spp": args.spp}
    report = render_reference(scene, estimator, key=jax.random.key(args.seed), spp=args.spp, out=exr,
                              config=config, progress=not args.quiet)
    _write_outputs(args, scene, estimator, report)
    Path(str(exr) + ".partial.npz").unlink()  # the reference is written: the checkpoint is done with
    return 0


def _cmd_demo(args) -> int:
    from pathlib import Path

    from .demo import run_demo

    cache = None if args.no_compile_cache else Path(args.out) / "cache" / "xla"
    run_demo(args.out, seconds_per_estimator=args.seconds, resolution=args.resolution, progress=not args.quiet,
             reference_spp=args.reference_spp, compile_cache=cache)
    return 0


def _add_scene_args(p, look_at: bool = True):
    p.add_argument("scene", help="a .pbrt/.obj/.ply/.gltf/.glb path, or a built-in such as "
                                 "cornell-box, cornell-box:lights=1494, veach-mis, lit-plane:lights=1000")
    p.add_argument("--resolution", type=parse_resolution, help="override the resolution, WxH")
    p.add_argument("--tracer", choices=("jax", "embree"), default="jax")
    if look_at:
        p.add_argument("--look-at", type=parse_look_at, metavar="ex,ey,ez,tx,ty,tz,ux,uy,uz",
                       help="camera for OBJ, PLY and glTF scenes (right-handed look-at)")
        p.add_argument("--fov", type=_positive(float), help="field of view in degrees (shorter axis), with --look-at")


def _add_estimator_args(p):
    p.add_argument("--estimator", default="mc", choices=("mc", "rmc"),
                   help="mc: plain Monte Carlo (default); rmc: regression MC (Salaün et al. 2022)")
    p.add_argument("--order", type=int, default=1, help="rmc: polynomial order (default 1)")
    p.add_argument("--solver", choices=("ls", "sgd"), default="ls", help="rmc: direct least squares or SGD")
    p.add_argument("--lr", type=_positive(float), default=0.01, help="rmc --solver sgd: learning rate")
    p.add_argument("--passes", type=_positive(int), default=1, help="rmc --solver sgd: passes over the samples")
    p.add_argument("--alpha", default="1", help="rmc: control-variate weight, a number or 'optimal'")
    p.add_argument("--light-sampler", choices=("uniform", "power", "tree"), default="power")
    p.add_argument("--sampler", choices=("independent", "stratified"), default="independent")
    p.add_argument("--mis", choices=("none", "balance", "power"), default="none",
                   help="combine light sampling with BSDF sampling")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output PATH.exr; PATH.png and PATH.json are written beside it")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxmcv", description="Many-light direct illumination in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print a scene's counts, bounds, camera and loader warnings")
    _add_scene_args(info, look_at=False)
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.set_defaults(run=_cmd_info)

    rend = sub.add_parser("render", help="render an image: EXR, PNG preview and JSON sidecar")
    _add_scene_args(rend)
    _add_estimator_args(rend)
    budget = rend.add_mutually_exclusive_group(required=True)
    budget.add_argument("--spp", type=_positive(int), help="samples per pixel")
    budget.add_argument("--time", type=_positive(float), metavar="SECONDS", help="render for this long (equal time)")
    rend.set_defaults(run=_cmd_render)

    ref = sub.add_parser("reference", help="a high-spp reference in chunks, resumable after an interruption")
    _add_scene_args(ref)
    _add_estimator_args(ref)
    ref.add_argument("--spp", type=_positive(int), required=True)
    ref.set_defaults(run=_cmd_reference)

    from . import demo as _demo

    dem = sub.add_parser("demo", help="every estimator on a many-light Cornell box at equal render time: "
                                      "a relMSE/efficiency table, images and results.json")
    dem.add_argument("--out", default="jaxmcv-demo", metavar="DIR",
                     help="output folder (default jaxmcv-demo); the reference is cached in DIR/cache")
    dem.add_argument("--seconds", type=_positive(float), default=_demo.DEFAULT_SECONDS,
                     help=f"render time per estimator, compilation excluded (default {_demo.DEFAULT_SECONDS:g})")
    dem.add_argument("--resolution", type=parse_resolution, default=_demo.DEFAULT_RESOLUTION,
                     help="WxH (default {}x{})".format(*_demo.DEFAULT_RESOLUTION))
    dem.add_argument("--reference-spp", type=_positive(int), default=_demo.DEFAULT_REFERENCE_SPP,
                     help=f"samples per pixel of the MC-tree reference (default {_demo.DEFAULT_REFERENCE_SPP})")
    dem.add_argument("--no-compile-cache", action="store_true",
                     help="do not keep compiled programs in DIR/cache/xla (JAX's persistent compilation cache)")
    dem.add_argument("--quiet", action="store_true", help="no progress bars or step messages")
    dem.set_defaults(run=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (SceneError, RenderError, ValueError) as e:
        print(f"jaxmcv: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
