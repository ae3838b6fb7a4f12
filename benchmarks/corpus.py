"""The pbrt-v4 corpus (../shared/scenes/corpus, Bitterli's conversions): what each scene holds, how
long it takes to load, and what a render costs, through the calls users make.

Per scene: triangles, lights by kind, loader warnings (folded as `jaxmcv info` prints them), the
time of `jaxmcv.scene.load_raw` (parsing, PLY and image reading), of `build_scene` (validation,
the light tree and the BVH) and of the BVH build alone, and the render time of MC tree and MCV at
64x64, 64 spp (`jaxmcv.compile_render`, the program `jaxmcv.render` runs; median of 3 runs after
compiling and one untimed run; tracer embree). MCV gives each infinite, distant, point or spot
light a cluster of its own. A scene whose file names an image that is not shipped is refused; the table says so.

    python benchmarks/corpus.py            # the run in RESULTS.md
    python benchmarks/corpus.py --quick    # one scene, nothing written
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.errors import RenderError, SceneError  # noqa: E402
from jaxmcv.geometry import build_bvh  # noqa: E402
from jaxmcv.scene import build_scene, load_raw  # noqa: E402
from jaxmcv.scene._load import group_warnings  # noqa: E402

SECTION = "## The pbrt-v4 corpus: load and render (benchmarks/corpus.py)"
CORPUS = C.SCENES_DIR / "corpus"
RES, SPP = (64, 64), 64


def _render_ms(scene, est) -> str:
    try:
        seconds, _ = C.render_seconds(scene, est.prepare(scene), spp=SPP, reps=3)
    except RenderError as e:
        return f"error: {e}"
    return f"{1e3 * seconds:.0f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="one scene, nothing written")
    ap.add_argument("--tracer", default="embree")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    head = C.header([f"- every scene of {CORPUS} at {RES[0]}x{RES[1]}, {SPP} spp, tracer {args.tracer}"])
    print("\n".join(head), flush=True)
    paths = sorted(CORPUS.glob("*/pbrt-v4/scene-v4.pbrt"))[:1 if args.quick else None]
    rows = []
    for path in paths:
        name = path.parent.parent.name
        t0 = time.perf_counter()
        try:
            raw = load_raw(path, resolution=RES)
        except SceneError as e:
            why = str(e).split(": ", 2)[-1].replace(str(path.parent) + "/", "")
            rows.append([name, "–", "–", "–", why, "–", "–", "–", "–", "–"])
            print("  " + " | ".join(rows[-1]), flush=True)
            continue
        t_raw = time.perf_counter() - t0
        t0 = time.perf_counter()
        scene = build_scene(raw, resolution=RES, tracer=args.tracer)
        t_build = time.perf_counter() - t0
        tri = np.asarray(scene.vertices, np.float32)
        t0 = time.perf_counter()
        build_bvh(tri)
        t_bvh = time.perf_counter() - t0
        ex = scene.extra_lights
        kinds = [f"area {scene.num_lights}"] if scene.num_lights else []
        if ex is not None:
            kinds += [f"infinite ({ex.environment.resolution}²)" if n == "infinite" else f"{n} {c}"
                      for n, c in ex.by_kind().items()]
        rows.append([name, f"{scene.num_triangles:,}", ", ".join(kinds) or "none", str(len(group_warnings(scene.info.warnings))),
                     "", f"{t_raw:.2f}", f"{t_build:.2f}", f"{t_bvh:.2f}",
                     _render_ms(scene, jaxmcv.MC(light_sampler="tree", sampler="independent")), _render_ms(scene, jaxmcv.MCV(sampler="independent"))])
        print("  " + " | ".join(rows[-1]), flush=True)
        C.release()
    out = ["### Corpus scenes", "",
           "load: `load_raw` (s); build: `build_scene` (s, BVH included); BVH: `build_bvh` alone (s); "
           "renders: ms per render after compiling and one untimed run (median of 3).", ""] + \
        C.markdown_table(["scene", "triangles", "lights", "warnings", "refused", "load (s)", "build (s)", "BVH (s)",
                          f"MC tree {SPP} spp (ms)", f"MCV {SPP} spp (ms)"], rows) + [""]
    C.finish("corpus.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
