"""`jaxmcv compare`: equal-time convergence of several estimators on one scene (paper Fig. 8).

`compare(scene, {label: estimator}, budgets=, reps=)` renders the scene with every estimator for
each time budget (`jaxmcv.progressive.render_passes(seconds=...)`, compilation excluded), `reps`
times with independent keys, and measures each image's relMSE (`jaxmcv.metrics.relmse`) against a
reference. `write(result, folder)` writes the tables, plots, images and an offline HTML viewer.

Timing. Every estimator is compiled (`progressive.Passes`) and run for one pass off the clock
before any timed render, and its compiled programs are reused by every render. Renders of one
budget and repetition run in a rotating order (repetition r starts with the r-th estimator), so
that a machine that slows down or speeds up during the run does not favour one estimator. A render
may overrun its budget by up to half a mean pass; the seconds actually spent are recorded and used.

Keys. The render of repetition r at the b-th budget (in ascending order) uses
fold_in(fold_in(fold_in(key(seed), COMPARE_STREAM), b), r), the same for every estimator (common
random numbers) and independent across budgets and repetitions.

Reference. MC with the light tree at `reference` spp, as two independent halves of spp / 2 rendered
and cached by the demo's helper (`jaxmcv.demo._reference`, half h with seed + h), averaged. Its own
noise adds about its *noise floor* to every relMSE measured against it; the floor is measured from
the halves without the variance estimate: E[(A − B)²] = 4 Var(R) for the mean R = (A + B) / 2, so
floor = mean over pixels and channels of (A − B)² / (R² + ε) / 4 (ε = `metrics.EPSILON`). The floor
from the halves' own variance estimates ((floor_a + floor_b) / 4, each half's `demo.noise_floor`) is
reported beside it as a check; heavy tails that a sample variance misses make the two differ.

Efficiency. Per estimator and budget, the relMSE's mean over repetitions less the floor, x, and the
mean seconds spent, s, give the efficiency 1 / (x s); the efficiency ratio against the baseline is
(x_b s_b) / (x s), i.e. x_b / x at equal time (> 1: better than the baseline). Where either mean
is within twice the floor (most of the measured error would be the reference's own), the corrected
values and the ratio are NaN (JSON null); `efficiency_ratio_raw` is the same ratio uncorrected.

Outliers. Beside each relMSE, `jaxmcv.metrics.outliers` of the same image: the share of it held by
the worst pixel (worst_pixel_share) and by the worst 0.1% of the pixels (worst_share, k = ⌈N / 1000⌉
of the N pixels, at least one), and the relMSE of the other N − k pixels (trimmed_relmse). None of
them has the floor taken off (the trimmed relMSE still holds about the floor; the shares are of the
raw relMSE). The summary gives their mean, standard error and median over the repetitions; the
printed table the medians of the worst-pixel share and of the trimmed relMSE.

Estimator specs (the command line): ``[LABEL=]KIND[:OPTIONS]``, KIND one of mc, rmc, mcv, OPTIONS a
comma-separated list of ``key=value`` (the `jaxmcv render` option of the same name, e.g.
``mcv:sampler=stratified,order=2``) or shorthand words: uniform, power, tree
(light_sampler=...), independent, stratified (sampler=...), ls, sgd (solver=...), cross_fit
(cross_fit=true), no_emission_cv (emission_cv=false). ``mc:tree,stratified`` is
``mc:light_sampler=tree,sampler=stratified``. A label, when given, contains neither ":" nor "=";
by default it is the spec itself. `accepted_keys` lists the keys of each kind
(the registry's, `jaxmcv.estimators._registry`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from ._argtypes import MAX_SPP
from .errors import RenderError

DEFAULT_BUDGETS = (0.5, 1.0, 2.0, 4.0, 8.0)
DEFAULT_REPS = 3
DEFAULT_REFERENCE_SPP = 4096
DEFAULT_PASS_SPP = 32
DEFAULT_OUT = "jaxmcv-compare"
# The renders' keys: fold_in(key(seed), COMPARE_STREAM), then the budget's index, then the repetition.
COMPARE_STREAM = 0xC0A
# Colour maps of the false-colour images (matplotlib names; the viewer uses the same tables).
RELERR_CMAP = "inferno"
CV_CMAP = "viridis"
# The relative-error maps share one colour scale, 0 .. this percentile of all their pixels.
RELERR_PERCENTILE = 99.0

# The outlier figures of every render (`jaxmcv.metrics.outliers`), columns of the rows; the summary
# has <name>_mean, <name>_se and <name>_median of each.
OUTLIER_COLUMNS = ("worst_pixel_share", "worst_share", "trimmed_relmse")
# The log-scaled relative squared error map of the viewer: log10 of e_p, on one scale shared by all
# estimators, from the largest e_p of any of them down LOGERR_DECADES decades; LOGERR_LISTED of
# each estimator's worst pixels (at least the worst 0.1%) are listed and marked.
LOGERR_CMAP = "magma"
LOGERR_DECADES = 6.0
LOGERR_LISTED = 5

# Options of `jaxmcv render` that a spec cannot take: compare renders to time budgets, and
# --size-to-budget sizes MCV's clusters to a given spp.
_NOT_IN_SPECS = ("size_to_budget",)


def kinds() -> tuple[str, ...]:
    """The estimator kinds a spec may name: the registered estimators."""
    return tuple(_registry().ESTIMATORS)


def accepted_keys(kind: str) -> tuple[str, ...]:
    """The option keys a spec of `kind` accepts, in the registry's order."""
    return tuple(d for d in _registry().ESTIMATORS[kind].takes if d not in _NOT_IN_SPECS)


