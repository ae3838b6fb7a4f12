"""jaxmcv against Mitsuba 3 at equal time on a many-light scene: relMSE after 20 s.

Question (issue 15): on cornell-box:lights=1494, how does Mitsuba 3's `direct` integrator (light
samples only, as jaxmcv's estimators here; independent and multijitter samplers) compare with
jaxmcv's MC tree and MCV, both with the stratified sampler, at the same wall time? Goal: MCV at
least 3x better than Mitsuba direct.

The Mitsuba scene is Bitterli's ../shared/scenes/cornell-box/mitsuba-3/scene_v3.xml (the same box
as jaxmcv's built-in, benchmarks/vs_mitsuba.py checks that) with its light replaced by the
built-in's 1494 triangle emitters (`jaxmcv.scene._builtins.cornell_emitters`, seed 0), one OBJ and
one area emitter each, a box pixel filter and `direct` with emitter_samples=1, bsdf_samples=0.
Mitsuba picks an emitter uniformly (its default sampling weights); a row with sampling_weight set
to each emitter's power is shown too. jaxmcv renders through `render_passes(seconds=)`, the CLI's
`--time` path, tracer=embree. Mitsuba renders in calls of at most `--chunk` spp (1024) with new
seeds, the last one sized to end at the budget from the cost of a call measured beforehand (the
llvm variant spends a fixed fraction of a second per call, more than a 16-spp call's samples);
their spp-weighted mean is its image (its first call, which compiles or loads Dr.Jit's kernels,
is warmed up before). The reference is jaxmcv MC tree at 8192 spp (benchmarks/_common);
the two renderers' image means are compared against it first (z from the renders' spread).

    python benchmarks/vs_mitsuba_many.py            # the run in RESULTS.md
    python benchmarks/vs_mitsuba_many.py --quick    # smoke run: 16x16, 2 s, nothing written
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import _common as C  # noqa: E402  (puts the repository on sys.path)
import vs_mitsuba as V  # noqa: E402

import jaxmcv  # noqa: E402
from jaxmcv.scene._builtins import cornell_emitters  # noqa: E402

SECTION = "## Mitsuba 3 at equal time on 1494 lights (benchmarks/vs_mitsuba_many.py)"
SPEC, N_LIGHTS = "cornell-box:lights=1494", 1494


def mitsuba_many_xml(folder: Path, sampler: str, weighted: bool) -> str:
    """scene_v3.xml with the quad light replaced by the built-in's emitters (OBJ files in folder)."""
    tris, L = cornell_emitters(N_LIGHTS, 0)
    power = np.pi * L.mean(axis=1) * 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    shapes = []
    for i, (t, l) in enumerate(zip(tris, L)):
        f = folder / f"e{i}.obj"
        if not f.exists():
            f.write_text("".join(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in t) + "f 1 2 3\n")
        w = f'<float name="sampling_weight" value="{power[i]:.9g}"/>' if weighted else ""
        shapes.append(f'<shape type="obj"><string name="filename" value="{f}"/><boolean name="face_normals" '
                      f'value="true"/><ref id="LightBSDF"/><emitter type="area"><rgb name="radiance" '
                      f'value="{l[0]:.9g}, {l[1]:.9g}, {l[2]:.9g}"/>{w}</emitter></shape>')
    xml = V.mitsuba_xml(V.LIGHT_ONLY, "box")
    xml, n = re.subn(r'<shape type="rectangle" id="Light">.*?</shape>', "\n".join(shapes), xml, flags=re.S)
    if n != 1:
        raise SystemExit(f"{V.MITSUBA_XML}: expected one Light shape, found {n}")
    xml, n = re.subn(r'<sampler type="independent">', f'<sampler type="{sampler}">', xml)
    if n != 1:
        raise SystemExit(f"{V.MITSUBA_XML}: expected one independent sampler, found {n}")
    return xml


def mitsuba_rate(scene, seed: int) -> tuple[float, float]:
    """(seconds per call, seconds per spp) of a warm `mi.render` of `scene`, from a call at 16 and
    one at 256 spp. The llvm variant spends a fixed fraction of a second per call (it traces the
    scene's 1494 emitters into its kernel each time), so its renders are sized from this."""
    import mitsuba as mi

    t = {}
    for spp in (16, 256):
        t0 = time.perf_counter()
        np.asarray(mi.render(scene, spp=spp, seed=seed + spp))
        t[spp] = time.perf_counter() - t0
    per_spp = max((t[256] - t[16]) / 240, 1e-9)
    return max(t[16] - 16 * per_spp, 0.0), per_spp


