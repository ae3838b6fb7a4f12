"""Sweeps: one estimator over a grid of parameters and keys, scored against a reference.

`sweep(scene, estimator, spp=, keys=, params={...}, static={...}, reference=...)` renders every
configuration of the cartesian grid ``static × params`` with every key and returns a `SweepTable`,
one row per configuration.

- ``params``: traced parameters (the estimator's non-static fields: MCV's lr, threshold, floor,
  alpha, importance_power; RMC's lr, alpha). Their whole grid × keys is ONE compiled program: an
  outer `lax.map` over the grid points (the estimator rebuilt by `eqx.tree_at` inside) around an
  inner `lax.map` over the keys, each step one `jaxmcv.render` (the same `render._render` program).
  Both maps run one render's working set at a time, so memory is that of one render plus the
  K renders' images of one grid point. (`jax.vmap` over keys would do as well since the BVH
  traversal folds a vmapped axis into its ray loop, `geometry._traverse`; `lax.map` keeps the
  memory of one render.)
- ``static``: constructor arguments (order, rep_points, max_cut, sampler, light_sampler, ...):
  the estimator is rebuilt by its constructor (so re-validated) and the program recompiled once
  per combination. MCV's cluster cap: one set explicitly is kept; one from `prepare` is kept with
  its cluster cache (`_prepass.ClusterCache`, so the renders skip their light cuts) when the
  combination cannot change the clusters (no `CLUSTER_FIELDS` among its arguments, thresholds not
  swept, the cap not sized to a budget). Otherwise an unresolved or `prepare`d cap is resolved
  again: by `MCV.prepare` (cap and cache from one pre-pass) at the estimator's own threshold, or
  to the largest cluster count over the grid's thresholds (`resolve_max_clusters`), so no pixel
  merges clusters at any grid point (and if `prepare(scene, spp=)` had capped it to the budget,
  to at most that budget).

Per row, with K keys, renders x_k (H, W, 3), their variance estimates v_k, reference r, weights
w = 1 / (r² + ε) (ε = `metrics.EPSILON`; the relMSE's), means over pixels and channels ⟨·⟩:

- ``relmse`` = mean_k relmse(x_k, r) − floor (`metrics.relmse`; floor: the reference's own noise,
  E⟨(r − true)² w⟩ ≈ ⟨v_r w⟩, which every relMSE against r contains; Reference section of
  benchmarks/_common.py), ``relmse_se`` its standard error over keys, std_k / √K (NaN at K = 1);
- the outlier figures (`jaxmcv.metrics.outliers`), each the mean over keys of the figure of x_k
  against r (the per-pixel e_p = mean over channels of (x_k − r)² w, N = H·W pixels, the k =
  ⌈N / 1000⌉ largest the worst 0.1%): ``worst_pixel_share`` max_p e_p / Σ_p e_p,
  ``worst_share`` the k largest e_p / Σ_p e_p, ``trimmed_relmse`` the mean of the N − k smallest
  e_p (the floor NOT removed, unlike ``relmse``); NaN without a reference; each key's `Outliers`
  in ``outliers_keys`` (for medians over keys). Computed in the program, in its float type;
  ``to_markdown`` shows the shares as percentages;
- ``est_relvar`` = ⟨w · mean_k v_k⟩: the error the estimator predicts for itself, in relMSE units;
- ``emp_relvar`` = ⟨w · s²⟩, s² = Σ_k (x_k − x̄)² / (K − 1) per pixel and channel: the variance
  over keys;
- ``calibration`` = est_relvar / emp_relvar: 1 when the variance estimate is right on average,
  < 1 when it is too optimistic. A ratio of pixel means, not a mean of per-pixel ratios (s² of a
  few keys is near 0 too often for 1/s² to have a mean: E[1/s²] is infinite for K ≤ 3). Needs
  K ≥ 2 keys and spp ≥ 2 (the variance estimate needs 2 samples per pixel). Without a reference,
  r is the mean of the renders x̄ and relmse is NaN;
- ``fitted``: for MCV the share of the pixels' clusters whose CV was fitted, Σ fitted_clusters /
  Σ num_clusters over pixels and keys; for RMC with its fit test the share of the pixels'
  cross-fit halves that used their CV, Σ cv_used / (2 × pixels × keys); NaN for estimators
  without those stats (MC; RMC without the test uses every fit); ``diverged``: MCV Σ diverged /
  Σ fitted_clusters, RMC the share of pixels whose SGD fit diverged (0 with LS), NaN for MC;
- ``ms_per_spp``: the wall time of the combination's compiled program (after compiling) over
  grid points × keys × spp, in ms: the cost of one render's spp inside the batch, shared by the
  rows of one static combination (one program); key-independent work (MCV's clusters) may be
  computed once per grid point there rather than once per render;
- ``compile_s``: seconds to trace and compile that program.
"""

