"""Renders in passes: to a sample count, to a time budget, resumable from a checkpoint.

A render in passes is the estimator protocol (`jaxmcv.estimators.Estimator`) over the whole
image: `init` once (MCV's clusters are computed here, once per image), then one `accumulate` per
pass with the next samples of every pixel's stream (pass k adds samples [k s, (k + 1) s)), then
`finalize`. The state, the per-pixel sufficient statistics of every sample so far, stays on the
device between passes, so every CV is fitted on all the samples of the render, and N samples in
passes give the image of one N-sample `jaxmcv.render` call up to float rounding. A pass has a
fixed shape, so any sample count is rendered with one compiled pass program: the samples of the
last pass past the count are masked out.

Checkpoints: with ``checkpoint=PATH``, the state, the samples done and the rendering time are
written atomically to PATH (an .npz) after a pass, at most every ``checkpoint_every`` seconds; a
run with the same ``config`` resumes from it and gives the bit-identical result of an
uninterrupted run (with ``spp``; a time budget resumes with the time already spent). What makes
it the same render is `jaxmcv._fingerprint`'s: the scene by its content, the estimator with its
arrays, the key, the budget, the pass size and ``config``. A checkpoint of another render is
refused naming what differs; one that cannot be read, or whose counts or state no render of this
configuration writes, is refused with its path. A checkpoint the disk will not take is a notice,
and the render goes on. A signal during a pass lets it end, and the checkpoint is saved before the
render stops (`jaxmcv.interrupt`). The caller deletes the checkpoint once the outputs are written.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _exported, _fingerprint, _xla, distributed, interrupt, io
from .errors import RenderError
from .estimators._prepass import sampled_max_clusters
from .model import for_jit as _for_jit
from ._rendering import (check_key, check_render_args, draw, map_tiles, resolve_devices, resolve_tile, tile_pixels,
                         tile_sharding, untile, variance_or_nan, warn_fits)
from .sampling import stream_seed

# Show a progress bar when a render is expected to take longer than this (seconds).
PROGRESS_AFTER = 2.0
# Samples per pixel of one pass when not given.
DEFAULT_PASS_SPP = 32
# The render state may take at most this share of the machine's memory.
MEMORY_SHARE = 0.5
# How many times a tile may be shrunk to fit a memory budget (each time compiles the programs again).
SHRINKS = 4
# Say how much memory a render needs when it needs more than this (bytes).
MEMORY_NOTE = 2**30
# Warn before a render expected to take longer than this (seconds).
LONG_RENDER = 3600.0


@dataclasses.dataclass
class RenderReport:
    rgb: np.ndarray
    variance: np.ndarray
    stats: dict
    spp: int
    passes: int
    seconds: float  # rendering time, compilation excluded (over every resumed run)
    compile_seconds: float
    state_bytes: int = 0


def pass_schedule(spp: int, target: int, block: int = 1) -> tuple[int, int]:
    """(samples per pass, passes) for `spp` samples in passes of at most about `target`: passes
    as equal as a fixed shape allows (the last one masked), a multiple of `block`."""
    passes = max(1, -(-spp // max(target, 1)))
    size = -(-spp // passes)
    size = block * -(-size // block)
    return size, -(-spp // size)


def machine_memory() -> int:
    """Physical memory of this machine in bytes (0 where unknown)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def tree_nbytes(tree) -> int:
    return int(sum(math.prod(a.shape) * np.dtype(a.dtype).itemsize for a in jax.tree_util.tree_leaves(tree)))


def _gb(b: float) -> str:
    return f"{b / 1e9:.3g} GB"


def _init_image(scene, estimator, tile: int, guard: bool = True, devices: int = 1, refuse: bool = True):
    """Every pixel's initial state. refuse: `Estimator.refusing_gradients` (render programs; `jaxmcv.tune`
    differentiates the cluster weights here and passes False)."""
    estimator = estimator.guarded() if guard else estimator
    estimator = estimator.refusing_gradients() if refuse else estimator
    num = scene.resolution[0] * scene.resolution[1]
    return map_tiles(lambda pix: estimator.init(scene, pix),
                     tile_pixels(num, tile, devices, estimator.pixel_layout(scene.resolution)), devices)


