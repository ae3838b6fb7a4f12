"""Which tracer to render with through the CLI: `jaxmcv render --time T` with ``--tracer jax`` and
``--tracer embree``, warm persistent compilation cache, fresh processes.

Question: Embree casts rays faster on the CPU, but its render programs hold host callbacks, which
JAX's persistent cache cannot keep, so every process compiles them again, while the JAX tracer's
programs load from the cache. From how many spp does Embree pay off?

Per tracer and estimator: one untimed `jaxmcv render --spp 32` fills the cache, then one
`jaxmcv render --time T` reports its spp, render seconds and compile seconds (the JSON sidecar:
what the CLI prints), and the process's wall time (start-up, scene build, MCV's pre-pass
included). Break-even: the spp at which the two tracers' processes take equally long, with
overhead = process − render seconds (compile, pre-pass, start-up): (overhead_embree −
overhead_jax) / (1 / rate_jax − 1 / rate_embree), rate = spp per render second.

    python benchmarks/tracer_choice.py            # the run in RESULTS.md
    python benchmarks/tracer_choice.py --quick    # MC tree only, 3 s, 32x32, nothing written
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as C  # noqa: E402  (puts the repository on sys.path)

SECTION = "## Which tracer through the CLI (benchmarks/tracer_choice.py)"
SCENE = "cornell-box:lights=1494"
RUNS = {"MC tree strat.": ["--light-sampler", "tree", "--sampler", "stratified"],
        "MCV strat.": ["--estimator", "mcv", "--sampler", "stratified"]}
TRACERS = ("jax", "embree")


def render(out: Path, cache: Path, res: str, budget: list[str], extra: list[str]) -> dict:
    """One `jaxmcv render` in a fresh process: its sidecar's spp, seconds and compile seconds, and
    the process's wall time."""
    args = [sys.executable, "-m", "jaxmcv", "render", SCENE, "--resolution", res, *budget, "--out", str(out),
            "--quiet", "--compile-cache", str(cache), *extra]
    t = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, timeout=1800, cwd=C.REPO,
                       env={**os.environ, "PYTHONPATH": str(C.REPO)})
    wall = time.perf_counter() - t
    if r.returncode:
        raise SystemExit(f"{' '.join(args)} failed:\n{r.stderr}")
    side = json.loads(out.with_suffix(".json").read_text())
    return dict(spp=int(side["spp"]), seconds=float(side["render_seconds"]), compile=float(side["compile_seconds"]), wall=wall)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="MC tree only, 3 s at 32x32, nothing written")
    ap.add_argument("--seconds", type=float, default=20.0, help="--time of the measured renders (default 20)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    res, seconds = ("32x32", 3.0) if args.quick else ("128x128", args.seconds)
    head = C.header([f"- {SCENE} at {res}, `jaxmcv render --time {seconds:g}` in fresh processes (with the XLA_FLAGS "
                     "above, as every benchmark), the persistent compilation cache warmed by one `--spp 32` render first"])
    print("\n".join(head), flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, extra in list(RUNS.items())[:1 if args.quick else None]:
            got = {}
            for tracer in TRACERS:
                e = extra + ["--tracer", tracer]
                render(tmp / "warm.exr", tmp / "xla", res, ["--spp", "32"], e)
                got[tracer] = g = render(tmp / "run.exr", tmp / "xla", res, ["--time", f"{seconds:g}"], e)
                rows.append([name, tracer, str(g["spp"]), f"{g['seconds']:.1f}", f"{g['compile']:.1f}",
                             f"{g['wall']:.1f}", f"{g['spp'] / g['seconds']:.1f}"])
                print("  " + " | ".join(rows[-1]), flush=True)
            j, e = got["jax"], got["embree"]
            rj, re_ = j["spp"] / j["seconds"], e["spp"] / e["seconds"]
            gap = 1 / rj - 1 / re_
            more = (e["wall"] - e["seconds"]) - (j["wall"] - j["seconds"])  # overhead: all but the render
            even = more / gap if gap > 0 else float("nan")
            rows[-1].append(f"{re_ / rj:.2f}× · break-even {even:.0f} spp")
            rows[-2].append("")
    out = ["### spp reached at equal time, and compile seconds", "",
           "spp, render s, compile s: the sidecar's (what the CLI prints as \"N spp in S s (+ C s compile)\"); process s: "
           "the whole `jaxmcv render` process; spp/s: spp over render seconds. Last column: Embree's rate over the JAX "
           "tracer's, and the spp from which Embree's whole process is the shorter (module doc).", ""]
    out += C.markdown_table(["estimator", "tracer", "spp", "render s", "compile s", "process s", "spp/s",
                             "embree ÷ jax"], rows)
    C.finish("tracer_choice.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