from __future__ import annotations

import csv
import dataclasses
import inspect
import itertools
import math
import time
import warnings
from typing import Any, Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _xla
from .errors import RenderError, UnfittedWarning
from .estimators._mcv import CLUSTER_FIELDS, MCV
from .estimators._prepass import _identity, resolve_max_clusters
from .metrics import EPSILON, Outliers, relmse, worst_count
from .model import for_jit as _for_jit
from ._rendering import MIN_VARIANCE_SPP, _render, check_key, check_render_args, resolve_tile, warn_fits


@dataclasses.dataclass(frozen=True)
class SweepRow:
    """One configuration's scores (module doc for their definitions)."""

    static: dict            # {constructor argument: value} of this row's static combination
    params: dict            # {traced parameter: value} of this row's grid point
    relmse: float           # mean over keys, reference floor removed
    relmse_se: float        # its standard error over keys
    worst_pixel_share: float  # mean over keys of max_p e_p / Σ_p e_p
    worst_share: float      # mean over keys of the worst 0.1% of e_p / Σ_p e_p
    trimmed_relmse: float   # mean over keys of the relMSE without the worst 0.1% (floor not removed)
    est_relvar: float       # ⟨w · mean_k v_k⟩
    emp_relvar: float       # ⟨w · s²_keys⟩
    calibration: float      # est_relvar / emp_relvar
    fitted: float           # fitted share of the clusters (MCV), else NaN
    diverged: float         # diverged share (MCV: of the fitted clusters; RMC: of the pixels), else NaN
    ms_per_spp: float       # per render, compilation excluded
    compile_s: float        # of this row's static combination
    relmse_keys: tuple      # relmse(x_k, r) per key, floor not removed
    outliers_keys: tuple    # `metrics.Outliers` per key (its relmse: relmse_keys')
    estimator: Any = dataclasses.field(repr=False, compare=False)  # the estimator of this row


METRICS = ("relmse", "relmse_se", "worst_pixel_share", "worst_share", "trimmed_relmse", "est_relvar", "emp_relvar",
           "calibration", "fitted", "diverged", "ms_per_spp", "compile_s")


@dataclasses.dataclass
class SweepTable:
    """The rows of a sweep, static combinations outer, grid points inner (in `itertools.product`
    order of the dicts given). meta: spp, keys, floor and where it came from, scene."""

    rows: list[SweepRow]
    meta: dict

    def __len__(self):
        return len(self.rows)

    def __iter__(self):
        return iter(self.rows)

    def __getitem__(self, i) -> SweepRow:
        return self.rows[i]

    @property
    def columns(self) -> list[str]:
        r = self.rows[0]
        return list(r.static) + list(r.params) + list(METRICS)

    def to_rows(self) -> list[dict]:
        """One flat dict per row: the static values, the parameter values, then `METRICS`."""
        return [{**r.static, **r.params, **{m: getattr(r, m) for m in METRICS}} for r in self.rows]

    def to_csv(self, path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.columns)
            w.writeheader()
            w.writerows(self.to_rows())

    def to_markdown(self) -> str:
        """A markdown table (relMSE as mean ± s.e., the outlier shares as percentages)."""
        def num(x):
            if isinstance(x, float):
                return "—" if not math.isfinite(x) else f"{x:.3e}" if abs(x) < 1e-2 or abs(x) >= 1e4 else f"{x:.4g}"
            return str(x)

        def cell(d, c):
            if c == "relmse":
                return num(d[c]) + (f" ± {d['relmse_se']:.1e}" if math.isfinite(d["relmse_se"]) else "")
            if c in ("worst_pixel_share", "worst_share"):
                return f"{100 * d[c]:.1f}%" if math.isfinite(d[c]) else "—"
            return num(d[c])

        head = [c for c in self.columns if c != "relmse_se"]
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---:" for _ in head) + "|"]
        for d in self.to_rows():
            cells = [cell(d, c) for c in head]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)

    def best(self, metric: str = "relmse") -> SweepRow:
        """The row with the lowest finite `metric`."""
        ok = [r for r in self.rows if math.isfinite(getattr(r, metric))]
        if not ok:
            raise ValueError(f"no row has a finite {metric}")
        return min(ok, key=lambda r: getattr(r, metric))

    def plot(self, x: str, y: str = "relmse", ax=None):
        """`y` against the parameter `x`, one line per combination of the other columns' values
        (matplotlib; returns the axes)."""
        import matplotlib.pyplot as plt

        ax = ax or plt.gca()
        rows = self.to_rows()
        others = [c for c in self.columns if c not in METRICS and c != x]
        for combo in dict.fromkeys(tuple(d[c] for c in others) for d in rows):
            pts = [(d[x], d[y]) for d in rows if tuple(d[c] for c in others) == combo]
            label = ", ".join(f"{c}={v}" for c, v in zip(others, combo)) or None
            ax.plot(*zip(*pts), marker="o", label=label)
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        if others:
            ax.legend()
        return ax