def _pass_image(scene, estimator, state, seed, start, total, spp: int, tile: int, guard: bool = True,
                devices: int = 1, refuse: bool = True):
    estimator = estimator.guarded() if guard else estimator
    estimator = estimator.refusing_gradients() if refuse else estimator
    num = scene.resolution[0] * scene.resolution[1]
    index = start + jnp.arange(spp, dtype=jnp.int32)
    valid = index < total

    def one_tile(x):
        pix, st = x
        return estimator.accumulate(scene, st, pix, draw(seed, pix, index, valid, estimator))

    return map_tiles(one_tile, (tile_pixels(num, tile, devices, estimator.pixel_layout(scene.resolution)), state),
                     devices)


def _finalize_image(scene, estimator, state, tile: int, guard: bool = True, devices: int = 1):
    estimator = (estimator.guarded() if guard else estimator).refusing_gradients()
    num = scene.resolution[0] * scene.resolution[1]
    order = estimator.pixel_layout(scene.resolution)
    rgb, var, stats = map_tiles(lambda x: estimator.finalize(scene, x[1], x[0]),
                                (tile_pixels(num, tile, devices, order), state), devices)
    img = lambda a: untile(a, num, scene.resolution, order)  # noqa: E731
    return img(rgb), img(var), {k: img(v) for k, v in stats.items()}


_INIT = _xla.jit(_init_image, static_argnames=("tile", "guard", "devices"))
_PASS = _xla.jit(_pass_image, static_argnames=("spp", "tile", "guard", "devices"), donate_argnums=(2,))
_FINAL = _xla.jit(_finalize_image, static_argnames=("tile", "guard", "devices"))


def memory_budget(memory: int | None) -> tuple[float, str]:
    """(bytes, how to name it): `memory`, else half the machine's memory (0: unknown, no check)."""
    if memory:
        return memory, f"--memory {_gb(memory)}"
    return MEMORY_SHARE * machine_memory(), f"{MEMORY_SHARE:.0%} of this machine's {_gb(machine_memory())}"


def _check_state(state_bytes: int, name: str, resolution, limit: float, budget: str, least: str = "") -> None:
    W, H = resolution
    if limit and state_bytes > limit:
        raise RenderError(
            f"the render state of {name} at {W}x{H} needs {'at least ' * bool(least)}{_gb(state_bytes)} "
            f"({state_bytes // (W * H)} B per pixel{least and ', ' + least}), more than {budget}: "
            "lower the resolution (or for MCV max_clusters or the order)")


def check_state_fits(scene, estimator, memory: int | None = None, least: str = "") -> None:
    """A RenderError unless the state of `estimator` over `scene`'s image fits the budget
    (`memory_budget`), from its shape alone (nothing compiled): for a check before a long
    pre-pass (MCV's `prepare`), with ``least`` saying why the estimate is a lower bound."""
    _check_state(state_bytes(scene, estimator), type(estimator).__name__, scene.resolution, *memory_budget(memory),
                 least)


# Pixels whose clusters are counted to refuse, before MCV's full pre-pass, a render that cannot fit.
SAMPLED_PIXELS = 8192


def refuse_early(estimator, scene, memory=None) -> None:
    """MCV's state checked against the memory budget before its cluster pre-pass, which is long on
    a large image: at one cluster per pixel, then (on an image larger than the sample) at the most
    clusters a random sample of its pixels needs. Both are lower bounds of the prepared state."""
    if not hasattr(estimator, "with_max_clusters") or estimator.per_light(scene):
        return
    check_state_fits(scene, estimator.with_max_clusters(1), memory, least="with one cluster per pixel")
    W, H = scene.resolution
    if W * H > SAMPLED_PIXELS and estimator.max_clusters is None:
        k = sampled_max_clusters(scene, estimator, SAMPLED_PIXELS)
        check_state_fits(scene, estimator.with_max_clusters(k), memory,
                         least=f"with the {k} clusters a pixel of {SAMPLED_PIXELS} sampled ones needs")


def estimator_bytes(estimator) -> int:
    """The bytes of the arrays `estimator` holds (MCV's cluster cache: one image's clusters)."""
    return tree_nbytes([a for a in jax.tree_util.tree_leaves(estimator) if hasattr(a, "shape")])


def state_bytes(scene, estimator) -> int:
    """The bytes of `estimator`'s state over `scene`'s image, from its shape alone (one tile), and
    of the arrays the estimator holds."""
    W, H = scene.resolution
    return tree_nbytes(jax.eval_shape(lambda s, e: _init_image(s, e, W * H, False, 1), _for_jit(scene), estimator)) \
        + estimator_bytes(estimator)


