"""jaxmcv: Monte Carlo estimators for many-light direct illumination in JAX.

Public names: load_scene, Scene, render, compile_render, Estimate, render_passes, RenderReport,
trace, occluded, Hit, the estimators MC, RMC, MCV, TreeSplit (adaptive light-tree splitting) and
OptimalMIS (optimal MIS weights) and their protocol Estimator, sweep and SweepTable (studies over
parameters and keys), tune and TuneHistory (gradient tuning of MCV's
cluster weights), the metrics module, the errors SceneError and RenderError, and compiler_options
(the XLA options jaxmcv compiles with: pass them to your own ``jax.jit`` around a render).

Each name is imported on first use (PEP 562), so `import jaxmcv` and the command line start
without loading JAX until they need it (a Ctrl-C while starting up is then one line, not a
traceback from inside an import).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> the module that defines it
_WHERE = {
    "metrics": None,
    "RenderError": "errors", "SceneError": "errors",
    "Estimator": "estimators._base", "MC": "estimators._mc", "MCV": "estimators._mcv", "RMC": "estimators._rmc",
    "TreeSplit": "estimators._split", "OptimalMIS": "estimators._omis",
    "Replicates": "estimators._replicates",
    "Hit": "geometry", "occluded": "geometry", "trace": "geometry",
    "Estimate": "_rendering", "compile_render": "_rendering", "render": "_rendering",
    "RenderReport": "progressive", "render_passes": "progressive",
    "Scene": "scene", "load_scene": "scene",
    "SweepTable": "_sweeping", "sweep": "_sweeping",
    "compiler_options": "_xla",
    "choose_order": "pilot",
    "TuneHistory": "tuning", "tune": "tuning",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module 'jaxmcv' has no attribute {name!r}")
    where = _WHERE[name]
    value = importlib.import_module(f".{name}" if where is None else f".{where}", __name__)
    if where is not None:
        value = getattr(value, name)
    globals()[name] = value   # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
