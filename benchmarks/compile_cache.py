"""Cold and warm compilation through the CLI: `jaxmcv render` twice in fresh processes with one
empty persistent compilation cache (jaxmcv.compile_cache), the compile seconds each reports in its
JSON sidecar (tracing, lowering and compiling the render's programs, or loading them from the
caches: `progressive.Passes`; MCV's cluster pre-pass, `MCV.prepare`, runs before and is not in it),
and once more with --no-compile-cache.

    python benchmarks/compile_cache.py           # the run in RESULTS.md
    python benchmarks/compile_cache.py --quick   # MC only, nothing written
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

SECTION = "## Compile time through the CLI, cold and warm (benchmarks/compile_cache.py)"
RUNS = {"MC tree": ["--light-sampler", "tree"], "MCV": ["--estimator", "mcv"], "RMC": ["--estimator", "rmc"]}
SCENE = "cornell-box:lights=1494"


def render(out: Path, cache: Path | None, extra: list[str]) -> float:
    """The compile seconds of one `jaxmcv render` in a fresh process."""
    args = [sys.executable, "-m", "jaxmcv", "render", SCENE, "--resolution", "32x32", "--spp", "64",
            "--out", str(out), "--quiet", *extra]
    args += ["--no-compile-cache"] if cache is None else ["--compile-cache", str(cache)]
    r = subprocess.run(args, capture_output=True, text=True, timeout=1200, cwd=C.REPO,
                       env={**os.environ, "PYTHONPATH": str(C.REPO)})
    if r.returncode:
        raise SystemExit(f"{' '.join(args)} failed:\n{r.stderr}")
    return float(json.loads(out.with_suffix(".json").read_text())["compile_seconds"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="MC only, nothing written")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    write = args.write if args.write is not None else not args.quick
    head = C.header([f"- {SCENE} at 32x32, 64 spp, `jaxmcv render` in fresh processes, one empty cache per estimator"])
    print("\n".join(head), flush=True)
    rows = []
    for name, extra in list(RUNS.items())[:1 if args.quick else None]:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            off = render(tmp / "off.exr", None, extra)
            cold = render(tmp / "cold.exr", tmp / "xla", extra)
            warm = render(tmp / "warm.exr", tmp / "xla", extra)
            size = sum(f.stat().st_size for f in (tmp / "xla").rglob("*") if f.is_file())
        rows.append([name, f"{off:.1f}", f"{cold:.1f}", f"{warm:.1f}", f"{cold / warm:.1f}×", f"{size / 2**20:.1f}"])
        print("  " + " | ".join(rows[-1]), flush=True)
    out = ["### Compile seconds reported by `jaxmcv render`", "",
           "no cache: `--no-compile-cache`; cold: an empty `--compile-cache DIR`; warm: the same command again. "
           "The seconds are the sidecar's compile_seconds (what the CLI prints as \"+ N s compile\").", ""] + \
        C.markdown_table(["estimator", "no cache (s)", "cold (s)", "warm (s)", "cold ÷ warm", "cache (MiB)"], rows) + [""]
    C.finish("compile_cache.py", argv, SECTION, head, out, t_start, write)


if __name__ == "__main__":
    main()