# ------------------------------------------------------------------------------------ checks


def traced_names(estimator) -> tuple[str, ...]:
    """The estimator's traced parameters: its fields that are not static."""
    return tuple(f.name for f in dataclasses.fields(estimator) if not f.metadata.get("static", False))


def constructor_names(estimator) -> tuple[str, ...]:
    return tuple(n for n in inspect.signature(type(estimator)).parameters if n != "self")


def _grid(what: str, grid, reason) -> dict:
    if grid is None:
        return {}
    if not isinstance(grid, Mapping):
        raise RenderError(f"{what} must be a dict {{name: sequence of values}}, got {type(grid).__name__}")
    out = {}
    for name, values in grid.items():
        err = reason(name)
        if err:
            raise RenderError(f"{what}: {err}")
        if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray, jax.Array)):
            raise RenderError(f"{what}[{name!r}] must be a sequence of values, got {values!r}")
        values = list(np.asarray(values).tolist()) if isinstance(values, (np.ndarray, jax.Array)) else list(values)
        if not values:
            raise RenderError(f"{what}[{name!r}] is empty: give at least one value")
        out[name] = values
    return out


def _keys(keys):
    """keys as one array of K keys: typed (K,) or uint32 (K, 2), or a sequence of single keys."""
    if isinstance(keys, (list, tuple)):
        if not keys:
            raise RenderError("keys is empty: give at least one jax.random key")
        for k in keys:
            try:
                check_key(k)
            except RenderError:
                raise RenderError(f"keys must be jax.random keys, got {k!r} among them") from None
        keys = jnp.stack(keys)
    ok = isinstance(keys, jax.Array) and (jnp.issubdtype(keys.dtype, jax.dtypes.prng_key) and keys.ndim == 1
                                          or keys.dtype == jnp.uint32 and keys.ndim == 2 and keys.shape[1] == 2)
    if not ok:
        raise RenderError("keys must be a batch of jax.random keys: jax.random.split(jax.random.key(0), K), a "
                          f"(K, 2) uint32 array or a list of keys, got {keys!r}")
    data = np.asarray(jax.random.key_data(keys) if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key) else keys)
    if data.shape[0] == 0:
        raise RenderError("keys is empty: give at least one jax.random key")
    _, first = np.unique(data.reshape(data.shape[0], -1), axis=0, return_index=True)
    if len(first) < data.shape[0]:
        dup = sorted(set(range(data.shape[0])) - set(first.tolist()))[0]
        raise RenderError(f"keys: key {dup} repeats an earlier one; the variance over keys needs distinct keys")
    return keys


