"""Light selection: uniform, power, and the light tree (Conty Estevez & Kulla 2018; paper §5.3.1).

Host: `build_light_tree(lights)`, `power_table(lights)`. Device kernels (one shading point, vmap
outside): `uniform_sample`/`uniform_pmf`, `power_sample`/`power_pmf`, `sample`/`pmf` (tree),
`importance`/`node_importance` (paper Eq. 24) and `light_cut` (light cuts for the MCV clusters).
Light indices are always in the original order of `scene.lights`.
"""

from ._cut import Cut, cut_slot, light_cut, node_error, node_stats
from ._importance import importance, node_importance
from ._simple import PowerTable, power_pmf, power_sample, power_table, uniform_pmf, uniform_sample
from ._tree import first_child_prob, pmf, sample
from ._tree_build import LightTree, build_light_tree

__all__ = ["Cut", "LightTree", "PowerTable", "build_light_tree", "cut_slot", "first_child_prob", "importance",
           "light_cut", "node_error", "node_importance", "node_stats", "pmf", "power_pmf", "power_sample",
           "power_table", "sample", "uniform_pmf", "uniform_sample"]