def mitsuba_equal_time(scene, seconds: float, chunk: int, seed0: int, rate: tuple[float, float]):
    """(image, spp, seconds spent): calls of at most `chunk` spp with new seeds, the last sized by
    `rate` to end at `seconds`, averaged by their spp."""
    import mitsuba as mi

    per_call, per_spp = rate
    acc, n, spp, t0 = 0.0, 0, 0, time.perf_counter()
    while True:
        fits = int((seconds - (time.perf_counter() - t0) - per_call) / per_spp)
        c = min(chunk, max(fits, 1 if n == 0 else 0))
        if c < 1:
            break
        acc = acc + c * np.array(mi.render(scene, spp=c, seed=seed0 + n), dtype=np.float64)
        n, spp = n + 1, spp + c
    return acc / spp, spp, time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: 16x16, 2 s, 1 round, small reference")
    ap.add_argument("--seconds", type=float, default=20.0, help="the time budget per render (default 20)")
    ap.add_argument("--rounds", type=int, default=3, help="renders per configuration, interleaved (default 3)")
    ap.add_argument("--resolution", type=int, default=128, help="square image side (default 128)")
    ap.add_argument("--chunk", type=int, default=1024, help="Mitsuba's most spp per call (default 1024)")
    C.add_common_args(ap)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, seconds, rounds = (16, 2.0, 1) if args.quick else (args.resolution, args.seconds, args.rounds)
    ref_spp = 512 if args.quick else 8192
    variant, notes = V.pick_variant()  # before Dr.Jit starts: it may set DRJIT_LIBLLVM_PATH
    import drjit as dr
    import mitsuba as mi

    head = C.header([f"- Mitsuba {mi.__version__} (Dr.Jit {dr.__version__}), variant **{variant}**, "
                     f"{dr.thread_count() if variant.startswith('llvm') else 'n/a'} Dr.Jit threads" + "".join(f"; {x}" for x in notes),
                     f"- {SPEC} at {res}x{res}, {seconds:g} s per render, {rounds} rounds, tracer=embree, light samples only"])
    print("\n".join(head), flush=True)
    scene = jaxmcv.load_scene(SPEC, resolution=(res, res), tracer=args.tracer)
    ref = C.reference(SPEC, scene, ref_spp, args.seed, reuse_stale=args.reuse_stale_reference)
    print(ref.describe(SPEC), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        mts, rates = {}, {}
        for name, sampler, weighted in (("Mitsuba direct, independent", "independent", False),
                                        ("Mitsuba direct, multijitter", "multijitter", False),
                                        ("Mitsuba direct, multijitter, power weights", "multijitter", True)):
            t = time.perf_counter()
            sc = mi.load_string(mitsuba_many_xml(Path(tmp), sampler, weighted), resx=res, resy=res, spp=1)
            mi.render(sc, spp=16, seed=0)   # compile or load the kernels
            mts[name], rates[name] = sc, mitsuba_rate(sc, 1)
            print(f"  {name}: loaded and warmed up in {time.perf_counter() - t:.1f} s; a call costs "
                  f"{rates[name][0]:.2f} s + {1e3 * rates[name][1]:.2f} ms per spp", flush=True)
        est = {"jaxmcv MC tree strat.": jaxmcv.MC(light_sampler="tree", sampler="stratified"),
               "jaxmcv MCV strat.": jaxmcv.MCV(sampler="stratified").prepare(scene)}
        from jaxmcv.progressive import Passes, render_passes
        progs = {name: Passes(scene, e, pass_spp=32) for name, e in est.items()}   # compiled once
        for name, e in est.items():   # warm up outside the timed renders
            render_passes(scene, e, key=jax.random.key(99), spp=32, pass_spp=32, progress=False, programs=progs[name])
        names = list(mts) + list(est)
        out = {k: [] for k in names}
        for r, order in C.rotations(names, rounds):
            for name in order:
                if name in mts:
                    img, spp, spent = mitsuba_equal_time(mts[name], seconds, args.chunk, 1000 * (r + 1), rates[name])
                else:
                    rep = render_passes(scene, est[name], key=jax.random.key(r + 1), seconds=seconds, pass_spp=32,
                                        progress=False, programs=progs[name])
                    img, spp, spent = np.asarray(rep.rgb, np.float64), rep.spp, rep.seconds
                out[name].append((C.error(img, ref), spp, spent, img.mean(axis=(0, 1))))
                print(f"  round {r}: {name}: relMSE {out[name][-1][0]:.3e} at {spp} spp in {spent:.1f} s", flush=True)
    base = "Mitsuba direct, independent"
    base_err = np.median([x[0] for x in out[base]])
    rows = []
    ref_mean = ref.rgb.reshape(-1, 3).mean(axis=0)
    for name in names:
        errs = [x[0] for x in out[name]]
        means = np.array([x[3] for x in out[name]])
        rel = (means.mean(axis=0) - ref_mean) / ref_mean
        gain = C.above_floor(base_err, ref.floor) / C.above_floor(np.median(errs), ref.floor)
        rows.append([name, C.e3(float(np.median(errs))), f"{np.median([x[1] for x in out[name]]):.0f}",
                     f"{np.median([x[2] for x in out[name]]):.1f}", " / ".join(f"{100 * x:+.2f}%" for x in rel),
                     C.ratio(gain)])
    lines = ["### relMSE at equal time", "",
             f"Median over {rounds} renders of relMSE (reference noise floor {ref.floor:.2e} included) at {seconds:g} s; "
             "spp: reached; mean vs reference: the renders' mean image mean against the reference's, per channel; "
             f"gain: ({base}'s relMSE − floor) / (the row's − floor), > 1 better than Mitsuba direct.", ""]
    lines += C.markdown_table(["renderer", "relMSE", "spp", "seconds", "mean vs reference (R / G / B)",
                               f"gain vs {base}"], rows)
    C.finish("vs_mitsuba_many.py", argv, SECTION, head + [ref.describe(SPEC)], lines, t_start, write)


if __name__ == "__main__":
    main()
