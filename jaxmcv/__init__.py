"""jaxmcv: Monte Carlo estimators for many-light direct illumination in JAX.

Public names: load_scene, render, Estimate, trace, occluded, Hit, the estimators MC, RMC and MCV and
their protocol Estimator, tune (gradient tuning of MCV's cluster weights), the metrics module, and
the errors SceneError and RenderError.
"""

from . import metrics
from .errors import RenderError, SceneError
from .estimators._base import Estimator
from .estimators._mc import MC
from .estimators._mcv import MCV
from .estimators._rmc import RMC
from .geometry import Hit, occluded, trace
from .render import Estimate, render
from .scene import Scene, load_scene
from .sweep import SweepTable, sweep
from .tuning import TuneHistory, tune

__version__ = "0.1.0"

__all__ = ["MC", "MCV", "RMC", "Estimate", "Estimator", "Hit", "RenderError", "Scene", "SceneError", "load_scene", "metrics",
           "occluded", "render", "sweep", "SweepTable", "trace", "tune", "TuneHistory"]
