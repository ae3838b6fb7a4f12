"""Estimators: the protocol every estimator implements (`Estimator`, `Batch`), and the regression
machinery shared by RMC and MCV (bases, statistics, LS, SGD, CVs)."""

from ._base import Batch, Estimator
from ._basis import Basis, evaluate, features, integral
from ._regression import (DEFAULT_RIDGE, Stats, crossfit_estimate, crossfit_masks, cv_estimate, fit_ls,
                          fit_mask, optimal_alpha, sgd_fit, solve_ls, stats_cv_estimate, stats_init,
                          stats_mean, stats_merge, stats_optimal_alpha, stats_update)

__all__ = ["Batch", "DEFAULT_RIDGE", "Basis", "Estimator", "Stats", "crossfit_estimate", "crossfit_masks", "cv_estimate",
           "evaluate", "features", "fit_ls", "fit_mask", "integral", "optimal_alpha", "sgd_fit",
           "solve_ls", "stats_cv_estimate", "stats_init", "stats_mean", "stats_merge",
           "stats_optimal_alpha", "stats_update"]