class Passes:
    """The compiled programs of a render in passes of `pass_spp` (init, one pass, finalize).

    `state_bytes` is the size of the image's state and of the estimator's arrays, checked against
    the memory budget before anything is compiled; `work_bytes` a program's largest working set
    (XLA's temporaries), checked with the state once compiled. The budget is `memory` bytes if
    given, else half the machine's memory. With `memory` and no `tile`, a tile whose working set
    does not fit is shrunk (in proportion, at least halved, up to `SHRINKS` times: part of the
    working set is fixed) and compiled again. The programs come from `_exported` where it keeps
    them (a warm start), else they are traced."""

    def __init__(self, scene, estimator, *, pass_spp: int, tile: int | None = None, devices: int | None = None,
                 memory: int | None = None):
        check_render_args(scene, pass_spp, tile, estimator)
        if memory is not None and not (isinstance(memory, (int, np.integer)) and memory > 0):
            raise RenderError(f"memory must be a positive number of bytes, got {memory!r}")
        W, H = scene.resolution
        devices = resolve_devices(devices, scene.tracer)
        self.scene, self.estimator, self.pass_spp = _for_jit(scene), estimator, int(pass_spp)
        self.guard = estimator.needs_guard()  # concrete parameters were checked by check_render_args
        self.devices, self.sharding = devices, tile_sharding(devices)
        limit, budget = memory_budget(memory)
        name = type(estimator).__name__
        t0 = time.perf_counter()
        self._layout(resolve_tile(estimator, scene.resolution, pass_spp, tile))
        _check_state(self.state_bytes, name, scene.resolution, limit, budget)
        self._programs()
        for _ in range(SHRINKS if memory and tile is None else 0):   # part of the working set is fixed
            if self.state_bytes + self.work_bytes <= limit or self.tile == 1:
                break
            share = (limit - self.state_bytes) / self.work_bytes
            self._layout(resolve_tile(estimator, scene.resolution, pass_spp,
                                      max(1, min(self.tile // 2, int(self.tile * share)))))
            self._programs()
        self.compile_seconds = time.perf_counter() - t0
        if limit and self.state_bytes + self.work_bytes > limit:
            raise RenderError(
                f"the render of {name} at {W}x{H} needs {_gb(self.state_bytes + self.work_bytes)} "
                f"(state {_gb(self.state_bytes)}, a pass's working set {_gb(self.work_bytes)} for tiles of "
                f"{self.tile} pixels), more than {budget}: lower the resolution or the pass's spp, or give "
                "render_passes a smaller tile (or for MCV max_clusters or the order)")

    def _layout(self, tile: int) -> None:
        """The state's shape for tiles of `tile` pixels, from the init program (kept for `_programs`,
        which compiles it: the estimator's init is traced once, not twice, and not at all where
        `_exported` keeps it)."""
        self.tile = tile
        self._init_prog = _exported.prepare(_INIT, "init", (self.scene, self.estimator), self._static(tile))
        shape = self._init_prog.out_shapes
        if self.sharding is not None:   # the state lives split over the devices between passes
            shape = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=self.sharding), shape)
        self.shape, self.state_bytes = shape, tree_nbytes(shape) + estimator_bytes(self.estimator)

    def _static(self, tile: int) -> dict:
        return dict(tile=tile, guard=self.guard, devices=self.devices)

    def _programs(self) -> None:
        """Compile init, pass and finalize for the current tile; `work_bytes` from XLA's analysis."""
        est, tile, shape = self.estimator, self.tile, self.shape
        self._init = self._init_prog.compile()
        seed = jax.ShapeDtypeStruct((2,), jnp.uint32)
        i32 = jax.ShapeDtypeStruct((), jnp.int32)
        self._pass = _exported.prepare(_PASS, "pass", (self.scene, est, shape, seed, i32, i32),
                                       dict(spp=self.pass_spp, **self._static(tile)), donate_args=(2,)).compile()
        self._final = _exported.prepare(_FINAL, "final", (self.scene, est, shape), self._static(tile)).compile()
        # the pass's working set beside the state (XLA's temporaries; 0 where the backend gives none)
        stats = [p.memory_analysis() for p in (self._init, self._pass, self._final)]
        self.work_bytes = max((int(getattr(m, "temp_size_in_bytes", 0) or 0) for m in stats if m is not None), default=0)

    def init(self):
        return self._init(self.scene, self.estimator)

    def step(self, state, seed, start: int, total: int):
        """The state with samples [start, start + pass_spp) ∩ [0, total) of every pixel added."""
        return self._pass(self.scene, self.estimator, state, seed, jnp.int32(start), jnp.int32(total))

    def finalize(self, state):
        return distributed.gather(self._final(self.scene, self.estimator, state))

    def place(self, state):
        """A state read from a checkpoint (host arrays), laid out as the pass program expects."""
        if self.sharding is None:
            return state
        return jax.tree.map(lambda a: jax.make_array_from_callback(a.shape, self.sharding, lambda i: a[i]), state)


def _progress(total, unit, enabled):
    from tqdm.auto import tqdm

    return tqdm(total=total, unit=unit, disable=not enabled, leave=False, dynamic_ncols=True)


def save_checkpoint(path: Path, state, meta: dict) -> None:
    """The state's leaves and `meta` (JSON) in one .npz, written atomically."""
    leaves = {f"leaf{i}": np.asarray(a) for i, a in enumerate(jax.tree_util.tree_leaves(state))}
    with io.atomic_path(path, ".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.asarray(json.dumps(meta)), **leaves)


def _try_checkpoint(path: Path, state, meta: dict, log) -> bool:
    """`save_checkpoint`, or, where the disk refuses it (full, read-only, gone), a notice through
    `log` (None: none) and False: the render goes on, as its outputs may be on another disk."""
    try:
        save_checkpoint(path, state, meta)
        return True
    except (OSError, RenderError) as e:   # RenderError: io.temp_path's (the folder gone, read-only, no inodes)
        if log is not None:
            why = getattr(e, "strerror", None) or str(e)
            log(f"jaxmcv: warning: {path}: the checkpoint could not be written ({why}); the render "
                "goes on, trying again at each checkpoint (a kill loses the passes since the last one written)")
        return False


def _refuse(path, why: str):
    return RenderError(f"{path}: {why}: delete it, or use another --out (or --checkpoint), to start over")


def _checked_meta(path: Path, meta, digests: dict, like_leaves: int, spp: int | None, pass_spp: int) -> tuple[int, float]:
    """(samples, seconds) of a checkpoint's `meta`, once it is known to be this render's and its
    counts are ones a render of this configuration writes; a RenderError naming the file otherwise."""
    if not isinstance(meta, dict):
        raise _refuse(path, f"the checkpoint's metadata is not a JSON object (got {type(meta).__name__}); it is "
                            "not one jaxmcv wrote")
    if meta.get("fingerprint") != _fingerprint.combined(digests):
        what = _fingerprint.differing(digests, meta.get("parts"))
        raise _refuse(path, "this checkpoint belongs to another render ("
                      + (", ".join(what) + " differ" if what else "scene, resolution, estimator, seed, sample count, "
                         "pass size or devices differ") + ")")
    samples, seconds = meta.get("samples"), meta.get("seconds")
    most = spp if spp is not None else np.iinfo(np.int32).max
    if not (isinstance(samples, int) and not isinstance(samples, bool) and 0 < samples < most
            and samples % pass_spp == 0):
        raise _refuse(path, f"the checkpoint's sample count {samples!r} is not one this render writes (a multiple "
                            f"of the pass size {pass_spp} below {most}); it was edited or is corrupt")
    if not (isinstance(seconds, (int, float)) and not isinstance(seconds, bool) and 0 <= seconds < math.inf):
        raise _refuse(path, f"the checkpoint's rendering time {seconds!r} is not a finite number of seconds >= 0; "
                            "it was edited or is corrupt")
    if meta.get("leaves", like_leaves) != like_leaves:
        raise _refuse(path, f"the checkpoint holds {meta.get('leaves')!r} arrays where this render's state has "
                            f"{like_leaves}")
    return samples, float(seconds)


def load_checkpoint(path: Path, like, digests: dict, spp: int | None, pass_spp: int) -> tuple[object, int, float]:
    """(state, samples, seconds) from `path`, checked against this render's part digests
    (`jaxmcv._fingerprint`), the counts a render of it writes, and the expected state structure
    `like`; a RenderError naming the file and what is wrong otherwise."""
    like_leaves = jax.tree_util.tree_leaves(like)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            samples, seconds = _checked_meta(path, meta, digests, len(like_leaves), spp, pass_spp)
            names = set(z.files) - {"meta"}
            if names != {f"leaf{i}" for i in range(len(like_leaves))}:
                raise _refuse(path, f"the checkpoint holds {len(names)} arrays where this render's state has "
                                    f"{len(like_leaves)}")
            leaves = [z[f"leaf{i}"] for i in range(len(like_leaves))]
    except RenderError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise RenderError(f"{path}: the checkpoint cannot be read ({type(e).__name__}: {e}); it is truncated or "
                          "corrupt: delete it to start the render over") from None
    for a, b in zip(leaves, like_leaves):
        if a.shape != tuple(b.shape) or a.dtype != b.dtype:
            raise _refuse(path, f"the checkpoint's arrays do not match this render ({a.shape} {a.dtype} against "
                                f"{tuple(b.shape)} {b.dtype})")
        if np.issubdtype(a.dtype, np.inexact) and not np.isfinite(a).all():
            raise _refuse(path, "the checkpoint's state holds NaN or infinite values: it was edited or is corrupt, or "
                                "the render it came from met non-finite samples")
    state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), [jnp.asarray(a) for a in leaves])
    return state, samples, seconds


def _key_words(key) -> list:
    try:
        return np.asarray(jax.random.key_data(key)).tolist()
    except (TypeError, ValueError):
        return np.asarray(key).tolist()


def render_passes(scene, estimator, *, key, spp: int | None = None, seconds: float | None = None,
                  pass_spp: int = DEFAULT_PASS_SPP, progress: bool = True, checkpoint: str | Path | None = None,
                  config: dict | None = None, checkpoint_every: float = 10.0, tile: int | None = None,
                  log=None, programs: Passes | None = None, devices: int | None = None,
                  memory: int | None = None) -> RenderReport:
    """Render `spp` samples per pixel, or as many passes as fit in `seconds` (module doc).

    Exactly one of spp and seconds. With `seconds`, passes are rendered while the time spent plus
    half a mean pass (time spent / passes so far, which is steadier than the last pass on a noisy
    machine) is within the budget (at least one pass), so the time spent ends within half a mean
    pass of the budget; the budget counts rendering only (the programs are compiled ahead of time).
    checkpoint: a path for the resumable state (module doc); config: what identifies the render
    in it (scene, resolution, seed, ...), with the estimator, key and budget added here.
    log: a function for one-line notices (a long render's expected time); default print.
    programs: the compiled `Passes` of an earlier call with the same scene, estimator and pass
    size, to skip tracing them again (renders over many keys).
    devices: how many local devices the tiles and their state are split over (default all); the
    image does not depend on it. memory: the render's memory budget in bytes (`Passes`), which
    sizes the tile when `tile` is not given.
    """
    if (spp is None) == (seconds is None):
        raise RenderError("give exactly one of spp (samples per pixel) and seconds (a time budget)")
    if seconds is not None and not (isinstance(seconds, (int, float)) and 0 < seconds < math.inf):
        raise RenderError(f"the time budget must be a positive, finite number of seconds, got {seconds!r}")
    if not (isinstance(checkpoint_every, (int, float)) and 0 <= checkpoint_every < math.inf):
        raise RenderError(f"checkpoint_every must be a finite number of seconds >= 0 (0: after every pass), "
                          f"got {checkpoint_every!r}")
    check_key(key)
    if spp is not None:
        check_render_args(scene, spp, None, estimator)
        spp = int(spp)
    block = estimator.stream_block
    if spp is not None:
        pass_spp, n_passes = pass_schedule(spp, pass_spp, block)
    else:
        pass_spp, n_passes = block * -(-pass_spp // block), None
    if not estimator.passes_ok and (n_passes is None or n_passes > 1):
        raise RenderError(f"{estimator!r} fits on all samples at once (several epochs): render it in one call, "
                          "jaxmcv.render(...), not in passes")
    log = log or print
    if programs is not None and (programs.estimator is not estimator or programs.pass_spp != pass_spp):
        raise RenderError("programs: compiled for another estimator or pass size")
    if spp is not None:
        warn_fits(scene, estimator, spp)   # before any compile: a budget that fits no CV
    prog = programs or Passes(scene, estimator, pass_spp=pass_spp, tile=tile, devices=devices, memory=memory)
    interrupt.check()   # a Ctrl-C while compiling that Python dropped
    need = prog.state_bytes + prog.work_bytes
    if need > MEMORY_NOTE:
        log(f"jaxmcv: this render needs about {_gb(need)} of memory (state {_gb(prog.state_bytes)}, a pass's "
            f"working set {_gb(prog.work_bytes)}; this machine has {_gb(machine_memory())})")
    seed = stream_seed(key)
    ckpt = None if checkpoint is None else Path(checkpoint)
    digests = None
    if ckpt is not None:   # what identifies this render (jaxmcv._fingerprint): the scene by its content
        digests = {**_fingerprint.part_digests({**(config or {}), "key": _key_words(key), "spp": spp,
                                                "seconds": seconds, "pass_spp": pass_spp,
                                                "x64": jax.config.jax_enable_x64,
                                                "streams": [_fingerprint.STREAM_VERSION, estimator.replicates]}),
                   "estimator": _fingerprint.tree_digest(estimator),
                   "scene_content": _fingerprint.scene_digest(scene)}
    done, elapsed = 0, 0.0
    if ckpt is not None:
        io.remove_stale_temps(ckpt)  # what a writer killed mid-checkpoint left
    if ckpt is not None and distributed.agree(ckpt.exists()):   # process 0's file decides for all
        if not ckpt.exists():
            raise RenderError(f"{ckpt}: process 0 resumes from this checkpoint, which this process cannot see; "
                              "a distributed render needs its --out (and --checkpoint) on a shared filesystem")
        state, done, elapsed = load_checkpoint(ckpt, prog.shape, digests, spp, pass_spp)
        state = prog.place(state)
    else:
        t = time.perf_counter()
        state = prog.init()
        jax.block_until_ready(state)
        elapsed = time.perf_counter() - t
    total = spp if spp is not None else np.iinfo(np.int32).max
    bar, last_write, dt, saved = None, time.perf_counter(), 0.0, True

    def more():   # process 0's clock decides for every process (jaxmcv.distributed)
        if spp is not None:
            return done < spp
        return distributed.agree(done == 0 or elapsed + 0.5 * elapsed / -(-done // pass_spp) < seconds)

    try:
        while more():
            t = time.perf_counter()
            with interrupt.deferred():   # a signal ends the pass, then the checkpoint is saved
                state = prog.step(state, seed, done, total)
                jax.block_until_ready(state)
            dt = time.perf_counter() - t
            elapsed += dt
            done = min(done + pass_spp, total)
            if bar is None:  # after one pass we know whether the render is long enough for a bar
                expected = dt * (-(-(spp - done) // pass_spp)) if spp is not None else seconds - elapsed
                if expected > LONG_RENDER:
                    log(f"jaxmcv: this render is expected to take {expected / 3600:.1f} hours "
                        f"({dt:.3g} s per pass of {pass_spp} spp); Ctrl-C stops it"
                        + (f", and re-running the same command resumes it from {ckpt}" if ckpt else ""))
                units = n_passes if spp is not None else None
                bar = _progress(units, "pass", progress and expected > PROGRESS_AFTER and distributed.is_main())
                bar.update(done // pass_spp)
            else:
                bar.update(1)
            bar.set_postfix(spp=done)
            stop = interrupt.requested()   # a signal during the pass, or one Python dropped (jaxmcv.interrupt)
            if ckpt is not None and more() and distributed.agree(stop or time.perf_counter() - last_write
                                                                 >= checkpoint_every):
                host = distributed.gather(state)   # every process takes part; process 0 writes
                if distributed.is_main():
                    with interrupt.deferred():   # a signal does not cut the checkpoint short
                        saved = _try_checkpoint(ckpt, host, {"fingerprint": _fingerprint.combined(digests),
                                                             "parts": digests, "samples": done, "seconds": elapsed,
                                                             "leaves": len(jax.tree_util.tree_leaves(host))},
                                                log if saved else None)   # one notice per failing spell
                last_write = time.perf_counter()
            if not more():   # a signal during the last pass: the render is done, let it finish
                break
            if distributed.multiprocess():   # all stop together, or none: a lone exit would strand the rest
                if distributed.agree(stop):
                    raise KeyboardInterrupt
            else:
                interrupt.check()
    finally:
        if bar is not None:
            bar.close()   # before any message, so that it does not share the bar's line
    rgb, var, stats = prog.finalize(state)
    var = variance_or_nan(var, done)
    warn_fits(scene, estimator, done, stats)
    return RenderReport(rgb, var, stats, done, -(-done // pass_spp), elapsed, prog.compile_seconds, prog.state_bytes)


def render_reference(scene, estimator, *, key, spp: int, out: Path, config: dict, pass_spp: int = 64,
                     progress: bool = True) -> RenderReport:
    """A high-spp render in passes, resumable from `out`.partial.npz (written after every pass).
    The caller removes the checkpoint once it has written the result."""
    return render_passes(scene, estimator, key=key, spp=spp, pass_spp=pass_spp, progress=progress,
                         checkpoint=Path(str(out) + ".partial.npz"), config=config, checkpoint_every=0.0)