def _reference(reference, reference_floor, shape):
    """(reference image (H, W, 3) float32 or None, floor, where the floor came from)."""
    if reference is None:
        if reference_floor is not None:
            raise RenderError("reference_floor was given without a reference")
        return None, math.nan, "no reference"

    def image(x, what):
        a = np.asarray(getattr(x, "rgb", x), np.float64)
        if a.shape != shape:
            raise RenderError(f"{what} has shape {a.shape}; the scene renders {shape} (H, W, 3)")
        if not np.all(np.isfinite(a)):
            raise RenderError(f"{what} has non-finite pixels")
        return a

    if isinstance(reference, (tuple, list)):
        if len(reference) != 2:
            raise RenderError(f"reference: a sequence must be the two halves of a reference, got {len(reference)} items")
        a, b = image(reference[0], "reference[0]"), image(reference[1], "reference[1]")
        ref = (a + b) / 2
        # The halves differ by 4x the mean's variance: relMSE(A, B) / 4 (benchmarks/_common.py).
        floor, how = float(relmse(a.astype(np.float32), b.astype(np.float32))) / 4, "half-split relMSE / 4"
    else:
        ref = image(reference, "reference")
        var = getattr(reference, "variance", None)
        if var is not None and np.all(np.isfinite(np.asarray(var))):
            floor, how = float(np.mean(np.asarray(var, np.float64) / (ref**2 + EPSILON))), "its variance estimate"
        else:
            floor, how = 0.0, "not given (0)"
    if reference_floor is not None:
        if isinstance(reference_floor, bool) or not (isinstance(reference_floor, (int, float, np.number))
                                                     and 0 <= reference_floor < math.inf):
            raise RenderError(f"reference_floor must be a finite number >= 0, got {reference_floor!r}")
        floor, how = float(reference_floor), "given"
    return jnp.asarray(ref, jnp.float32), floor, how


# ------------------------------------------------------------------------------------ building


def rebuild(estimator, *, keep_cap: bool = False, **changes):
    """`estimator` rebuilt by its constructor with `changes` (`Estimator.replace`, so re-validated).
    An MCV cap set by `prepare` is kept, with its cluster cache, when `keep_cap` and no change can
    alter the clusters (`CLUSTER_FIELDS`); otherwise it is dropped (the sweep resolves it again)."""
    if isinstance(estimator, MCV) and estimator.prepared_for is not None:
        if keep_cap and not set(changes) & CLUSTER_FIELDS:
            return estimator.replace(**changes)
        return estimator.replace(**{"max_clusters": None, "prepared_for": None, **changes})
    return estimator.replace(**changes)


def _needed_clusters(scene, mcv, thresholds) -> int:
    """The largest cluster count of any pixel over `thresholds` (`resolve_max_clusters` at each)."""
    dt = mcv.threshold.dtype
    return max(resolve_max_clusters(scene, eqx.tree_at(lambda e: e.threshold, mcv, jnp.asarray(t, dt)))
               for t in thresholds)


def _budget_capped(scene, mcv) -> bool:
    """Whether `prepare` capped this MCV below its need (``prepare(scene, spp=...)``). A cluster
    cache found at its threshold says not (`prepare` keeps one only where no pixel merges)."""
    if isinstance(mcv, MCV) and mcv.cache is not None and float(mcv.cache.threshold) == float(mcv.threshold):
        return False
    return (isinstance(mcv, MCV) and mcv.prepared_for is not None and not mcv.per_light(scene)
            and mcv.max_clusters < _needed_clusters(scene, mcv.with_max_clusters(None), [float(mcv.threshold)]))


def _resolve(scene, estimator, thresholds, spp: int, budget: bool):
    """The MCV of one static combination with its cluster cap (module doc): an explicit
    ``max_clusters`` is kept; an unresolved cap, or one from `prepare` while thresholds are swept,
    becomes the largest need over the thresholds (the grid's, else its own), so no pixel merges at
    any grid point, and with `budget` (the original was sized to the budget by ``prepare(scene,
    spp=)``) at most its `budget_clusters(spp, scene)`."""
    if not isinstance(estimator, MCV) or estimator.per_light(scene):
        return estimator
    if estimator.max_clusters is not None and (estimator.prepared_for is None or thresholds is None):
        return estimator
    if thresholds is None:   # `prepare`'s one pre-pass: the cap, and the clusters for the renders
        return estimator.with_max_clusters(None).prepare(scene, spp if budget else None)
    cap = _needed_clusters(scene, estimator.with_max_clusters(None), sorted({float(t) for t in thresholds or
                                                                              [estimator.threshold]}))
    if budget and hasattr(estimator, "budget_clusters"):
        cap = min(cap, estimator.budget_clusters(spp, scene))
    return estimator.replace(max_clusters=cap, prepared_for=_identity(scene))


def _with_values(estimator, names, v):
    if not names:
        return estimator
    return eqx.tree_at(lambda e: tuple(getattr(e, n) for n in names), estimator,
                       tuple(v[i].astype(getattr(estimator, n).dtype) for i, n in enumerate(names)))


