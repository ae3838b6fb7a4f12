"""Strong scaling over local devices: the same render on 1 and on N devices (issue 18).

The render a user calls, `jaxmcv.compile_render(..., devices=d)` then its compiled function (the
tiles split over d devices by `jax.shard_map`), for MC tree stratified and MCV on
cornell-box:lights=1494 at 64x64, 64 spp, tracer jax, median of 5 runs after compiling, the device
counts interleaved. On a CPU the devices are XLA host devices
(``--xla_force_host_platform_device_count=N``, set here before JAX starts), each running its share
on its own thread, so the speed-up is bounded by the free cores. Each multi-device image is checked
bit-identical to the 1-device one before timing.

    python benchmarks/devices.py               # N = 2, the run in RESULTS.md
    python benchmarks/devices.py --devices 4   # another N (on a machine with the cores for it)
    python benchmarks/devices.py --quick       # 16x16, nothing written
"""

from __future__ import annotations

import argparse
import os
import sys

_ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
_ap.add_argument("--devices", type=int, default=2, help="the largest device count (default 2)")
_ap.add_argument("--quick", action="store_true", help="16x16, nothing written")
_ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                 help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
ARGS = _ap.parse_args()
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={ARGS.devices}").strip()

import statistics  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

import _common as C  # noqa: E402  (puts the repository on sys.path)

import jaxmcv  # noqa: E402

SECTION = "## Strong scaling over devices (benchmarks/devices.py)"
SPEC, SPP, REPS = "cornell-box:lights=1494", 64, 5


def main(argv=None) -> None:
    t_start = time.perf_counter()
    res = (16, 16) if ARGS.quick else (64, 64)
    counts = sorted({1, 2, ARGS.devices} & set(range(1, len(jax.local_devices()) + 1)))
    head = C.header([f"- {SPEC} at {res[0]}x{res[1]}, {SPP} spp, tracer jax; devices {counts} "
                     f"({len(jax.local_devices())} local {jax.default_backend()} devices); median of {REPS} runs"])
    print("\n".join(head), flush=True)
    scene = jaxmcv.load_scene(SPEC, resolution=res, tracer="jax")
    ests = {"MC tree strat.": jaxmcv.MC(light_sampler="tree", sampler="stratified"),
            "MCV strat.": jaxmcv.MCV(sampler="stratified").prepare(scene)}
    rows = []
    for label, est in ests.items():
        runs, compile_s = {}, {}
        for d in counts:
            runs[d], compile_s[d] = jaxmcv.compile_render(scene, est, spp=SPP, devices=d)
        key = jax.random.key(1)
        base = np.asarray(runs[1](key).rgb)
        same = all(np.array_equal(base, np.asarray(runs[d](key).rgb)) for d in counts[1:])
        times = {d: [] for d in counts}
        for _ in range(REPS):
            for d in counts:
                t = time.perf_counter()
                jax.block_until_ready(runs[d](key).rgb)
                times[d].append(time.perf_counter() - t)
        t1 = statistics.median(times[1])
        for d in counts:
            t = statistics.median(times[d])
            rows.append([label, d, f"{compile_s[d]:.1f}", f"{t * 1e3:.0f}", f"{t1 / t:.2f}",
                         "yes" if d == 1 or same else "NO"])
            print(rows[-1], flush=True)
    out = C.markdown_table(["estimator", "devices", "compile (s)", "render (ms)", "speed-up", "same image"], rows)
    write = ARGS.write if ARGS.write is not None else not ARGS.quick
    C.finish("devices.py", sys.argv[1:] if argv is None else argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
