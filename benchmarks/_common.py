"""Shared helpers of the estimator benchmarks (light_tree.py, rmc.py): the run header, cached
references, interleaved timing, relMSE summaries, markdown tables and RESULTS.md sections.

References are MC renders at high spp, cached on disk under ``~/.cache/jaxmcv-bench`` (or
``$JAXMCV_BENCH_CACHE``), one ``.npz`` per scene, resolution, spp, seed, estimator and tracer. Each
file also records a hash of the jaxmcv sources a reference depends on (everything but the other
estimators, the CLI and the demo); a reference made by different code is rendered again unless
``reuse_stale`` is set, and the header says which was used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import hashlib
import json
import math
import os
import platform
import re
import shlex
import statistics
import sys
import time
from pathlib import Path

# A precaution (tests/conftest.py says more): XLA:CPU's multi-threaded Eigen pool can wedge a
# computation forever under load; a benchmark that runs for an hour should not. Recorded in every
# header (XLA_FLAGS).
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
from _host import cpu_model, loadavg, revision, usable_cores  # noqa: E402,F401  (re-exported)
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import jaxmcv  # noqa: E402
from jaxmcv.metrics import EPSILON, relmse  # noqa: E402
from jaxmcv import metrics as _metrics  # noqa: E402

SCENES_DIR = REPO.parent / "shared" / "scenes"
STAIRCASE = SCENES_DIR / "staircase2" / "pbrt-v4" / "scene-v4.pbrt"
CACHE = Path(os.environ.get("JAXMCV_BENCH_CACHE", Path.home() / ".cache" / "jaxmcv-bench"))
RESULTS = HERE / "RESULTS.md"
# Sources that do not change what an MC reference renders (so editing them keeps the cache).
_NOT_REFERENCE = ("jaxmcv/cli.py", "jaxmcv/demo.py", "jaxmcv/__main__.py", "jaxmcv/estimators/_rmc.py",
                  "jaxmcv/estimators/_mcv.py", "jaxmcv/estimators/_clusters.py",
                  "jaxmcv/estimators/_regression.py", "jaxmcv/estimators/_basis.py",
                  "jaxmcv/estimators/_registry.py", "jaxmcv/_argtypes.py", "jaxmcv/_sweeping.py")


# --------------------------------------------------------------------------------------------
# the header


def header(extra: list[str] = ()) -> list[str]:
    """Device, JAX version, CPU, date, revision and load: the first lines of every report."""
    import jaxlib

    return [
        f"- device: {jax.devices()} · JAX {jax.__version__} (jaxlib {jaxlib.__version__}) · "
        f"jaxmcv {jaxmcv.__version__}, {revision()}",
        f"- CPU: {cpu_model()} · {usable_cores()} usable cores · Python {platform.python_version()} · "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        f"- {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z} · load average at start (1/5/15 min): "
        f"{loadavg()} (a shared machine: other jobs run beside this one)",
        *extra,
    ]


def command(script: str, argv) -> str:
    args = list(sys.argv[1:] if argv is None else argv)
    return "python " + " ".join(shlex.quote(a) for a in [f"benchmarks/{script}"] + args)


# --------------------------------------------------------------------------------------------
# scenes and references


def scene_label(spec) -> str:
    """A short name: the built-in spec, or the scene folder's name for a file."""
    s = str(spec)
    if "/" in s:
        parts = Path(s).parts
        if "scenes" not in parts:
            return Path(s).stem
        i = parts.index("scenes") + 1
        return parts[i + 1] if parts[i] == "corpus" and len(parts) > i + 2 else parts[i]   # corpus/<name>/...
    return s


def load(spec, res, tracer):
    """The scene at resolution res = (W, H), or None (with a message) when its file is absent."""
    if "/" in str(spec) and not Path(spec).is_file():
        print(f"skipping {scene_label(spec)}: {spec} is not there", flush=True)
        return None
    return jaxmcv.load_scene(spec, resolution=tuple(res), tracer=tracer)


