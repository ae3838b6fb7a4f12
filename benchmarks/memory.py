"""Peak memory of a render: bounded by the tile's working set and the per-pixel state (issue 18).

For MC tree, RMC and MCV (prepared, as the CLI does) on cornell-box:lights=40 at 256², 1024² and
4096², one pass of 8 spp through `jaxmcv.render_passes` (the CLI's path, default tile, default
memory budget of half the machine), each in a fresh process: the state's bytes (per pixel), the
largest program working set XLA reports, their sum (what `Passes` checks against the budget), the
process's peak resident memory (`ru_maxrss`, which also counts JAX, the scene and the compiler),
and the time; or the refusal, which gives the estimate before anything is compiled or rendered.

    python benchmarks/memory.py            # the run in RESULTS.md
    python benchmarks/memory.py --quick    # 64² and 256², nothing written
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import _common as C  # noqa: E402  (puts the repository on sys.path)

SECTION = "## Memory of a render (benchmarks/memory.py)"
SCENE, SPP = "cornell-box:lights=40", 8
ESTIMATORS = {"MC tree": "jaxmcv.MC(light_sampler='tree')", "RMC": "jaxmcv.RMC(order=1)", "MCV": "jaxmcv.MCV()"}

_CHILD = r"""
import json, resource, sys, time
import jax, jaxmcv
from jaxmcv.progressive import Passes, refuse_early
est_src, n = sys.argv[1], int(sys.argv[2])
t0 = time.perf_counter()
scene = jaxmcv.load_scene({scene!r}, resolution=(n, n))
est = eval(est_src)
try:
    refuse_early(est, scene)   # as the CLI does: refused before the long pre-pass if it cannot fit
    est = est.prepare(scene) if hasattr(est, "prepare") else est
    prog = Passes(scene, est, pass_spp={spp})
    rep = jaxmcv.render_passes(scene, est, key=jax.random.key(0), spp={spp}, pass_spp={spp}, progress=False,
                               programs=prog)
    out = dict(state=prog.state_bytes, work=prog.work_bytes, tile=prog.tile, seconds=rep.seconds,
               compile=prog.compile_seconds)
except jaxmcv.RenderError as e:
    out = dict(refused=str(e))
out["rss"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
out["wall"] = time.perf_counter() - t0
print("RESULT " + json.dumps(out))
"""


def _mb(b: float) -> str:
    return f"{b / 2**20:,.0f}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="64² and 256², nothing written")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per configuration (default 600)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    sizes = (64, 256) if args.quick else (256, 1024, 4096)
    head = C.header([f"- {SCENE}, one pass of {SPP} spp through render_passes (default tile and budget), tracer jax; "
                     "each configuration in a fresh process"])
    print("\n".join(head), flush=True)
    child = _CHILD.format(scene=SCENE, spp=SPP)
    rows = []
    for label, src in ESTIMATORS.items():
        for n in sizes:
            try:
                r = subprocess.run([sys.executable, "-c", child, src, str(n)], capture_output=True, text=True,
                                   timeout=args.timeout)
            except subprocess.TimeoutExpired:
                rows.append([label, f"{n}²", f"stopped after {args.timeout:.0f} s (MCV: in its cluster pre-pass)"]
                            + [""] * 6)
                print(rows[-1], flush=True)
                continue
            line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
            if not line:
                rows.append([label, f"{n}²", "failed: " + r.stderr.strip().splitlines()[-1][:120]] + [""] * 6)
            else:
                d = json.loads(line[-1][7:])
                if "refused" in d:
                    rows.append([label, f"{n}²", "refused: " + d["refused"].split(": lower")[0], "", "", "", "",
                                 _mb(d["rss"]), f"{d['wall']:.0f}"])
                else:
                    rows.append([label, f"{n}²", f"{d['state'] / n / n:.0f}", _mb(d["state"]), _mb(d["work"]),
                                 str(d["tile"]), _mb(d["state"] + d["work"]), _mb(d["rss"]), f"{d['wall']:.0f}"])
            print(rows[-1], flush=True)
    out = C.markdown_table(["estimator", "image", "state B/pixel", "state MB", "working set MB", "tile",
                            "state + working set MB", "peak RSS MB", "wall s"], rows)
    write = args.write if args.write is not None else not args.quick
    C.finish("memory.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
