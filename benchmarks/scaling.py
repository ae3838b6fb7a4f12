"""How a sample's cost grows with the lights and with the triangles (issue 18).

Lights: lit-plane:lights=N (the paper's Fig. 2 scene: a diffuse square under N small lights), N =
1 .. 10^5, MC tree and MCV (prepared). Triangles: cornell-box with an icosphere of T triangles
inside it (trimesh.creation.icosphere, T = 20 · 4^k), MC tree. Every render is the call users make,
`jaxmcv.compile_render(...)` then its compiled function: 32x32, 32 spp, tracer jax, ns per sample
= median of 3 render times / (pixels · spp), compilation and the host build (light tree, BVH)
timed apart. Strong scaling over devices: benchmarks/devices.py.

    python benchmarks/scaling.py            # the run in RESULTS.md
    python benchmarks/scaling.py --quick    # the small end of each sweep, nothing written
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402
from jaxmcv.scene import RawMesh, build_scene, load_raw  # noqa: E402

SECTION = "## Cost per sample against lights and triangles (benchmarks/scaling.py)"
RES, SPP, REPS = (32, 32), 32, 3


def _ns_per_sample(scene, est) -> tuple[float, float]:
    """(ns per sample, compile seconds) of `est` on `scene`."""
    seconds, compile_s = C.render_seconds(scene, est, spp=SPP, reps=REPS)
    return seconds / (RES[0] * RES[1] * SPP) * 1e9, compile_s


def with_sphere(k: int):
    """cornell-box with an icosphere of 20 · 4^k triangles in its middle (host build timed)."""
    raw = load_raw("cornell-box")
    s = trimesh.creation.icosphere(subdivisions=k, radius=0.25)
    raw.meshes.append(RawMesh(positions=np.asarray(s.vertices) + [0.0, 0.5, 0.0], indices=np.asarray(s.faces),
                              material=raw.meshes[0].material, source=f"icosphere({k})"))
    t = time.perf_counter()
    scene = build_scene(raw, resolution=RES)
    return scene, time.perf_counter() - t


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    head = C.header([f"- {RES[0]}x{RES[1]}, {SPP} spp, tracer jax; ns per sample = median of {REPS} renders / "
                     "(pixels x spp)"])
    print("\n".join(head), flush=True)
    lights = (1, 100) if args.quick else (1, 10, 100, 1000, 10_000, 100_000)
    rows_l = []
    for n in lights:
        t = time.perf_counter()
        scene = jaxmcv.load_scene(f"lit-plane:lights={n}", resolution=RES)
        build = time.perf_counter() - t
        mc, mc_c = _ns_per_sample(scene, jaxmcv.MC(light_sampler="tree", sampler="independent"))
        mcv_est = jaxmcv.MCV(sampler="independent").prepare(scene)
        mcv, mcv_c = _ns_per_sample(scene, mcv_est)
        rows_l.append([f"{n:,}", f"{build:.2f}", f"{mc:.0f}", f"{mc_c:.1f}", f"{mcv:.0f}", f"{mcv_c:.1f}",
                       f"{mcv / mc:.2f}"])
        print(rows_l[-1], flush=True)
    subdiv = (1, 3) if args.quick else (1, 3, 5, 7, 8, 9)
    rows_t = []
    for k in subdiv:
        scene, build = with_sphere(k)
        mc, mc_c = _ns_per_sample(scene, jaxmcv.MC(light_sampler="tree", sampler="independent"))
        rows_t.append([f"{scene.num_triangles:,}", f"{build:.2f}", f"{mc:.0f}", f"{mc_c:.1f}"])
        print(rows_t[-1], flush=True)
    out = (["### Lights (lit-plane)", ""]
           + C.markdown_table(["lights", "load + build (s)", "MC tree ns/sample", "compile (s)", "MCV ns/sample",
                               "compile (s)", "MCV / MC"], rows_l)
           + ["", "### Triangles (cornell-box + an icosphere)", ""]
           + C.markdown_table(["triangles", "build (s)", "MC tree ns/sample", "compile (s)"], rows_t))
    write = args.write if args.write is not None else not args.quick
    C.finish("scaling.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