def scenes_with_references(specs, resolution, tracer, ref_spp: int, seed: int, *, floors: dict, notes: list,
                            reuse_stale: bool = False, progress: bool = True):
    """The benchmarks' scene loop: for each spec that loads at ``resolution(spec)`` (W, H), yield
    (spec, label, scene, free, ref, res) with its cached `reference` and the mask `free` of pixels
    that see no emitter; record its floors in `floors` and a line for it (or for its absence) in
    `notes`."""
    for spec in specs:
        res = resolution(spec)
        scene = load(spec, res, tracer)
        label = scene_label(spec)
        if scene is None:
            notes.append(f"- {label}: skipped, {spec} is not there")
            continue
        free = ~emitter_pixels(scene)
        ref = reference(spec, scene, ref_spp, seed, reuse_stale=reuse_stale, progress=progress)
        floors[label] = (ref.floor, ref.floor_on(free))
        notes.append(ref.describe(f"{label} at {res[0]}x{res[1]} ({scene.num_lights} lights, {scene.num_triangles} "
                                  f"triangles; {1 - free.mean():.0%} of the pixels see an emitter)"))
        print(notes[-1], flush=True)
        yield spec, label, scene, free, ref, res


def source_hash() -> str:
    """A hash of the jaxmcv sources an MC reference depends on."""
    h = hashlib.sha256()
    for p in sorted((REPO / "jaxmcv").rglob("*.py")):
        rel = p.relative_to(REPO).as_posix()
        if rel in _NOT_REFERENCE:
            continue
        h.update(rel.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


# Scenes where light sampling alone is heavy-tailed (glossy coats and plates under lights it does
# not sample well): their references add BSDF sampling by MIS (power heuristic), the same integral.
# Measured at 24x24, 2048 spp, two seeds: staircase2's light-only reference had a half-split
# relMSE 3.5x its variance-based floor (2.1e-2 vs 6.0e-3; image means 0.250 and 0.276), the MIS
# one 5.9e-4 vs 6.2e-4 (0.2592 and 0.2595); veach-mis: floor 6.4e-3 light-only, 8.0e-4 with MIS.
# coffee (glossy cups and table): its light-only 8192-spp reference at 48x48 had halves differing by
# relMSE 0.486 against 0.022 predicted (a firefly in the reference), RESULTS.md "...: coffee".
MIS_REFERENCE = ("staircase2", "veach-mis", "coffee")


def reference_estimator(spec):
    """(estimator, label) of the reference for `spec`: MC tree with independent samples, plus MIS
    with BSDF sampling (power heuristic) on the scenes of MIS_REFERENCE."""
    if scene_label(spec) in MIS_REFERENCE:
        return jaxmcv.MC(light_sampler="tree", mis="power", sampler="independent"), "MC tree, independent, MIS power"
    return jaxmcv.MC(light_sampler="tree", mis="none", sampler="independent"), "MC tree, independent"   # light sampling only, as cached


@dataclasses.dataclass
class Reference:
    rgb: np.ndarray  # (H, W, 3)
    variance: np.ndarray  # (H, W, 3), of the reference's pixel means
    spp: int
    seconds: float  # rendering time when it was made
    cached: bool
    stale: bool  # made by other jaxmcv sources (reuse_stale)
    path: Path
    label: str  # the estimator that made it
    half_relmse: float  # relMSE between its two independent halves

    @property
    def floor(self) -> float:
        """E[(ref − true)² / (ref² + ε)] ≈ mean(var_ref / (ref² + ε)): what the reference's own noise
        adds to every relMSE measured against it."""
        return self.floor_on(None)

    def floor_on(self, mask) -> float:
        """The floor over the pixels of `mask` (H, W) (all pixels: None)."""
        r = self.variance / (self.rgb.astype(np.float64) ** 2 + EPSILON)
        return float(np.mean(r if mask is None else r[mask])) if mask is None or mask.any() else math.nan

    @property
    def floor_check(self) -> float:
        """The floor measured without the variance estimate: the two halves differ by 4x the full
        reference's variance, so relMSE(half A, half B) / 4. Much above `floor`: heavy tails that the
        sample variance misses."""
        return self.half_relmse / 4

    def describe(self, name: str) -> str:
        how = ("cached" + (", **made by other jaxmcv sources**" if self.stale else "")) if self.cached else "rendered"
        return (f"- {name}: reference {self.label}, {self.spp} spp ({how}; {self.seconds:.0f} s to render), "
                f"image mean {self.rgb.mean():.5f}; its noise floor (in every relMSE) ≈ {self.floor:.2e} "
                f"(half-split check: {self.floor_check:.2e})")


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.]+", "_", text).strip("_")