def _summary(rgb, var, stats: dict, ref):
    """One grid point's reductions over its K renders rgb, var (K, H, W, 3), stats {name: (K, H, W)}
    against ref (H, W, 3) or None: (relmse per key (K,), est_relvar, emp_relvar, {name: sum (K,)},
    outlier sums (4, K): Σ_p e_p, max_p e_p, the k largest e_p's sum, the N − k smallest e_p's mean
    (`_outlier_sums`))."""
    K = rgb.shape[0]
    mean = jnp.mean(rgb, axis=0)
    r = mean if ref is None else ref
    w = 1.0 / (r * r + EPSILON)
    rel = jnp.full((K,), jnp.nan, rgb.dtype) if ref is None else jax.vmap(lambda x: relmse(x, ref))(rgb)
    emp = jnp.sum((rgb - mean) ** 2, axis=0) / (K - 1) if K > 1 else jnp.full_like(mean, jnp.nan)
    sums = {k: jnp.sum(v.reshape(K, -1), axis=1) for k, v in stats.items()}
    if ref is None:
        tails = jnp.full((4, K), jnp.nan, rgb.dtype)
    else:
        tails = _outlier_sums(jnp.mean((rgb - ref) ** 2 * w, axis=-1).reshape(K, -1))
    return rel, jnp.mean(w * jnp.mean(var, axis=0)), jnp.mean(w * emp), sums, tails


def _outlier_sums(e):
    """(K, N) per-pixel relative squared errors -> (4, K): Σ e, max e, the sum of the k = ⌈N / 1000⌉
    largest, the mean of the N − k smallest (NaN at N = k); sorted ascending (NaN last), as
    `metrics.outliers_of_map` does on the host."""
    n = e.shape[1]
    k = worst_count(n)
    s = jnp.sort(e, axis=1)
    rest = jnp.mean(s[:, :n - k], axis=1) if n > k else jnp.full(e.shape[:1], jnp.nan, e.dtype)
    return jnp.stack([jnp.sum(s, axis=1), s[:, -1], jnp.sum(s[:, n - k:], axis=1), rest])


def _outliers_host(tails, rel, k: int) -> tuple:
    """Per key `metrics.Outliers` from `_outlier_sums` (4, K), the relMSEs (K,) and k."""
    out = []
    n_keys = tails.shape[1]
    for j in range(n_keys):
        total, top, worst_k, rest = (float(x) for x in tails[:, j])
        ok = math.isfinite(total) and total > 0
        out.append(Outliers(relmse=float(rel[j]), worst_pixel_share=top / total if ok else math.nan,
                            worst_share=worst_k / total if ok else math.nan, trimmed_relmse=rest,
                            worst_count=k))
    return tuple(out)


@_xla.jit(static_argnames=("names", "spp", "tile"))
def _program(scene, estimator, values, keys, ref, names: tuple, spp: int, tile: int):
    """(G, ...) summaries of the G grid points `values` (G, len(names)) × the K `keys`."""

    def point(v):
        est = _with_values(estimator, names, v)

        def one(key):
            e = _render(scene, est, key, spp, tile)
            stats = dict(e.stats)
            if "num_clusters" in stats and hasattr(est, "num_slots"):  # the clusters in use
                stats["num_clusters"] = jnp.minimum(stats["num_clusters"], est.num_slots(scene))
            return e.rgb, e.variance, stats

        return _summary(*jax.lax.map(one, keys), ref)

    return jax.lax.map(point, values)


def _fractions(sums: dict, pixels: int):
    """(fitted, diverged) from the stats' sums over pixels and keys (module doc)."""
    if "fitted_clusters" in sums and "num_clusters" in sums:
        fitted = sums["fitted_clusters"].sum()
        return fitted / max(sums["num_clusters"].sum(), 1), sums["diverged"].sum() / fitted if fitted else math.nan
    if "cv_used" in sums:   # RMC with its fit test: the share of the pixels' two halves that used their CV
        return sums["cv_used"].sum() / (2 * pixels), sums["diverged"].sum() / pixels
    if "diverged" in sums:
        return math.nan, sums["diverged"].sum() / pixels
    return math.nan, math.nan


# ------------------------------------------------------------------------------------ the sweep


