"""One interface over the light selectors: uniform, power and light tree (docs/design.md §3).

`select(scene, name, p, n, u) -> (light, pmf)` and `selection_pmf(scene, name, p, n, light)` are
separate pure functions that agree: the MC estimator uses the first, MIS the second.
"""

from __future__ import annotations

from jaxtyping import Array, Float, Int

from ..model import Scene
from . import _simple, _tree

SELECTORS = ("uniform", "power", "tree")


def select(scene: Scene, name: str, p: Float[Array, "3"], n: Float[Array, "3"], u: Float[Array, ""]):
    """Choose a light for shading point p (normal n) from one uniform u: (light, pmf)."""
    if name == "uniform":
        return _simple.uniform_sample(scene.num_lights, u)
    if name == "power":
        return _simple.power_sample(scene.power_table, u)
    if name == "tree":
        return _tree.sample(scene.light_tree, p, n, u)
    raise ValueError(f"light_sampler={name!r}; expected one of {SELECTORS}")


def selection_pmf(scene: Scene, name: str, p: Float[Array, "3"], n: Float[Array, "3"], light: Int[Array, ""]):
    """The pmf with which `select` picks `light` at p."""
    if name == "uniform":
        return _simple.uniform_pmf(scene.num_lights, light)
    if name == "power":
        return _simple.power_pmf(scene.power_table, light)
    if name == "tree":
        return _tree.pmf(scene.light_tree, p, n, light)
    raise ValueError(f"light_sampler={name!r}; expected one of {SELECTORS}")
