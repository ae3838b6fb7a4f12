"""Estimators: the protocol every estimator implements (`Estimator`, `Batch`), the estimators MC,
RMC, MCV, TreeSplit and OptimalMIS, the `Replicates` of any of them, the registry that names them and their command-line options (`register`, `option`,
`make_estimator`: a new estimator registers itself the same way), MCV's cluster tools
(`cluster_maps`, `resolve_max_clusters`, `cut_stats`), and the regression machinery shared by RMC
and MCV (bases, statistics, LS, SGD, CVs)."""

from ._base import Batch, Estimator
from ._basis import Basis, evaluate, features, integral
from ._cluster_stats import cut_stats
from ._mc import MC
from ._mcv import MCV
from ._prepass import cluster_maps, resolve_max_clusters
from ._registry import ESTIMATORS, Option, make_estimator, option, register, unregister
from ._regression import (DEFAULT_RIDGE, Stats, crossfit_estimate, crossfit_masks, cv_estimate, fit_ls,
                          fit_mask, optimal_alpha, sgd_fit, solve_ls, stats_cv_estimate, stats_init,
                          stats_mean, stats_merge, stats_optimal_alpha, stats_update)
from ._replicates import Replicates
from ._rmc import RMC
from ._omis import OptimalMIS
from ._split import TreeSplit

__all__ = ["Batch", "DEFAULT_RIDGE", "Basis", "ESTIMATORS", "Estimator", "MC", "MCV", "OptimalMIS", "Option", "RMC", "Replicates", "Stats", "TreeSplit",
           "cluster_maps", "crossfit_estimate", "crossfit_masks", "cut_stats", "cv_estimate", "evaluate",
           "features", "fit_ls", "fit_mask", "integral", "make_estimator", "optimal_alpha", "option", "register",
           "resolve_max_clusters", "sgd_fit", "solve_ls", "stats_cv_estimate", "stats_init", "stats_mean",
           "stats_merge", "stats_optimal_alpha", "stats_update", "unregister"]
