"""Renders in passes: to a sample count, to a time budget, or resumable from a checkpoint.

`jaxmcv.render` is one jitted call. Long renders are cut into passes of `pass_spp` samples per
pixel with keys fold_in(key, pass index); pass k's image is independent of every other pass, so
the running mean of the pass images is unbiased and its variance is the mean of the pass
variances divided by the number of passes. Compilation is timed apart from rendering.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import jax
import numpy as np

from .errors import RenderError
from .render import Estimate, check_render_args, compile_render

# Show a progress bar when a render is expected to take longer than this (seconds).
PROGRESS_AFTER = 2.0


@dataclasses.dataclass
class Accumulator:
    """Running sums over passes of equal spp: mean of the pass means, variance of that mean."""

    total: np.ndarray
    total_var: np.ndarray
    passes: int = 0
    stats: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def empty(cls, shape):
        return cls(np.zeros(shape), np.zeros(shape))

    def add(self, est: Estimate) -> None:
        self.total += np.asarray(est.rgb, np.float64)
        self.total_var += np.asarray(est.variance, np.float64)
        for k, v in est.stats.items():
            self.stats[k] = self.stats.get(k, 0.0) + np.asarray(v, np.float64)
        self.passes += 1

    def estimate(self) -> tuple[np.ndarray, np.ndarray, dict]:
        k = max(self.passes, 1)
        return ((self.total / k).astype(np.float32), (self.total_var / k**2).astype(np.float32),
                {n: (v / k).astype(np.float32) for n, v in self.stats.items()})


@dataclasses.dataclass
class RenderReport:
    rgb: np.ndarray
    variance: np.ndarray
    stats: dict
    spp: int
    passes: int
    seconds: float  # rendering time, compilation excluded
    compile_seconds: float


def pass_size(spp: int, target: int) -> int:
    """The largest divisor of spp that is at most `target` (so every pass has the same shape)."""
    return max(d for d in range(1, min(spp, target) + 1) if spp % d == 0)


def _progress(total, unit, enabled):
    from tqdm.auto import tqdm

    return tqdm(total=total, unit=unit, disable=not enabled, leave=False, dynamic_ncols=True)


def render_passes(scene, estimator, *, key, spp: int | None = None, seconds: float | None = None,
                  pass_spp: int = 16, progress: bool = True) -> RenderReport:
    """Render `spp` samples per pixel, or as many passes as fit in `seconds`.

    Exactly one of spp and seconds. With `seconds`, at least one pass is rendered, and the budget
    counts rendering only: compilation is done ahead of time and reported separately.
    """
    if (spp is None) == (seconds is None):
        raise RenderError("give exactly one of spp (samples per pixel) and seconds (a time budget)")
    if seconds is not None and not seconds > 0:
        raise RenderError(f"the time budget must be positive, got {seconds!r} seconds")
    if spp is not None:
        check_render_args(scene, spp, None)
        pass_spp = pass_size(spp, pass_spp)
    run, compile_seconds = compile_render(scene, estimator, spp=pass_spp)
    W, H = scene.resolution
    acc = Accumulator.empty((H, W, 3))
    n_passes = None if spp is None else spp // pass_spp
    elapsed, bar = 0.0, None
    while (acc.passes < n_passes) if spp is not None else (acc.passes == 0 or elapsed < seconds):
        t = time.perf_counter()
        est = run(jax.random.fold_in(key, acc.passes))
        jax.block_until_ready(est.rgb)
        dt = time.perf_counter() - t
        elapsed += dt
        acc.add(est)
        if bar is None:  # after one pass we know whether the render is long enough for a bar
            expected = dt * n_passes if spp is not None else seconds
            bar = _progress(n_passes, "pass", progress and expected > PROGRESS_AFTER)
        bar.update(1)
        bar.set_postfix(spp=acc.passes * pass_spp)
    bar.close()
    rgb, var, stats = acc.estimate()
    return RenderReport(rgb, var, stats, acc.passes * pass_spp, acc.passes, elapsed, compile_seconds)


def _fingerprint(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def render_reference(scene, estimator, *, key, spp: int, out: Path, config: dict, pass_spp: int = 64,
                     progress: bool = True) -> RenderReport:
    """A high-spp render in passes, resumable: after each pass the sums go to `out`.partial.npz.

    Re-running with the same `config` (scene spec, estimator, seed, resolution, spp) resumes from
    the checkpoint; a different config starts over. The caller removes the checkpoint once it has
    written the result (so a failed write can still resume).
    """
    from . import io

    check_render_args(scene, spp, None)
    pass_spp = pass_size(spp, pass_spp)
    n_passes = spp // pass_spp
    W, H = scene.resolution
    ckpt = Path(str(out) + ".partial.npz")
    fp = _fingerprint({**config, "pass_spp": pass_spp})
    acc = Accumulator.empty((H, W, 3))
    if ckpt.exists():
        with np.load(ckpt) as z:
            if str(z["fingerprint"]) == fp:
                acc = Accumulator(z["total"], z["total_var"], int(z["passes"]))
    run, compile_seconds = compile_render(scene, estimator, spp=pass_spp)
    t0 = time.perf_counter()
    bar = _progress(n_passes, "pass", progress)
    bar.update(acc.passes)
    while acc.passes < n_passes:
        est = run(jax.random.fold_in(key, acc.passes))
        acc.add(est)
        with io.atomic_path(ckpt, ".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, total=acc.total, total_var=acc.total_var, passes=acc.passes, fingerprint=fp)
        bar.update(1)
    bar.close()
    rgb, var, stats = acc.estimate()
    return RenderReport(rgb, var, stats, spp, n_passes, time.perf_counter() - t0, compile_seconds)
