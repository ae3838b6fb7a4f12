"""Throughput and MCV's overhead on whatever accelerator JAX finds (issue 18).

On the default backend (a GPU where `jax[cuda12]` is installed, the `cuda` extra), with the JAX
tracer (Embree is CPU-only): samples per second of MC power and MC tree (light sampling only) and
of MCV, stratified, on cornell-box:lights=1494 at 256x256, 64 spp, through `jaxmcv.compile_render`
(median of 5 renders after compiling; compile timed apart), and MCV's time per spp over MC tree's
(benchmarks/mcv.py's ratio). Without an accelerator it says so and writes nothing.

    python benchmarks/gpu.py            # writes its RESULTS.md section on an accelerator
    python benchmarks/gpu.py --quick    # 64x64, nothing written
"""

from __future__ import annotations

import argparse
import sys
import time

import jax

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402

SECTION = "## Accelerator throughput (benchmarks/gpu.py)"
SPEC, SPP, REPS = "cornell-box:lights=1494", 64, 5


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    args = ap.parse_args(argv)
    if jax.default_backend() == "cpu":
        print("benchmarks/gpu.py: skipped, no accelerator (jax.default_backend() is 'cpu'; on a GPU machine "
              "install the cuda extra: pip install -e '.[cuda]')")
        return 0
    t_start = time.perf_counter()
    res = (64, 64) if args.quick else (256, 256)
    head = C.header([f"- {SPEC} at {res[0]}x{res[1]}, {SPP} spp, tracer jax, on {jax.devices()[0].device_kind}; "
                     f"median of {REPS} renders"])
    print("\n".join(head), flush=True)
    scene = jaxmcv.load_scene(SPEC, resolution=res, tracer="jax")
    ests = {"MC power": jaxmcv.MC(light_sampler="power", sampler="independent"),
            "MC tree strat.": jaxmcv.MC(light_sampler="tree", sampler="stratified"),
            "MCV strat.": jaxmcv.MCV(sampler="stratified").prepare(scene)}
    rows, ms = [], {}
    for label, est in ests.items():
        seconds, compile_s = C.render_seconds(scene, est, spp=SPP, reps=REPS)
        ms[label] = seconds * 1e3
        rows.append([label, f"{compile_s:.1f}", f"{ms[label]:.1f}", f"{res[0] * res[1] * SPP / ms[label] / 1e3:.2f}"])
        print(rows[-1], flush=True)
    out = C.markdown_table(["estimator", "compile (s)", "ms per render", "M samples/s"], rows)
    out += ["", f"MCV strat. ÷ MC tree strat. per render: {ms['MCV strat.'] / ms['MC tree strat.']:.2f} "
                "(the throughput issue's goal: ≤ 1.25)"]
    write = args.write if args.write is not None else not args.quick
    C.finish("gpu.py", argv, SECTION, head, out, t_start, write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
