"""Error metrics on linear HDR images (docs/design.md §2).

relMSE is the paper's metric (from its supplemental tools): the mean over pixels and channels of
(test − ref)² / (ref² + ε) with ε = 1e-2.

Beside it, what sees outliers (numpy, on the host; the comment block below defines them): the
per-pixel relative squared error (`relative_squared_error`), the share of the relMSE held by the
worst pixel and by the worst 0.1% of the pixels, and the relMSE without that 0.1% (`outliers`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

EPSILON = 1e-2


def _check(test, ref):
    test, ref = jnp.asarray(test), jnp.asarray(ref)
    if test.shape != ref.shape:
        raise ValueError(f"test image has shape {test.shape} but the reference has {ref.shape}")
    return test, ref


def relmse(test: Float[Array, "H W 3"], ref: Float[Array, "H W 3"], epsilon: float = EPSILON) -> Float[Array, ""]:
    """Mean over pixels and channels of (test − ref)² / (ref² + epsilon)."""
    test, ref = _check(test, ref)
    return jnp.mean((test - ref) ** 2 / (ref**2 + epsilon))


def mse(test: Float[Array, "H W 3"], ref: Float[Array, "H W 3"]) -> Float[Array, ""]:
    """Mean over pixels and channels of (test − ref)²."""
    test, ref = _check(test, ref)
    return jnp.mean((test - ref) ** 2)


def efficiency(relmse_value, seconds) -> Float[Array, ""]:
    """Monte Carlo efficiency 1 / (relMSE · seconds); higher is better."""
    return 1.0 / (jnp.asarray(relmse_value) * jnp.asarray(seconds))


# --------------------------------------------------------------------------------------------
# outliers: what a whole-image mean hides (numpy, float64, on the host)
#
# relMSE is a mean over pixels, so a handful of pixels can decide it (issue 30: one pixel held 95%
# of an estimator's relMSE). These figures say how much of it the worst pixels hold, and what the
# rest of the image measures. All work on the per-pixel relative squared error e_p (below), whose
# mean over the N pixels is `relmse`:
#
#   worst_pixel_share = max_p e_p / Σ_p e_p
#   worst_share       = (sum of the k largest e_p) / Σ_p e_p,  k = worst_count(N)
#   trimmed_relmse    = (sum of the N − k smallest e_p) / (N − k)
#
# k = ⌈N · WORST_FRACTION⌉ = ⌈N / 1000⌉ (integer arithmetic), so at least one pixel: 1 for
# N ≤ 1000, 3 for 48×48 = 2304, 17 for 128×128. Ties need no rule: the k largest values, and so
# every figure, are the same whichever of several equal pixels is counted among them.
#
# Non-finite e_p (a NaN or inf pixel) count as the largest: the shares are NaN (the total is not
# finite), the trimmed relMSE is finite when at most k pixels are. A total of 0 (the image equals
# the reference) gives NaN shares. N = k (one pixel) gives a NaN trimmed relMSE.
#
# The reference's noise floor (what its own noise adds to every relMSE, `jaxmcv.compare`) is not
# subtracted from any of them: `jaxmcv compare` takes it off the relMSE's mean for the efficiency
# ratio only. The trimmed relMSE still contains about the floor (the floor is a mean over all
# pixels, the pixels removed are chosen by the estimate's error), so read it against the floor
# printed beside it; the shares are of the raw relMSE, floor included.

WORST_FRACTION = 1e-3  # the worst 0.1% of the pixels


def relative_squared_error(test, ref, epsilon: float = EPSILON) -> np.ndarray:
    """(H, W, 3) test and reference -> (H, W) float64: per pixel, the mean over channels of
    (test − ref)² / (ref² + epsilon). Its mean over pixels is `relmse` (the same ε); the compare
    viewer's `relerr` layer is its square root."""
    test, ref = np.asarray(test, np.float64), np.asarray(ref, np.float64)
    if test.shape != ref.shape:
        raise ValueError(f"test image has shape {test.shape} but the reference has {ref.shape}")
    if test.ndim < 1:
        raise ValueError("expected images with a channel axis, got scalars")
    return np.mean((test - ref) ** 2 / (ref**2 + epsilon), axis=-1)