def reference(spec, scene, spp: int, seed: int, *, pass_spp: int = 256, reuse_stale: bool = False,
              progress: bool = True) -> Reference:
    """The reference of `scene` (loaded from `spec`) at `spp`, from the cache or rendered now.

    Two independent halves of spp / 2, keys fold_in(key(seed), 0 | 1), each with
    `jaxmcv.progressive.render_reference` (resumable: an interrupted render goes on from its
    checkpoint); the reference is their mean. Benchmarks draw their own renders from other keys.
    The estimator is `reference_estimator(spec)`.
    """
    from jaxmcv import io
    from jaxmcv.progressive import render_reference

    estimator, label = reference_estimator(spec)
    W, H = scene.resolution
    name = f"{_slug(scene_label(spec))}-{W}x{H}-{spp}spp-seed{seed}-{_slug(label)}-{scene.tracer}"
    path = CACHE / f"{name}.npz"
    src = source_hash()
    if path.exists():
        with np.load(path) as z:
            same = str(z["source"]) == src and "half_relmse" in z.files
            if same or reuse_stale:
                print(f"  reference from the cache: {path}" + ("" if same else " (made by other jaxmcv sources)"),
                      flush=True)
                return Reference(z["rgb"], z["variance"], spp, float(z["seconds"]), True, not same, path, label,
                                 float(z["half_relmse"]) if "half_relmse" in z.files else math.nan)
        print(f"  cached reference {path.name} was made by other jaxmcv sources: rendering it again", flush=True)
    if spp % 2:
        raise SystemExit(f"reference spp must be even (two halves), got {spp}")
    CACHE.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    halves = []
    for h in range(2):
        out = CACHE / f"{name}-half{h}"
        config = dict(spec=str(spec), resolution=(W, H), spp=spp // 2, seed=seed, half=h, tracer=scene.tracer,
                      estimator=label, source=src)
        rep = render_reference(scene, estimator, key=jax.random.fold_in(jax.random.key(seed), h), spp=spp // 2,
                               out=out, config=config, pass_spp=min(spp // 2, pass_spp), progress=progress)
        if not (np.all(np.isfinite(rep.rgb)) and np.all(np.isfinite(rep.variance))):
            raise SystemExit(f"{scene_label(spec)}: the reference has non-finite pixels")
        halves.append(rep)
    seconds = time.perf_counter() - t0
    a, b = (np.asarray(r.rgb, np.float64) for r in halves)
    rgb = ((a + b) / 2).astype(np.float32)
    variance = ((np.asarray(halves[0].variance, np.float64) + halves[1].variance) / 4).astype(np.float32)
    half_relmse = float(relmse(a.astype(np.float32), b.astype(np.float32)))
    with io.atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, rgb=rgb, variance=variance, seconds=seconds, source=src, spec=str(spec),
                     half_relmse=half_relmse)
    for h in range(2):
        Path(str(CACHE / f"{name}-half{h}") + ".partial.npz").unlink(missing_ok=True)
    print(f"  reference rendered in {seconds:.0f} s: {path}", flush=True)
    return Reference(rgb, variance, spp, seconds, False, False, path, label, half_relmse)


# --------------------------------------------------------------------------------------------
# measuring


def json_subprocess(script: str, *args) -> dict:
    """Run `script` (Python source) in a fresh interpreter with `args`; its last stdout line is JSON."""
    import subprocess

    p = subprocess.run([sys.executable, "-c", script, *map(str, args)], capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def worktree(rev: str):
    """A temporary git worktree of this repository at `rev` (removed on exit): older code to time
    side by side with the working tree."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "old"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(wt), rev], check=True,
                       capture_output=True)
        try:
            yield wt
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(wt)], check=True)


def at_revision(script: str, rev: str, *args) -> dict:
    """`json_subprocess(script, root, *args)` with root the working tree (rev "now") or a worktree at
    `rev`: the script puts root on sys.path (its first argument) and so times that revision's code."""
    if rev == "now":
        return json_subprocess(script, REPO, *args)
    with worktree(rev) as wt:
        return json_subprocess(script, wt, *args)


def release() -> None:
    """Let JAX free the programs compiled so far. Each compiled render keeps its code mapped (about
    1200 memory mappings for an MCV render) while JAX's caches hold it; past vm.max_map_count (65530)
    LLVM fails with "Cannot allocate memory" and the process crashes. Call between scenes/phases."""
    import gc

    jax.clear_caches()
    gc.collect()


def add_common_args(ap) -> None:
    """The options every error benchmark takes: --tracer, --seed, --reuse-stale-reference, --write."""
    import argparse

    ap.add_argument("--tracer", default="embree", help="jaxmcv tracer for every render (default embree)")
    ap.add_argument("--seed", type=int, default=0, help="reference key; renders use other keys")
    ap.add_argument("--reuse-stale-reference", action="store_true",
                    help="use a cached reference even if jaxmcv's sources changed since it was made")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the tables into benchmarks/RESULTS.md (default: yes unless --quick)")


def key_sweep_args(ap, argv, spps: str = "64,256"):
    """The options of a benchmark of `jaxmcv.sweep`s over keys without a reference (--quick,
    --resolution, --spps, --keys, --write), parsed: (args, resolution, spps, keys, write), --quick
    being 8x8, 8 keys, 64 spp and nothing written."""
    import argparse

    ap.add_argument("--quick", action="store_true", help="smoke run: 8x8, 8 keys, 64 spp, nothing written")
    ap.add_argument("--resolution", type=int, default=16, help="width = height (default 16)")
    ap.add_argument("--spps", default=spps, help=f"comma list of spp (default {spps})")
    ap.add_argument("--keys", type=int, default=32, help="keys per configuration (default 32)")
    ap.add_argument("--write", action=argparse.BooleanOptionalAction, default=None,
                    help="write the table into benchmarks/RESULTS.md (default: yes unless --quick)")
    args = ap.parse_args(argv)
    q = args.quick
    return (args, 8 if q else args.resolution, [64] if q else [int(v) for v in args.spps.split(",")],
            8 if q else args.keys, args.write if args.write is not None else not q)


def finish(script: str, argv, section: str, head: list[str], out: list[str], t_start: float, write: bool) -> None:
    """Close the header (load at the end, whole run time), print the section, write it if asked."""
    head.append(f"- load average at end: {loadavg()} · whole run {time.perf_counter() - t_start:.0f} s")
    lines = [f"Command: `{command(script, argv)}`", ""] + head + [""] + out
    print()
    print("\n".join(lines))
    if write:
        write_section(section, lines)


def render_seconds(scene, est, *, spp: int, reps: int) -> tuple[float, float]:
    """(median seconds of `reps` renders, compile seconds) of `est` on `scene` through the call users
    make, `jaxmcv.compile_render` then its compiled function: one untimed render (key 0), then keys
    1..reps."""
    run, compile_s = jaxmcv.compile_render(scene, est, spp=spp)
    jax.block_until_ready(run(jax.random.key(0)).rgb)
    times = []
    for r in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(run(jax.random.key(r + 1)).rgb)
        times.append(time.perf_counter() - t)
    return statistics.median(times), compile_s


def rotations(items: list, rounds: int):
    """Round r yields the items rotated by r, so that each goes first equally often."""
    for r in range(rounds):
        k = r % len(items)
        yield r, items[k:] + items[:k]


def emitter_pixels(scene, probes: int = 64, seed: int = 5) -> np.ndarray:
    """(H, W) bool: pixels where any of `probes` random sub-pixel camera rays hits an emitter.

    Their error is mostly the pixel-footprint (anti-aliasing) noise of the emitter seen directly,
    which no light selection or control variate of the light sample touches.
    """
    from jaxmcv.integrand import primary, raster_positions
    from jaxmcv.sampling import DIM

    W, H = scene.resolution
    pix = jnp.repeat(jnp.arange(W * H, dtype=jnp.int32), probes)
    u = jax.random.uniform(jax.random.key(seed), (W * H * probes, DIM))
    Le = jax.jit(lambda s: primary(s, raster_positions(pix, u, W)).Le)(scene)
    return np.asarray(jnp.max(Le, axis=-1) > 0).reshape(H, W, probes).any(-1)


def error(img, ref: "Reference", mask=None) -> float:
    """relMSE (jaxmcv.metrics.relmse) of img against the reference, over the pixels of `mask`."""
    img = np.asarray(img, np.float32)
    if mask is None:
        return float(relmse(img, ref.rgb))
    return float(relmse(img[mask], ref.rgb[mask])) if mask.any() else math.nan


def outliers(img, ref: "Reference", mask=None) -> "_metrics.Outliers":
    """`jaxmcv.metrics.outliers` of img against the reference (over the pixels of `mask`): relMSE,
    the shares of it held by the worst pixel and by the worst 0.1% (⌈N / 1000⌉ of the N pixels),
    and the relMSE without that 0.1% ("trimmed"; the floor not taken off)."""
    e = _metrics.relative_squared_error(np.asarray(img, np.float32), ref.rgb)
    if mask is not None:
        if not mask.any():
            return _metrics.Outliers(math.nan, math.nan, math.nan, math.nan, 0)
        e = e[mask]
    return _metrics.outliers_of_map(e)


def pct(x: float) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{100 * x:.1f}%"


# The columns `outlier_cells` fills, for a markdown table or a printed line.
OUTLIER_HEAD = ["worst-pixel share (median)", "worst 0.1% share (median)", "trimmed relMSE (median)"]


def outlier_cells(summ: "Summary") -> list[str]:
    """The medians over a Summary's renders of the worst pixel's share, the worst 0.1%'s share and
    the trimmed relMSE (`OUTLIER_HEAD`), formatted; "—" where it recorded none."""
    return [pct(summ.worst_pixel_share), pct(summ.worst_share), e3(summ.trimmed)]


def outlier_text(summ: "Summary") -> str:
    """The outlier figures of a Summary for a progress line: "worst px 12.3% (0.1%: 15.0%), trimmed 1.234e-03"."""
    a, b, c = outlier_cells(summ)
    return f"worst px {a} (0.1%: {b}), trimmed {c}"


@dataclasses.dataclass
class Summary:
    """relMSE over repeated renders (mean ± standard error, median), on all pixels and on the
    pixels that see no emitter directly; the renders' median time and spp; the renders' outlier
    figures (`outliers`, on all pixels) and their medians."""

    errors: list = dataclasses.field(default_factory=list)
    errors_free: list = dataclasses.field(default_factory=list)
    times: list = dataclasses.field(default_factory=list)
    spps: list = dataclasses.field(default_factory=list)
    tails: list = dataclasses.field(default_factory=list)  # jaxmcv.metrics.Outliers per render

    def _median_of(self, name):
        v = [getattr(o, name) for o in self.tails]
        return statistics.median(v) if v and all(math.isfinite(x) for x in v) else math.nan

    @staticmethod
    def _se(v):
        return statistics.stdev(v) / math.sqrt(len(v)) if len(v) > 1 else math.nan

    mean = property(lambda self: statistics.fmean(self.errors))
    se = property(lambda self: self._se(self.errors))
    median = property(lambda self: statistics.median(self.errors))
    mean_free = property(lambda self: statistics.fmean(self.errors_free) if self.errors_free else math.nan)
    se_free = property(lambda self: self._se(self.errors_free))
    time = property(lambda self: statistics.median(self.times))
    spp = property(lambda self: statistics.median(self.spps) if self.spps else math.nan)
    worst_pixel_share = property(lambda self: self._median_of("worst_pixel_share"))
    worst_share = property(lambda self: self._median_of("worst_share"))
    trimmed = property(lambda self: self._median_of("trimmed_relmse"))


def above_floor(x: float, floor: float) -> float:
    """relMSE with the reference's noise floor taken off; NaN where the floor is over half of it
    (then the difference is mostly the reference's noise, and a ratio of two would mean nothing)."""
    return x - floor if x > 2 * floor else math.nan


def geomean(v) -> float:
    v = [x for x in v if x > 0 and math.isfinite(x)]
    return math.exp(statistics.fmean(math.log(x) for x in v)) if v else math.nan


def compare(label: str, scene, estimators: dict, ref: "Reference", *, spps, reps: int, seconds: float,
            time_reps: int, seed: int, free=None, pass_spp: int | None = None) -> list[dict]:
    """Equal-spp and equal-time relMSE of `estimators` {name: estimator} on one scene.

    Equal spp: each estimator is compiled ahead of time (`compile_render`, timed apart), warmed up
    and its image checked finite; then `reps` rounds in which each renders once with key
    fold_in(fold_in(key(seed + 1), spp), round), in rotating order. Equal time:
    `render_passes(seconds=)` in passes of `pass_spp` (default min(spps); compiled already),
    `time_reps` rounds in rotating order. `free`: (H, W) mask of the pixels that see no emitter
    (`emitter_pixels`), for a second relMSE. Returns rows {scene, mode "spp" | "time", level, name,
    s: Summary, compile}.
    """
    from jaxmcv.progressive import render_passes
    from jaxmcv._rendering import compile_render

    key = jax.random.key(seed + 1)
    rows = []

    def record(summ, img):
        summ.errors.append(error(img, ref))
        summ.tails.append(outliers(img, ref))
        if free is not None and free.any() and not free.all():
            summ.errors_free.append(error(img, ref, free))

    for spp in spps:
        release()
        runs = {}
        for name, est in estimators.items():
            run, cs = compile_render(scene, est, spp=spp)
            img = np.asarray(run(jax.random.fold_in(jax.random.key(seed + 999), spp)).rgb)  # warm-up
            if not np.all(np.isfinite(img)):
                raise SystemExit(f"{label}: {name} at {spp} spp gave non-finite pixels")
            runs[name] = (run, cs, Summary())
        k_spp = jax.random.fold_in(key, spp)
        for r, order in rotations(list(runs), reps):
            for name in order:
                run, _, summ = runs[name]
                t0 = time.perf_counter()
                img = np.asarray(run(jax.random.fold_in(k_spp, r)).rgb)
                summ.times.append(time.perf_counter() - t0)
                record(summ, img)
        for name, (_, cs, summ) in runs.items():
            rows.append(dict(scene=label, mode="spp", level=spp, name=name, s=summ, compile=cs))
            print(f"  {spp:4d} spp  {name:14s} relMSE {pm(summ.mean, summ.se)} (median {e3(summ.median)}; "
                  f"{outlier_text(summ)})  {summ.time * 1e3:7.1f} ms  (compile {cs:.1f} s)", flush=True)
    if seconds > 0:
        release()
        k_t = jax.random.fold_in(key, 10**6)
        summ = {n: Summary() for n in estimators}
        for r, order in rotations(list(estimators), time_reps):
            for name in order:
                rep = render_passes(scene, estimators[name], key=jax.random.fold_in(k_t, r), seconds=seconds,
                                    pass_spp=pass_spp or min(spps), progress=False)
                record(summ[name], rep.rgb)
                summ[name].times.append(rep.seconds)
                summ[name].spps.append(rep.spp)
        for name, s in summ.items():
            rows.append(dict(scene=label, mode="time", level=seconds, name=name, s=s, compile=None))
            print(f"  {seconds:g} s  {name:14s} relMSE {pm(s.mean, s.se)} (median {e3(s.median)}; "
                  f"{outlier_text(s)})  {s.spp:.0f} spp in {s.time:.2f} s", flush=True)
    return rows


def error_tables(rows: list[dict], floors: dict, baselines: tuple[str, str]) -> tuple[list[str], list[str]]:
    """The equal-spp and the equal-time table of `compare` rows, with gains against two baselines.

    floors: {scene: (floor on all pixels, floor on the emitter-free pixels)}. A gain vs X is
    (relMSE_X − floor) / (relMSE − floor); > 1: better than X. Next to the median relMSE, the
    medians over the renders of the outlier figures (`outlier_cells`: the worst pixel's and the
    worst 0.1%'s share of relMSE, relMSE without that 0.1%; the floor not taken off).
    """
    a, b = baselines
    out = {"spp": [], "time": []}
    any_free = any(r["s"].errors_free for r in rows)
    for (scene, mode, level) in dict.fromkeys((r["scene"], r["mode"], r["level"]) for r in rows):
        group = {r["name"]: r for r in rows if (r["scene"], r["mode"], r["level"]) == (scene, mode, level)}
        f, f_free = floors[scene]
        xa, xb = (above_floor(group[n]["s"].mean, f) for n in (a, b))
        for name, r in group.items():
            s = r["s"]
            x = above_floor(s.mean, f)
            cells = [scene, level if mode == "spp" else f"{level:g} s", name, pm(s.mean, s.se), e3(s.median),
                     *outlier_cells(s)]
            if mode == "spp":
                cells += [f"{s.time * 1e3:.0f}", f"{r['compile']:.1f}"]
            else:
                cells += [f"{s.spp:.0f}", f"{s.time:.2f}"]
            cells += [f"{f / s.mean:.1%}", f"**{ratio(xa / x)}**", ratio(xb / x)]
            if any_free:
                if s.errors_free:
                    xf = above_floor(s.mean_free, f_free)
                    xfa = above_floor(group[a]["s"].mean_free, f_free)
                    cells += [pm(s.mean_free, s.se_free), ratio(xfa / xf)]
                else:
                    cells += ["—", "—"]
            out[mode].append(cells)
    extra = ["relMSE, emitter-free pixels", f"gain vs {a} there"] if any_free else []
    common = ["reference noise share", f"gain vs {a}", f"gain vs {b}"] + extra
    align = "lrllr" + "r" * len(OUTLIER_HEAD) + "rrrrr" + "rr" * bool(any_free)
    spp_tab = markdown_table(["scene", "spp", "estimator", "relMSE (mean ± s.e.)", "median relMSE", *OUTLIER_HEAD,
                              "time (ms)", "compile (s)"] + common, out["spp"], align)
    time_tab = markdown_table(["scene", "budget", "estimator", "relMSE (mean ± s.e.)", "median relMSE",
                               *OUTLIER_HEAD, "spp reached", "seconds spent"] + common, out["time"], align)
    return spp_tab, time_tab if out["time"] else []


# --------------------------------------------------------------------------------------------
# formatting


def e3(x: float) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.3e}"


def pm(mean: float, se: float) -> str:
    return f"{e3(mean)} ± {se:.1e}" if math.isfinite(se) else e3(mean)


def ratio(x: float) -> str:
    if x is None or not math.isfinite(x):
        return "— (floor)"
    return f"{x:.3g}×" if x < 100 else f"{x:.0f}×"


def markdown_table(head: list[str], rows: list[list], align: str | None = None) -> list[str]:
    """Markdown lines; align: one character per column, "l" or "r" (default: first left, rest right)."""
    align = align or "l" + "r" * (len(head) - 1)
    sep = ["---" if a == "l" else "---:" for a in align]
    return ["| " + " | ".join(head) + " |", "|" + "|".join(sep) + "|"] + [
        "| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def write_section(section: str, lines: list[str], path: Path = RESULTS) -> None:
    """Put `section` (a "## ..." heading) with `lines` into RESULTS.md: replace it where it is, else
    append it. Other sections are left as they are (the file is re-read just before the write)."""
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    body = section + "\n\n" + "\n".join(lines).rstrip() + "\n"
    if section in text:
        start = text.index(section)
        nxt = text.find("\n## ", start + len(section))
        text = text[:start] + body + ("" if nxt < 0 else "\n" + text[nxt + 1:])
    else:
        text = text.rstrip() + "\n\n" + body
    tmp = path.with_suffix(f".md.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    print(f"wrote {path.relative_to(REPO)} ({section[3:]})")
