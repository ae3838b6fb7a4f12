"""The `jaxmcv` command line: `jaxmcv info SCENE [--json]`."""

from __future__ import annotations

import argparse
import json
import sys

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
    from .scene import load_scene

    options = {"resolution": args.resolution} if args.resolution else {}
    scene = load_scene(args.scene, tracer=args.tracer, **options)
    summary = scene_summary(scene)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxmcv", description="Many-light direct illumination in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print a scene's counts, bounds, camera and loader warnings")
    info.add_argument("scene", help="a .pbrt/.obj/.ply/.gltf/.glb path, or a built-in such as "
                                    "cornell-box, cornell-box:lights=1494, veach-mis, lit-plane:lights=1000")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.add_argument("--resolution", type=parse_resolution, help="override the resolution, WxH")
    info.add_argument("--tracer", choices=("jax", "embree"), default="jax")
    info.set_defaults(run=_cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (SceneError, RenderError) as e:
        print(f"jaxmcv: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