def _registry():
    from .estimators import _registry   # loads JAX: on first use, not when the CLI starts

    return _registry


SHORTHANDS = {
    "uniform": ("light_sampler", "uniform"), "power": ("light_sampler", "power"), "tree": ("light_sampler", "tree"),
    "independent": ("sampler", "independent"), "stratified": ("sampler", "stratified"),
    "ls": ("solver", "ls"), "sgd": ("solver", "sgd"),
    "cross_fit": ("cross_fit", "true"), "no_emission_cv": ("emission_cv", "false"),
}
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _log(progress: bool, message: str) -> None:
    if progress:
        print(f"[compare] {message}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# estimator specs


@dataclasses.dataclass(frozen=True)
class Spec:
    """A parsed estimator spec: its label, the spec text, the kind, the options as given (key ->
    text), the estimator, and the argparse namespace it was built from (`jaxmcv.estimators._registry.make_estimator`;
    `cli._prepared` resolves ``order=auto`` from it once the scene is loaded)."""

    label: str
    text: str
    kind: str
    options: dict
    estimator: object
    namespace: argparse.Namespace


class _SpecParser(argparse.ArgumentParser):
    def error(self, message):
        raise RenderError(message)


def _words(options: str) -> list[str]:
    return [w.strip() for w in options.split(",") if w.strip()] if options.strip() else []


def parse_spec(text: str, argument: str = "--estimators") -> Spec:
    """An estimator spec (module doc) -> `Spec`; a RenderError naming `argument`, the spec and
    what was expected (the kinds, or the accepted keys of the kind) otherwise."""
    from .errors import SceneError

    registry = _registry()

    where = f"{argument} {text!r}" if argument else repr(text)
    head, _, rest = str(text).partition(":")
    label = None
    if "=" in head:
        label, _, head = head.partition("=")
        label = label.strip()
        if not label:
            raise RenderError(f"{where}: empty label before '='; expected LABEL=KIND[:OPTIONS]")
    kind = head.strip().lower()
    if kind not in kinds():
        raise RenderError(f"{where}: unknown estimator kind {kind!r}; expected [LABEL=]KIND[:OPTIONS] with KIND one "
                          f"of {', '.join(kinds())}, e.g. 'mc:tree,stratified' or 'mcv:sampler=stratified'")
    accepted = accepted_keys(kind)
    options: dict[str, str] = {}
    for word in _words(rest):
        if "=" in word:
            key, _, value = word.partition("=")
            key, value = key.strip().replace("-", "_"), value.strip()
        elif word.replace("-", "_") in SHORTHANDS:
            key, value = SHORTHANDS[word.replace("-", "_")]
        else:
            raise RenderError(f"{where}: {word!r} is neither key=value nor a shorthand ({', '.join(SHORTHANDS)}); "
                              f"{kind} accepts the keys {', '.join(accepted)}")
        if key not in accepted:
            short = f" (the shorthand {word!r})" if "=" not in word else ""
            raise RenderError(f"{where}: {kind} takes no option {key!r}{short}; accepted keys: {', '.join(accepted)}")
        if key in options:
            raise RenderError(f"{where}: {key} is given twice")
        if not value:
            raise RenderError(f"{where}: {key} has no value")
        options[key] = value
    argv = ["--estimator", kind, "--out", "unused.exr"]
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if registry.OPTIONS[key].boolean:
            if value.lower() not in _TRUE + _FALSE:
                raise RenderError(f"{where}: {key}={value!r}; expected true or false")
            on = value.lower() in _TRUE
            store_true = registry.OPTIONS[key].kwargs.get("action") == "store_true"
            argv += [flag] if on else ([] if store_true else ["--no-" + flag[2:]])
        else:
            argv += [flag, value]
    parser = _SpecParser(prog=argument, add_help=False)
    registry.add_arguments(parser)
    parser.add_argument("--out")
    try:
        ns = parser.parse_args(argv)
        ns.spp, ns.seed = None, 0
        registry.check_given(ns, set(options))   # e.g. lr with solver=ls: an error, as on the CLI
        estimator = registry.make_estimator(ns)
    except (RenderError, SceneError, ValueError) as e:
        message = re.sub(r"argument --([a-z-]+)", lambda m: m.group(1).replace("-", "_"), str(e))
        raise RenderError(f"{where}: {message}") from None
    if not estimator.passes_ok:
        raise RenderError(f"{where}: with passes > 1 the SGD fits on all samples at once (several epochs), so it "
                          "cannot render to a time budget in passes; use passes=1")
    return Spec(label if label is not None else str(text), str(text), kind, options, estimator, ns)


def spec_arg(text: str) -> str:
    """argparse's type for one --estimators spec: the spec, checked (`parse_spec`)."""
    try:
        parse_spec(text, argument="")
    except RenderError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def parse_specs(texts, argument: str = "--estimators") -> list[Spec]:
    """Several specs; their labels must differ."""
    specs = [parse_spec(t, argument) for t in texts]
    if not specs:
        raise RenderError(f"{argument}: give at least one estimator spec, e.g. 'mc:tree' 'mcv:sampler=stratified'")
    seen = set()
    for s in specs:
        if s.label in seen:
            raise RenderError(f"{argument}: the label {s.label!r} is used twice; give distinct LABEL=KIND:OPTIONS")
        seen.add(s.label)
    return specs


def parse_budgets(text: str) -> list[float]:
    """'0.5,1,2' -> [0.5, 1.0, 2.0] (seconds); argparse turns the error into one naming --budgets."""
    values = []
    for word in str(text).split(","):
        try:
            v = float(word)
        except ValueError:
            v = math.nan
        if not 0 < v < math.inf:
            raise argparse.ArgumentTypeError(f"expected comma-separated positive, finite seconds such as "
                                             f"0.5,1,2,4,8; got {word.strip()!r} in {text!r}")
        values.append(v)
    return values


def parse_reference_spp(text: str) -> int:
    """An even positive integer (the reference is two halves of spp / 2)."""
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 2 or v % 2 or v > MAX_SPP:
        raise argparse.ArgumentTypeError(f"expected an even integer 2 .. 2^30 (two halves of spp / 2), got {text!r}")
    return v


def _check_budgets(budgets) -> list[float]:
    try:
        values = list(budgets)
    except TypeError:
        raise RenderError(f"budgets must be a sequence of seconds, got {budgets!r}") from None
    if not values:
        raise RenderError("budgets must name at least one time budget (seconds)")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0 < v < math.inf:
            raise RenderError(f"budgets must be positive, finite numbers of seconds, got {v!r} in {values!r}")
    return sorted(set(float(v) for v in values))


def _check_count(name: str, v, minimum: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise RenderError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


def check_out_dir(out, argument: str = "--out") -> Path:
    """The output folder, created; a RenderError naming `argument` if it is a file or cannot be made."""
    from . import io

    return io.output_folder(out, f"{argument} {out}", "compare")


# --------------------------------------------------------------------------------------------
# the reference


@dataclasses.dataclass
class Reference:
    """The reference image and its noise floor (module doc).

    rgb: (H, W, 3) linear, the mean of the two halves (H, W, 3 each). noise_floor: the half-split
    floor (dimensionless, in relMSE units); noise_floor_variance: the same from the halves' variance
    estimates, and variance (H, W) the estimated variance of `rgb` (mean over channels; None
    without them). paths: the halves' cached EXRs (empty if not cached)."""

    rgb: np.ndarray
    halves: tuple
    spp: int
    noise_floor: float
    noise_floor_variance: float = math.nan
    variance: np.ndarray | None = None
    paths: tuple = ()
    reused: bool = False
    seconds: float = 0.0

    @classmethod
    def from_halves(cls, a, b, *, spp: int, variances=None, half_floors=None, **kw) -> "Reference":
        """A reference from two independent renders `a`, `b` (H, W, 3) of spp / 2 each. variances:
        their per-pixel variance estimates ((H, W) or (H, W, 3) each), for `variance` and, unless
        half_floors (each half's own floor from its per-channel variance, as `demo.noise_floor`)
        is given, the check floor; with half_floors the check floor is their sum / 4."""
        from .metrics import EPSILON

        a, b = (np.asarray(x, np.float32) for x in (a, b))
        if a.shape != b.shape or a.ndim != 3 or a.shape[-1] != 3:
            raise RenderError(f"reference halves must be two (H, W, 3) images, got {a.shape} and {b.shape}")
        rgb = ((a.astype(np.float64) + b) / 2).astype(np.float32)
        den = rgb.astype(np.float64) ** 2 + EPSILON
        floor = float(np.mean((a.astype(np.float64) - b) ** 2 / den) / 4)
        fv, var = math.nan, None
        if variances is not None:
            va, vb = (np.asarray(v, np.float64) for v in variances)
            va, vb = (v[..., None] if v.ndim == 2 else v for v in (va, vb))
            var = (va + vb) / 4
            fv = float(np.mean(var / den))
            var = var.mean(axis=-1).astype(np.float32)
        if half_floors is not None:
            fv = float(sum(half_floors) / 4)
        return cls(rgb, (a, b), int(spp), floor, fv, var, **kw)


def _scene_key(scene) -> str:
    """A name for the reference cache: the scene's source and a hash of its arrays (so that a camera
    or option that changes the image changes the name)."""
    import hashlib

    import jax

    h = hashlib.sha256(repr(scene.resolution).encode())
    for leaf in jax.tree_util.tree_leaves(scene):
        a = np.asarray(leaf)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    source = str(scene.info.source)
    return f"{source if len(source) <= 64 else source[-64:]}-{h.hexdigest()[:12]}"


def render_reference(scene, *, spp: int, seed: int, cache_dir, pass_spp: int = 64, progress: bool = True) -> Reference:
    """The two halves of the reference (MC tree, spp / 2 each, seeds seed and seed + 1 through the
    demo's cached `_reference`), from cache_dir/cache/ when already there."""
    from . import io
    from .demo import _reference

    spp = _check_count("reference spp", spp, 2)
    if spp % 2:
        raise RenderError(f"reference spp must be even (two halves of spp / 2), got {spp}")
    key = _scene_key(scene)
    halves, variances, floors, paths, reused = [], [], [], [], []
    t0 = time.perf_counter()
    for h in range(2):
        rgb, meta = _reference(scene, key, out_dir=Path(cache_dir), spp=spp // 2, pass_spp=pass_spp,
                               seed=(seed + h) % 2**32, progress=progress)
        halves.append(np.asarray(rgb))
        variances.append(io.read_exr_layers(meta["path"])["variance"])
        floors.append(float(meta["noise_floor"]))
        paths.append(meta["path"])
        reused.append(meta["reused"])
    return Reference.from_halves(*halves, spp=spp, variances=variances, half_floors=floors, paths=tuple(paths),
                                 reused=all(reused), seconds=0.0 if all(reused) else time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# the measurement


@dataclasses.dataclass
class CompareResult:
    """What `compare` measured.

    rows: one dict per estimator × budget × repetition: label, budget (s), rep, seconds (spent),
    spp, passes, relmse, relmse_minus_floor (the plain difference, which can be negative),
    efficiency (1 / (relMSE · seconds), uncorrected), and the outlier figures `OUTLIER_COLUMNS`
    (worst_pixel_share, worst_share, trimmed_relmse; `jaxmcv.metrics.outliers`, no floor taken off).
    summary: one dict per estimator × budget (`summarize`). images: {label: the
    `progressive.RenderReport` of repetition 0 at the largest budget}. compile_seconds: {label:
    compilation and warm-up, off the clock}."""

    scene: str
    resolution: tuple
    lights: int
    budgets: list
    reps: int
    seed: int
    pass_spp: int
    baseline: str
    estimators: dict  # label -> repr(estimator)
    rows: list
    summary: list
    reference: Reference
    images: dict
    compile_seconds: dict
    total_seconds: float
    device: str
    jax_version: str

    @property
    def labels(self) -> list[str]:
        return list(self.estimators)

    def table(self) -> str:
        return format_table(self.summary, self.baseline)

    def report(self) -> str:
        """The header, the table and the notes `jaxmcv compare` prints."""
        head, ref_line, foot = self.notes()
        return "\n".join([head, ref_line, "", self.table(), "", foot])

    def notes(self) -> tuple[str, str, str]:
        """The report's header line, its reference line and its footnote."""
        W, H = self.resolution
        ref = self.reference
        head = (f"jaxmcv compare: {self.scene} at {W}x{H}, {self.lights} lights, budgets "
                f"{', '.join(f'{b:g}' for b in self.budgets)} s, {self.reps} repetition(s), passes of {self.pass_spp} "
                f"spp ({self.device}, JAX {self.jax_version})")
        ref_line = (f"reference: MC tree, {ref.spp} spp in two halves, {'reused' if ref.reused else 'rendered'}; "
                    f"its noise floor {ref.noise_floor:.2e} (half-split; {ref.noise_floor_variance:.2e} from its "
                    "variance) is taken off every relMSE in '- floor' and the efficiency ratio")
        foot = (f"worst px: the share of relMSE held by the worst pixel, trimmed: relMSE without the worst 0.1% of "
                f"the pixels (at least one), both medians over the repetitions, floor not taken off. "
                f"ratio: efficiency vs {self.baseline} at equal time, (relMSE_b - floor) s_b / ((relMSE - floor) s); "
                f"'-': within twice the floor. Compile and warm-up {sum(self.compile_seconds.values()):.1f} s "
                f"(off the clock); whole run {self.total_seconds:.1f} s")
        return head, ref_line, foot


def _mean_se(v: list[float]) -> tuple[float, float]:
    if not v:
        return math.nan, math.nan
    return statistics.fmean(v), (statistics.stdev(v) / math.sqrt(len(v)) if len(v) > 1 else math.nan)


def _nan(x: float) -> float:
    return x if isinstance(x, float) and math.isfinite(x) else math.nan


def summarize(rows: list[dict], floor: float, baseline: str) -> list[dict]:
    """Per estimator and budget (in the rows' order): reps, seconds (mean spent) and seconds_se,
    spp (median), spp_min, spp_max, relmse_median, relmse_mean, relmse_se, relmse_minus_floor (mean
    − floor, NaN within twice the floor), floor_share (floor / mean), efficiency (1 / ((mean −
    floor) · seconds)), efficiency_ratio (vs `baseline` at the same budget, floor-corrected; NaN
    where either is within twice the floor), efficiency_ratio_se (first-order, from the relMSEs'
    standard errors), efficiency_ratio_raw (uncorrected); for each of `OUTLIER_COLUMNS`,
    <name>_mean, <name>_se and <name>_median over the repetitions (NaN where the rows lack it or
    it is NaN in some)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["label"], r["budget"]), []).append(r)
    out = []
    for (label, budget), g in groups.items():
        err = [r["relmse"] for r in g]
        secs = [r["seconds"] for r in g]
        spps = [r["spp"] for r in g]
        mean, se = _mean_se(err)
        s_mean, s_se = _mean_se(secs)
        x = mean - floor if mean > 2 * floor else math.nan
        out.append({"label": label, "budget": budget, "reps": len(g), "seconds": s_mean, "seconds_se": s_se,
                    "spp": float(statistics.median(spps)), "spp_min": min(spps), "spp_max": max(spps),
                    "relmse_median": statistics.median(err), "relmse_mean": mean, "relmse_se": se,
                    "relmse_minus_floor": x, "floor_share": floor / mean if mean > 0 else math.nan,
                    "efficiency": _nan(1.0 / (x * s_mean)) if x > 0 and s_mean > 0 else math.nan})
        for name in OUTLIER_COLUMNS:
            v = [r.get(name, math.nan) for r in g]
            v = v if all(isinstance(x, (int, float)) and math.isfinite(x) for x in v) else []
            m, e = _mean_se(v)
            out[-1].update({f"{name}_mean": m, f"{name}_se": e,
                            f"{name}_median": statistics.median(v) if v else math.nan})
    by = {(s["label"], s["budget"]): s for s in out}
    for s in out:
        b = by.get((baseline, s["budget"]))
        if b is None:
            s["efficiency_ratio"] = s["efficiency_ratio_se"] = s["efficiency_ratio_raw"] = math.nan
            continue
        x, xb = s["relmse_minus_floor"], b["relmse_minus_floor"]
        ratio = (xb * b["seconds"]) / (x * s["seconds"]) if x > 0 and xb > 0 else math.nan
        rel = math.sqrt((s["relmse_se"] / x) ** 2 + (b["relmse_se"] / xb) ** 2) if x > 0 and xb > 0 else math.nan
        s["efficiency_ratio"] = _nan(ratio)
        s["efficiency_ratio_se"] = 0.0 if s is b else _nan(ratio * rel)
        s["efficiency_ratio_raw"] = _nan((b["relmse_mean"] * b["seconds"]) / (s["relmse_mean"] * s["seconds"]))
    return out


def _e(x: float, fmt: str = ".3e") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def format_table(summary: list[dict], baseline: str) -> str:
    """The summary as text, one line per estimator and budget."""
    width = max([22] + [len(s["label"]) + 1 for s in summary])
    head = (f"{'budget':>7} {'estimator':<{width}} {'spp':>7} {'seconds':>8} {'relMSE (mean ± s.e.)':>21} "
            f"{'median':>10} {'worst px':>8} {'trimmed':>10} {'- floor':>10} {'ratio':>13}")
    lines = [head, "-" * len(head)]
    last = None
    for s in sorted(summary, key=lambda s: s["budget"]):
        if last is not None and s["budget"] != last:
            lines.append("")
        last = s["budget"]
        ratio = _e(s["efficiency_ratio"], ".3g")
        if ratio != "-":
            ratio += "x" + (f" ±{s['efficiency_ratio_se']:.2g}" if math.isfinite(s["efficiency_ratio_se"])
                            and s["label"] != baseline else "")
        pm = f"{_e(s['relmse_mean'])} ± {_e(s['relmse_se'], '.1e')}"
        share = s.get("worst_pixel_share_median", math.nan)
        share = f"{100 * share:.1f}%" if math.isfinite(share) else "-"
        lines.append(f"{s['budget']:>6g}s {s['label']:<{width}} {s['spp']:>7.0f} {s['seconds']:>8.2f} {pm:>21} "
                     f"{_e(s['relmse_median']):>10} {share:>8} {_e(s.get('trimmed_relmse_median', math.nan)):>10} "
                     f"{_e(s['relmse_minus_floor']):>10} {ratio:>13}")
    return "\n".join(lines)


def _rotated(items: list, r: int) -> list:
    k = r % len(items)
    return items[k:] + items[:k]


def compare(scene, estimators: dict, *, budgets=DEFAULT_BUDGETS, reps: int = DEFAULT_REPS, seed: int = 0,
            reference=DEFAULT_REFERENCE_SPP, baseline: str | None = None, pass_spp: int = DEFAULT_PASS_SPP,
            progress: bool = True, cache_dir=None, resolution=None) -> CompareResult:
    """Equal-time renders of `estimators` on `scene` (module doc).

    Args:
      scene: a `jaxmcv.Scene`, or a spec for `jaxmcv.load_scene` (with `resolution` (W, H)).
      estimators: {label: estimator}; each is `prepare`d for the scene.
      budgets: render-time budgets in seconds (compilation excluded), sorted ascending.
      reps: independent renders per estimator and budget.
      seed: the renders' keys derive from key(seed) (module doc); the reference's halves use
        seeds seed and seed + 1 in the demo's reference stream.
      reference: the reference's spp (even; rendered, cached in `cache_dir`) or a `Reference`.
      baseline: the label the efficiency ratios are relative to (default: the first).
      pass_spp: samples per pixel of one pass (rounded up to the estimator's stream block).
      progress: a progress bar and step messages on stderr.
      cache_dir: the reference is cached in cache_dir/cache/ (the demo's layout; the command line
        passes --out); None: rendered in a temporary folder and discarded.

    Returns a `CompareResult`.
    """
    import tempfile

    import jax

    from . import metrics
    from .estimators._base import Estimator
    from .progressive import Passes, render_passes
    from .sampling import stream_seed
    from .scene import Scene, load_scene

    t_start = time.perf_counter()
    if not isinstance(estimators, dict) or not estimators:
        raise RenderError(f"estimators must be a non-empty dict {{label: estimator}}, got {estimators!r}")
    for label, est in estimators.items():
        if not isinstance(label, str) or not label:
            raise RenderError(f"estimators: labels must be non-empty strings, got {label!r}")
        if not isinstance(est, Estimator):
            raise RenderError(f"estimators[{label!r}] must be a jaxmcv estimator such as jaxmcv.MC(), got {est!r}")
        if not est.passes_ok:
            raise RenderError(f"estimators[{label!r}]: {est!r} fits on all samples at once, so it cannot render to a "
                              "time budget in passes")
    budgets = _check_budgets(budgets)
    reps = _check_count("reps", reps)
    pass_spp = _check_count("pass_spp", pass_spp)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**32:
        raise RenderError(f"seed must be an integer 0 .. 2^32 - 1, got {seed!r}")
    labels = list(estimators)
    baseline = labels[0] if baseline is None else baseline
    if baseline not in estimators:
        raise RenderError(f"baseline {baseline!r} is not one of the estimators' labels: {', '.join(map(repr, labels))}")
    if not isinstance(reference, Reference):
        _check_count("reference (spp)", reference, 2)
        if reference % 2:
            raise RenderError(f"reference spp must be even (two halves of spp / 2), got {reference}")

    if isinstance(scene, Scene):
        sc, scene_name = scene, scene.info.source
    else:
        sc, scene_name = load_scene(scene, **({"resolution": tuple(resolution)} if resolution else {})), str(scene)
    if not sc.has_lights:
        raise RenderError(f"{scene_name}: the scene has no lights")
    W, H = sc.resolution
    ests = {label: est.prepare(sc) for label, est in estimators.items()}

    if isinstance(reference, Reference):
        ref = reference
        if ref.rgb.shape != (H, W, 3):
            raise RenderError(f"reference: its image is {ref.rgb.shape}, the scene renders (H, W, 3) = {(H, W, 3)}")
    elif cache_dir is None:
        with tempfile.TemporaryDirectory() as tmp:
            ref = render_reference(sc, spp=reference, seed=seed, cache_dir=tmp, pass_spp=pass_spp, progress=progress)
            ref.paths = ()
    else:  # in passes of pass_spp: an MC tree estimator then finds the reference's programs compiled
        ref = render_reference(sc, spp=reference, seed=seed, cache_dir=cache_dir, pass_spp=pass_spp, progress=progress)
    _log(progress, f"reference: {ref.spp} spp, noise floor {ref.noise_floor:.2e}")

    programs, compile_seconds = {}, {}
    warm = stream_seed(jax.random.fold_in(jax.random.key(seed), 0x3A2))
    for label, est in ests.items():
        _log(progress, f"compiling and warming up {label}")
        t0 = time.perf_counter()
        block = est.stream_block
        prog = Passes(sc, est, pass_spp=block * -(-pass_spp // block))
        state = prog.step(prog.init(), warm, 0, prog.pass_spp)
        prog.finalize(state)
        programs[label], compile_seconds[label] = prog, time.perf_counter() - t0

    from tqdm.auto import tqdm

    base_key = jax.random.fold_in(jax.random.key(seed), COMPARE_STREAM)
    rows, images = [], {}
    total = len(budgets) * reps * len(ests)
    bar = tqdm(total=total, unit="render", disable=not progress, leave=False, dynamic_ncols=True)
    caught: dict = {}  # (label, category, first line) -> [message, renders]: shown once, after the bar
    try:
        for b, budget in enumerate(budgets):
            k_b = jax.random.fold_in(base_key, b)
            for r in range(reps):
                key = jax.random.fold_in(k_b, r)
                for label in _rotated(labels, r):
                    bar.set_description(f"{label} {budget:g} s")
                    with warnings.catch_warnings(record=True) as ws:
                        warnings.simplefilter("always")
                        rep = render_passes(sc, ests[label], key=key, seconds=budget,
                                            pass_spp=programs[label].pass_spp, progress=False, programs=programs[label])
                    for w in ws:
                        entry = caught.setdefault((label, w.category, str(w.message)[:40]), [w.message, 0])
                        entry[1] += 1
                    err = float(metrics.relmse(rep.rgb, ref.rgb))
                    out = metrics.outliers(rep.rgb, ref.rgb)
                    rows.append({"label": label, "budget": budget, "rep": r, "seconds": rep.seconds, "spp": rep.spp,
                                 "passes": rep.passes, "relmse": err, "relmse_minus_floor": err - ref.noise_floor,
                                 "efficiency": 1.0 / (err * rep.seconds) if err > 0 else math.inf,
                                 **{k: getattr(out, k) for k in OUTLIER_COLUMNS}})
                    if b == len(budgets) - 1 and r == 0:
                        images[label] = rep
                    bar.update(1)
    finally:
        bar.close()
        for (label, category, _), (message, n) in caught.items():
            warnings.warn(f"{label}: {message}" + (f" (and in {n - 1} more of its renders)" if n > 1 else ""),
                          category, stacklevel=2)
    order = {label: i for i, label in enumerate(labels)}
    rows.sort(key=lambda r: (order[r["label"]], r["budget"], r["rep"]))
    return CompareResult(
        scene=scene_name, resolution=(W, H), lights=sc.num_lights, budgets=budgets, reps=reps, seed=int(seed),
        pass_spp=pass_spp, baseline=baseline, estimators={label: repr(e) for label, e in ests.items()}, rows=rows,
        summary=summarize(rows, ref.noise_floor, baseline), reference=ref, images=images,
        compile_seconds=compile_seconds, total_seconds=time.perf_counter() - t_start,
        device=str(jax.devices()[0]), jax_version=jax.__version__)


# --------------------------------------------------------------------------------------------
# the files


def relative_error_map(rgb, ref) -> np.ndarray:
    """(H, W): sqrt of the mean over channels of (rgb − ref)² / (ref² + ε), a pixel's relative RMS
    error (dimensionless); its square's mean over pixels is the image's relMSE."""
    from .metrics import relative_squared_error

    return np.sqrt(relative_squared_error(rgb, ref)).astype(np.float32)


def log_error_maps(errors: dict) -> tuple[dict, float, float]:
    """{label: (H, W) per-pixel relative squared error (`metrics.relative_squared_error`)} ->
    ({label: log10 of it, float32}, lo, hi): one scale for all, hi = log10 of the largest finite
    positive error of any map, lo = hi − LOGERR_DECADES; errors below 10^lo (0 included) are shown
    at lo, non-finite ones stay non-finite (black)."""
    pos = [m[np.isfinite(m) & (m > 0)] for m in errors.values()]
    pos = np.concatenate(pos) if pos else np.zeros(0)
    hi = float(np.log10(pos.max())) if pos.size else 0.0
    lo = hi - LOGERR_DECADES
    out = {}
    for label, m in errors.items():
        m = np.asarray(m, np.float64)
        with np.errstate(invalid="ignore"):
            v = np.where(np.isfinite(m), np.log10(np.maximum(m, 10.0**lo)), m)
        out[label] = v.astype(np.float32)
    return out, lo, hi


def _slugs(labels: list[str]) -> dict[str, str]:
    from .demo import _slug

    taken, out = {"reference"}, {}
    for label in labels:
        base = _slug(label).replace("=", "-") or "estimator"
        slug, i = base, 2
        while slug in taken:
            slug, i = f"{base}-{i}", i + 1
        taken.add(slug)
        out[label] = slug
    return out


def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    return x


def _write_csv(path, records: list[dict]) -> None:
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(records[0]))
        w.writeheader()
        for r in records:
            w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.6), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png_bytes(fig) -> bytes:
    import io as bytes_io

    buf = bytes_io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def plot_convergence(result: CompareResult) -> bytes:
    """relMSE (mean ± standard error over repetitions) against the mean seconds spent, log-log,
    one line per estimator, with the reference's noise floor; PNG bytes."""
    fig = _figure()
    ax = fig.add_subplot()
    for label in result.labels:
        s = sorted((x for x in result.summary if x["label"] == label), key=lambda x: x["budget"])
        se = [x["relmse_se"] if math.isfinite(x["relmse_se"]) else 0.0 for x in s]
        ax.errorbar([x["seconds"] for x in s], [x["relmse_mean"] for x in s], yerr=se, marker="o", ms=4, capsize=3,
                    label=label)
    ax.axhline(result.reference.noise_floor, color="0.5", ls=":", lw=1, label="reference noise floor")
    ax.set_xscale("log")
    ax.set_yscale("log", nonpositive="clip")
    ax.set_xlabel("render time (s, compilation excluded)")
    ax.set_ylabel("relMSE")
    W, H = result.resolution
    ax.set_title(f"{result.scene} at {W}x{H}: equal-time convergence", fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8)
    return _png_bytes(fig)


def plot_efficiency(result: CompareResult) -> bytes:
    """The floor-corrected efficiency ratio vs the baseline (± first-order standard error) against
    the budget, one line per estimator; PNG bytes."""
    fig = _figure()
    ax = fig.add_subplot()
    for label in result.labels:
        s = sorted((x for x in result.summary if x["label"] == label), key=lambda x: x["budget"])
        se = [x["efficiency_ratio_se"] if math.isfinite(x["efficiency_ratio_se"]) else 0.0 for x in s]
        ax.errorbar([x["budget"] for x in s], [x["efficiency_ratio"] for x in s], yerr=se, marker="o", ms=4,
                    capsize=3, label=label)
    ax.axhline(1.0, color="0.5", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("time budget (s)")
    ax.set_ylabel(f"efficiency vs {result.baseline} (floor-corrected)")
    ax.set_title("equal-time efficiency ratio (> 1: better than the baseline)", fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8)
    return _png_bytes(fig)


def write(result: CompareResult, out_dir) -> dict:
    """Write `result` into the folder `out_dir` (created) as one `io.OutputSet`, results.json last.

    Files: results.csv (one row per render), summary.csv, results.json (everything, with each
    file's SHA-256), convergence.png, efficiency.png, images/reference.exr (RGB, the halves as
    layers half_a and half_b, and its variance) and .png; per estimator, repetition 0 at the
    largest budget: images/<slug>.exr (RGB, variance, relerr and stats.* layers), .png,
    .relerr.png (`relative_error_map`, one scale shared by all estimators), .logerr.png (log10 of
    the per-pixel relative squared error, `log_error_maps`, one scale shared by all) and for MCV
    .cvs.png (the CVs per pixel, one shared scale); and index.html (the viewer, `jaxmcv.viewer`:
    every image inlined, the worst pixels of each estimator listed and marked on its log-error
    map). Returns the JSON written."""
    from . import io, metrics, viewer

    out = check_out_dir(out_dir, "out_dir")
    (out / "images").mkdir(exist_ok=True)
    slugs = _slugs(result.labels)
    ref = result.reference.rgb
    errmaps = {label: relative_error_map(rep.rgb, ref) for label, rep in result.images.items()}
    finite = [m[np.isfinite(m)] for m in errmaps.values()]
    finite = np.concatenate(finite) if finite else np.zeros(1)
    err_hi = float(np.percentile(finite, RELERR_PERCENTILE)) if finite.size else 1.0
    err_hi = err_hi if err_hi > 0 else 1.0
    cvs = {label: np.asarray(rep.stats["num_clusters"]) for label, rep in result.images.items()
           if "num_clusters" in rep.stats}
    cv_hi = float(max((np.max(v) for v in cvs.values()), default=1.0)) or 1.0
    rse = {label: metrics.relative_squared_error(rep.rgb, ref) for label, rep in result.images.items()}
    logmaps, log_lo, log_hi = log_error_maps(rse)
    images, panels = {}, []
    with io.OutputSet(out / "results.json") as files:
        r_exr, r_png = out / "images" / "reference.exr", out / "images" / "reference.png"
        layers = {f"half_{'ab'[h]}": x for h, x in enumerate(result.reference.halves)}
        if result.reference.variance is not None:
            layers["variance"] = result.reference.variance
        io.write_exr(files.stage(r_exr), ref, channels=layers, atomic=False)
        io.write_png(files.stage(r_png), ref, atomic=False)
        panels.append({"label": "reference", "info": f"MC tree, {result.reference.spp} spp (two halves)",
                       "image": ref, "maps": {}})
        summ = {(s["label"], s["budget"]): s for s in result.summary}
        top = result.budgets[-1]
        for label in result.labels:
            rep = result.images[label]
            slug = slugs[label]
            exr, png = out / "images" / f"{slug}.exr", out / "images" / f"{slug}.png"
            err_png = out / "images" / f"{slug}.relerr.png"
            layers = {"variance": np.asarray(rep.variance), "relerr": errmaps[label]}
            layers.update({f"stats.{k}": v for k, v in rep.stats.items()})
            io.write_exr(files.stage(exr), rep.rgb, channels=layers, atomic=False)
            io.write_png(files.stage(png), rep.rgb, atomic=False)
            io.write_colormap_png(files.stage(err_png), errmaps[label], vmin=0.0, vmax=err_hi, cmap=RELERR_CMAP,
                                  atomic=False)
            log_png = out / "images" / f"{slug}.logerr.png"
            io.write_colormap_png(files.stage(log_png), logmaps[label], vmin=log_lo, vmax=log_hi, cmap=LOGERR_CMAP,
                                  atomic=False)
            outl = metrics.outliers_of_map(rse[label])
            worst = [{"x": x, "y": y, "error": e, "share": sh} for x, y, e, sh in
                     metrics.worst_pixels(rse[label], max(outl.worst_count, LOGERR_LISTED))]
            err = float(next(r["relmse"] for r in result.rows
                             if r["label"] == label and r["budget"] == top and r["rep"] == 0))
            entry = {"exr": str(exr.relative_to(out)), "png": str(png.relative_to(out)),
                     "relerr_png": str(err_png.relative_to(out)), "logerr_png": str(log_png.relative_to(out)),
                     "budget": top, "rep": 0, "spp": rep.spp, "seconds": rep.seconds, "relmse": err,
                     "outliers": outl.as_dict(), "worst_pixels": worst}
            maps = {"relerr": {"values": errmaps[label], "cmap": RELERR_CMAP, "vmin": 0.0, "vmax": err_hi,
                               "title": "relative error"},
                    "logerr": {"values": logmaps[label], "cmap": LOGERR_CMAP, "vmin": log_lo, "vmax": log_hi,
                               "title": "rel. squared error", "log10": True}}
            if label in cvs:
                cv_png = out / "images" / f"{slug}.cvs.png"
                io.write_colormap_png(files.stage(cv_png), cvs[label], vmin=0.0, vmax=cv_hi, cmap=CV_CMAP, atomic=False)
                n = cvs[label]
                entry["cvs_png"] = str(cv_png.relative_to(out))
                entry["cvs"] = {"mean": float(np.mean(n)), "min": float(np.min(n)), "max": float(np.max(n))}
                maps["cvs"] = {"values": n, "cmap": CV_CMAP, "vmin": 0.0, "vmax": cv_hi, "title": "CVs per pixel"}
            images[label] = entry
            s = summ[(label, top)]
            panels.append({"label": label, "maps": maps, "image": np.asarray(rep.rgb),
                           "info": f"{rep.spp} spp, {rep.seconds:.2f} s, relMSE {err:.3e}; worst px "
                                   f"{_e(100 * outl.worst_pixel_share, '.1f')}%, trimmed {_e(outl.trimmed_relmse)}; "
                                   f"ratio at {top:g} s: {_e(s['efficiency_ratio'], '.3g')}",
                           "outliers": {"pixels": worst, "count": outl.worst_count,
                                        "worst_share": outl.worst_share}})
        _write_csv(files.stage(out / "results.csv"), result.rows)
        _write_csv(files.stage(out / "summary.csv"), result.summary)
        plots = [("convergence", plot_convergence(result)), ("efficiency", plot_efficiency(result))]
        for name, png_bytes in plots:
            Path(files.stage(out / f"{name}.png")).write_bytes(png_bytes)
        W, H = result.resolution
        html = viewer.build_html(title=f"jaxmcv compare: {result.scene} at {W}x{H}", panels=panels, plots=plots,
                                 table=result.table(), notes="\n".join(result.notes()))
        with open(files.stage(out / "index.html"), "w", encoding="utf-8") as f:
            f.write(html)
        ref_meta = {"spp": result.reference.spp, "noise_floor": result.reference.noise_floor,
                    "noise_floor_variance": result.reference.noise_floor_variance,
                    "halves": list(result.reference.paths), "reused": result.reference.reused,
                    "seconds": result.reference.seconds, "exr": str(r_exr.relative_to(out)),
                    "png": str(r_png.relative_to(out)), "estimator": "MC tree (independent)"}
        data = _json_safe({
            "scene": result.scene, "resolution": list(result.resolution), "lights": result.lights,
            "budgets": result.budgets, "reps": result.reps, "seed": result.seed, "pass_spp": result.pass_spp,
            "baseline": result.baseline, "estimators": result.estimators, "reference": ref_meta,
            "rows": result.rows, "summary": result.summary, "images": images,
            "colour_scales": {"relerr": {"cmap": RELERR_CMAP, "vmin": 0.0, "vmax": err_hi,
                                         "percentile": RELERR_PERCENTILE},
                              "cvs": {"cmap": CV_CMAP, "vmin": 0.0, "vmax": cv_hi},
                              "logerr": {"cmap": LOGERR_CMAP, "vmin": log_lo, "vmax": log_hi, "log10": True,
                                         "decades": LOGERR_DECADES}},
            "compile_seconds": result.compile_seconds, "total_seconds": result.total_seconds,
            "device": result.device, "jax_version": result.jax_version,
        })
        files.commit(data)
    return data
