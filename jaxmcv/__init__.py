"""jaxmcv: Monte Carlo estimators for many-light direct illumination in JAX.

Public names: load_scene, trace, occluded, Scene, Hit, SceneError, RenderError.
"""

from .errors import RenderError, SceneError
from .scene import Scene, load_scene

__version__ = "0.1.0"


def __getattr__(name):
    # The tracer is imported on first use so that `import jaxmcv` stays light.
    if name in ("trace", "occluded", "Hit"):
        from . import geometry

        return getattr(geometry, name)
    raise AttributeError(f"module 'jaxmcv' has no attribute {name!r}")


__all__ = ["Hit", "RenderError", "Scene", "SceneError", "load_scene", "occluded", "trace"]
