"""Errors users see: each names the file, the line or argument, and what was expected."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene file or built-in spec is wrong.

    ``where`` is "path:line" (or "path", or a built-in spec), ``message`` says what was found and
    what was expected. str(e) reads "path:line: message".
    """

    def __init__(self, where: str, message: str):
        self.where = str(where)
        self.message = message
        super().__init__(f"{self.where}: {message}" if where else message)


class RenderError(ValueError):
    """A render request cannot be carried out (bad argument, scene without lights, ...)."""


class VarianceUnavailableWarning(UserWarning):
    """A render's variance could not be estimated (fewer than 2 samples per pixel): it is NaN."""


class TuningWarning(UserWarning):
    """`jaxmcv.tune`'s variance model disagrees with renders of the weights it chose."""


class UnfittedWarning(UserWarning):
    """A control-variate estimator cannot fit most of its CVs at the budget it was given."""