def sweep(scene, estimator, *, spp: int, keys, params: Mapping[str, Sequence] | None = None,
          static: Mapping[str, Sequence] | None = None, reference=None, reference_floor: float | None = None,
          calibration: bool = True, tile: int | None = None, progress: bool = True) -> SweepTable:
    """Render `estimator` on `scene` for every configuration of ``static × params`` and every key.

    Args:
      scene: from `jaxmcv.load_scene`.
      estimator: `jaxmcv.MC`, `RMC`, `MCV` (prepared or not) or any `Estimator`.
      spp: samples per pixel of every render (static).
      keys: K distinct `jax.random` keys, e.g. ``jax.random.split(jax.random.key(1), 8)`` (a
        typed (K,) array, a (K, 2) uint32 array or a list); every configuration uses all of them.
      params: {traced parameter: values}: one compiled program for their whole grid (module doc).
      static: {constructor argument: values}: one compile per combination.
      reference: the reference image (H, W, 3); or an `Estimate` (or `RenderReport`), whose
        variance gives the floor ⟨v_r / (r² + ε)⟩; or two independent half references (A, B),
        averaged, with the floor relMSE(A, B) / 4. None: no relMSE.
      reference_floor: the reference's noise floor in relMSE units, overriding the above (0 when
        only an image is given).
      calibration: require what the calibration needs (K ≥ 2, spp ≥ 2); False allows K = 1, and
        est_relvar, emp_relvar and calibration may then be NaN.
      tile: pixels per wavefront, as for `jaxmcv.render`.
      progress: a progress bar over the static combinations (one compile each).

    Returns a `SweepTable` (module doc for each column). Raises `RenderError` naming the argument
    for: an unknown or static name in params, a name in static that is not a constructor argument
    (or is traced), an empty grid, invalid values, fewer than 2 keys or spp < 2 with calibration,
    repeated keys, a reference of another shape.
    """
    check_render_args(scene, spp, tile, estimator)
    keys = _keys(keys)
    K = int(keys.shape[0])
    if calibration and K < 2:
        raise RenderError(f"keys: the calibration compares the variance estimate with the variance over keys, "
                          f"which needs at least 2 keys, got {K} (or pass calibration=False)")
    if calibration and spp < MIN_VARIANCE_SPP:
        raise RenderError(f"spp={spp}: the calibration needs the estimator's variance estimate, which needs at "
                          f"least {MIN_VARIANCE_SPP} samples per pixel (or pass calibration=False)")
    inner = estimator.base   # a Replicates' estimator names the fits
    cls = type(inner).__name__
    if inner is not estimator and (params or static):
        raise RenderError(f"sweep: params and static of a Replicates({cls}(...)) are not swept yet: sweep {cls} "
                          "itself, or one Replicates per configuration")
    traced, ctor = traced_names(estimator), constructor_names(estimator)

    def param_reason(n):
        if n in traced:
            return None
        if n in ctor or n in {f.name for f in dataclasses.fields(estimator)}:
            return (f"{n!r} is a static field of {cls} (changing it recompiles): pass it in static= "
                    f"(params takes the traced ones: {', '.join(traced) or 'none'})")
        return f"{n!r} is not a parameter of {cls} (its traced parameters: {', '.join(traced) or 'none'})"

    def static_reason(n):
        if n in traced:
            return f"{n!r} is traced in {cls}: pass it in params= (one program for its whole grid, no recompiling)"
        if n not in ctor:
            return f"{n!r} is not an argument of {cls}(...) (its arguments: {', '.join(ctor)})"
        return None

    pgrid = _grid("params", params, param_reason)   # traced names only,
    sgrid = _grid("static", static, static_reason)   # untraced ones only: the two never share a name
    domains = estimator.domains
    for n, vals in pgrid.items():
        for v in vals:
            if isinstance(v, (bool, str)) or np.ndim(v) != 0 or not isinstance(v, (int, float, np.number)):
                raise RenderError(f"params[{n!r}]: each value must be a number, got {v!r}")
            if n in domains and not bool(domains[n][0](float(v))):
                raise RenderError(f"params[{n!r}]: {cls}: {n} must be {domains[n][1]}, got {v!r}")
    W, H = scene.resolution
    ref, floor, floor_how = _reference(reference, reference_floor, (H, W, 3))
    names = tuple(pgrid)
    points = list(itertools.product(*pgrid.values()))
    fd = jnp.result_type(float)
    values = jnp.asarray(np.asarray(points, np.float64).reshape(len(points), len(names)), fd)
    combos = list(itertools.product(*sgrid.values()))
    tile_arg, tile = tile, resolve_tile(estimator, scene.resolution, spp, tile)
    sc = _for_jit(scene)
    rows = []
    budget = (bool(sgrid) or "threshold" in pgrid) and _budget_capped(scene, estimator)
    from tqdm.auto import tqdm

    bar = tqdm(combos, unit="compile", disable=not progress or len(combos) < 2, leave=False, dynamic_ncols=True)
    for combo in bar:
        sdict = dict(zip(sgrid, combo))
        try:
            est = rebuild(estimator, keep_cap=not budget and "threshold" not in pgrid, **sdict) if sdict else estimator
        except ValueError as e:
            raise RenderError(f"static {sdict}: {e}") from None
        est = _resolve(scene, est, pgrid.get("threshold"), spp, budget)
        warn_fits(scene, est, spp)
        check_render_args(scene, spp, tile_arg, est)
        tile = resolve_tile(est, scene.resolution, spp, tile_arg)   # a static change (MCV's block) can regroup it
        t0 = time.perf_counter()
        prog = _program.lower(sc, est, values, keys, ref, names=names, spp=int(spp), tile=tile).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(prog(sc, est, values, keys, ref))
        seconds = time.perf_counter() - t0
        rel, est_rv, emp_rv, sums, tails = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), out)
        ms = seconds * 1e3 / (len(points) * K * spp)
        for g, point in enumerate(points):
            pdict = dict(zip(names, point))
            fitted, diverged = _fractions({k: v[g] for k, v in sums.items()}, W * H * K)
            r = rel[g]
            outl = _outliers_host(tails[g], r, worst_count(W * H))

            def key_mean(name):
                return float(np.mean([getattr(o, name) for o in outl])) if ref is not None else math.nan

            rows.append(SweepRow(
                static=sdict, params=pdict, relmse=float(np.mean(r) - floor) if ref is not None else math.nan,
                relmse_se=float(np.std(r, ddof=1) / math.sqrt(K)) if K > 1 and ref is not None else math.nan,
                worst_pixel_share=key_mean("worst_pixel_share"), worst_share=key_mean("worst_share"),
                trimmed_relmse=key_mean("trimmed_relmse"),
                est_relvar=float(est_rv[g]), emp_relvar=float(emp_rv[g]),
                calibration=float(est_rv[g] / emp_rv[g]) if emp_rv[g] > 0 else math.nan,
                fitted=float(fitted), diverged=float(diverged), ms_per_spp=ms, compile_s=compile_s,
                relmse_keys=tuple(float(x) for x in r), outliers_keys=outl,
                estimator=_with_values(est, names, jnp.asarray(point, fd)) if names else est))
        low = [(dict(zip(names, p)), rows[-len(points) + g].fitted) for g, p in enumerate(points)
               if rows[-len(points) + g].fitted < 0.5]
        if low:   # after the render, as `jaxmcv.render` warns (issue 31): a study of unfitted CVs is degenerate
            where, share = low[0]
            verb, rest, fix = (("used", "the plain mean of their half", "a lower fit_test") if cls == "RMC" else
                               ("fitted", "each cluster's plain mean", "MCV(block=...) (pooled fits)"))
            warnings.warn(f"sweep: {cls} order {est.base.order}{' (static ' + str(sdict) + ')' if sdict else ''}"
                          f"{' at ' + str(where) if where else ''}"
                          f"{f' (and {len(low) - 1} more grid points)' if len(low) > 1 else ''}: only {share:.1%} of "
                          f"the CVs were {verb} at spp={spp}, the others are {rest}, so rows that differ only in the "
                          f"fit's parameters (lr, order) can be identical; more spp, a lower order, or {fix} fit more",
                          UnfittedWarning, stacklevel=2)
        bar.set_postfix(compile_s=f"{compile_s:.1f}")
    bar.close()
    meta = dict(spp=int(spp), keys=K, floor=floor, floor_from=floor_how, tile=tile,
                scene=getattr(scene.info, "source", "") or getattr(scene.info, "name", ""),
                estimator=cls, resolution=(W, H))
    return SweepTable(rows, meta)