def worst_count(n_pixels: int, fraction: float = WORST_FRACTION) -> int:
    """How many pixels are the worst `fraction` of `n_pixels`: ⌈n · fraction⌉, at least 1 (for
    the default 0.1%, exactly ⌈n / 1000⌉ in integers)."""
    n = int(n_pixels)
    if n < 1:
        raise ValueError(f"need at least one pixel, got {n_pixels!r}")
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    if fraction == WORST_FRACTION:
        return max(1, -(-n // 1000))
    return max(1, min(n, math.ceil(n * fraction - 1e-9)))


def _sorted_errors(errors) -> np.ndarray:
    """The per-pixel errors, flattened and sorted ascending (NaN last)."""
    e = np.sort(np.asarray(errors, np.float64).ravel())
    if e.size == 0:
        raise ValueError("an error map with no pixels")
    return e


def _share(part: float, total: float) -> float:
    return float(part / total) if math.isfinite(total) and total > 0 else math.nan


def worst_pixel_share(errors) -> float:
    """max_p e_p / Σ_p e_p of a per-pixel error map (any shape; `relative_squared_error`): the
    share of the image's relMSE held by its worst pixel (1/N when all pixels are equal)."""
    e = _sorted_errors(errors)
    return _share(e[-1], float(np.sum(e)))


def worst_share(errors, fraction: float = WORST_FRACTION) -> float:
    """The share of Σ_p e_p held by the k = `worst_count`(N, fraction) largest e_p."""
    e = _sorted_errors(errors)
    k = worst_count(e.size, fraction)
    return _share(float(np.sum(e[e.size - k:])), float(np.sum(e)))


def trimmed_relmse(errors, fraction: float = WORST_FRACTION) -> float:
    """The mean of e_p over the N − k pixels left when the k = `worst_count`(N, fraction) largest
    are removed: the relMSE "without the worst 0.1%" (NaN when N = k)."""
    e = _sorted_errors(errors)
    k = worst_count(e.size, fraction)
    return float(np.mean(e[:e.size - k])) if e.size > k else math.nan


class Outliers(NamedTuple):
    """The outlier figures of one image (module comment above for their definitions)."""

    relmse: float              # mean of e_p over all N pixels
    worst_pixel_share: float   # max e_p / Σ e_p
    worst_share: float         # the k largest e_p / Σ e_p
    trimmed_relmse: float      # mean of the N − k smallest e_p
    worst_count: int           # k

    def as_dict(self) -> dict:
        return self._asdict()


def outliers_of_map(errors, fraction: float = WORST_FRACTION) -> Outliers:
    """`Outliers` of a per-pixel error map e (any shape, N = e.size; `relative_squared_error`)."""
    e = _sorted_errors(errors)
    n, k = e.size, worst_count(e.size, fraction)
    total = float(np.sum(e))
    return Outliers(relmse=total / n, worst_pixel_share=_share(e[-1], total),
                    worst_share=_share(float(np.sum(e[n - k:])), total),
                    trimmed_relmse=float(np.mean(e[:n - k])) if n > k else math.nan, worst_count=k)


def outliers(test, ref, epsilon: float = EPSILON, fraction: float = WORST_FRACTION) -> Outliers:
    """`Outliers` of a (H, W, 3) test image against its (H, W, 3) reference: relMSE, the shares
    of it held by the worst pixel and by the worst 0.1% (k = ⌈N / 1000⌉ of the N = H·W pixels),
    and the relMSE of the other N − k pixels. Its relmse equals `relmse(test, ref)` (in float64)."""
    return outliers_of_map(relative_squared_error(test, ref, epsilon), fraction)


def worst_pixels(errors, count: int) -> list[tuple[int, int, float, float]]:
    """The `count` largest pixels of an (H, W) error map, largest first, as (x, y, e_p, share of
    Σ e_p); ties in the order of the pixels (row-major)."""
    e = np.asarray(errors, np.float64)
    if e.ndim != 2:
        raise ValueError(f"expected an (H, W) map, got shape {e.shape}")
    flat = e.ravel()
    key = np.where(np.isnan(flat), np.inf, flat)
    order = np.argsort(-key, kind="stable")[:max(0, min(int(count), flat.size))]
    total = float(np.sum(flat))
    W = e.shape[1]
    return [(int(i % W), int(i // W), float(flat[i]), _share(float(flat[i]), total)) for i in order]
