"""The Table 1 analogue of the paper for one scene and MCV configuration (`cut_stats`): the light
cuts' size and the CVs per pixel over the pixels whose rep points hit, and the memory they need."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ._clusters import max_clusters_bound
from ._prepass import cluster_maps


def cut_stats(scene, mcv) -> dict:
    """The Table 1 analogue for one scene and MCV configuration: lights, regime, the mean cut size
    and the number of CVs per pixel (over the pixels whose rep points hit), and the coefficient
    memory the resolved ``max_clusters`` needs against the worst case. The CVs per pixel include
    the E extra lights' clusters (``extra_lights``); ``max_clusters`` and its bound are the area
    lights' cap (E = 0 without extra lights; N = 0 with extra lights only)."""
    maps = cluster_maps(scene, mcv)
    seen = maps["rep_hits"] > 0
    n = maps["num_clusters"][seen] if seen.any() else np.zeros(1)
    cut = maps["mean_cut_size"][seen] if seen.any() else np.zeros(1)
    N, E = scene.num_lights, mcv.num_extra(scene)
    K = mcv.basis.num_coeffs
    slots = int(np.max(maps["num_clusters"])) - E
    bound = N if mcv.per_light(scene) else max_clusters_bound(N, mcv.rep_points, mcv.max_cut)
    resolved = mcv if mcv.per_light(scene) else mcv.with_max_clusters(slots)
    shapes = jax.tree_util.tree_leaves(jax.eval_shape(lambda: resolved.init(scene, jnp.zeros((1,), jnp.int32))))
    state = int(sum(math.prod(a.shape) * np.dtype(a.dtype).itemsize for a in shapes))
    return {
        "render_state_bytes_per_pixel": state, "render_state_bytes": state * int(seen.size),
        "lights": N, "extra_lights": E, "regime": "per-light" if mcv.per_light(scene) else "light tree",
        "pixels": int(seen.size), "pixels_with_a_hit": int(seen.sum()),
        "mean_cut_size": float(np.mean(cut)), "cut_size_range": [float(np.min(cut)), float(np.max(cut))],
        "mean_cvs": float(np.mean(n)), "cv_range": [int(np.min(n)), int(np.max(n))],
        "max_clusters": slots, "max_clusters_bound": int(bound), "coefficients_per_cv": int(K),
        "coefficient_bytes_per_pixel": (slots + E) * K * 4, "worst_case_bytes_per_pixel": (int(bound) + E) * K * 4,
        "maps": maps,
    }
