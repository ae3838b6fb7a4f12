"""The estimator protocol: `init` / `accumulate` / `finalize` over one stream of samples.

A render of N samples per pixel is, per tile of P pixels,

    state = est.init(scene, pixels)                      # key-independent work (MCV: its clusters)
    state = est.accumulate(scene, state, pixels, batch)  # any number of times, batches in any split
    rgb, variance, stats = est.finalize(scene, state, pixels)

`state` is a pytree of arrays with a leading P axis (the per-pixel sufficient statistics of
every sample so far; `jaxmcv.rendering` keeps it per image between passes and in checkpoints).
A batch holds samples [i0, i0 + S) of each pixel's one stream (`jaxmcv.sampling`), so P passes of
N/P samples and one call of N give the same state up to float rounding, and the fits in
`finalize` see all N samples whatever the passes. Every method is a pure function of its
arguments, traced under `jit` (`render` runs all three in one program; `render_passes` compiles
`accumulate` once and calls it per pass).
"""

from __future__ import annotations

import abc
import functools
import inspect

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PyTree

from ..errors import RenderError


# Domains of traced parameters, (predicate, what is expected): the predicates use only comparisons
# and abs, so they hold for Python and NumPy numbers and for JAX tracers alike (NaN fails each).
FINITE = (lambda v: abs(v) < np.inf, "a finite number")
POSITIVE = (lambda v: (abs(v) < np.inf) & (v > 0), "a finite number > 0")
NONNEGATIVE = (lambda v: (abs(v) < np.inf) & (v >= 0), "a finite number >= 0")
UNIT_INTERVAL = (lambda v: (v >= 0) & (v <= 1), "a number in [0, 1]")


class Batch(eqx.Module):
    """Samples [i0, i0 + S) of P pixels' streams.

    u (P, S, DIM): the primary samples (`jaxmcv.sampling`); t (P, S): the progressive stratified
    1-D stream for cluster allocation (`sampling.allocation_uniforms`); index (S,): the global
    sample indices; valid (S,): False for padding past the requested sample count."""

    u: Float[Array, "P S DIM"]
    t: Float[Array, "P S"]
    index: Int[Array, " S"]
    valid: Bool[Array, " S"]


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _refuse_gradient(x, message: str):
    """x, whose derivative is refused: differentiating through it raises RenderError(message)."""
    return x


@_refuse_gradient.defjvp
def _refuse_gradient_jvp(message, primals, tangents):
    raise RenderError(message)


class Estimator(eqx.Module):
    """An estimator of the pixel radiance (module doc for the protocol).

    Subclasses declare ``sampler`` ("independent" or "stratified"; a static field) and implement
    `init`, `accumulate` and `finalize`. `prepare(scene)` returns the estimator resolved for a
    scene (default: itself)."""

    sampler: eqx.AbstractVar[str]

    def prepare(self, scene) -> "Estimator":
        return self

    def constructor_args(self) -> dict:
        """The constructor's arguments that rebuild this estimator, read from its fields of the same
        names (a subclass whose field holds an argument in another form overrides this)."""
        names = [n for n in inspect.signature(type(self)).parameters if n != "self"]
        return {n: getattr(self, n) for n in names if n in self.__dataclass_fields__}

    def replace(self, **changes) -> "Estimator":
        """A copy with `changes`, rebuilt by the constructor from `constructor_args`, so every value
        is validated as a new estimator's are: the one way jaxmcv copies an estimator with a change."""
        return type(self)(**{**self.constructor_args(), **changes})

    def check(self, scene) -> None:
        """Host-side checks of this estimator against `scene` before a render (default: none)."""

    def fit_warnings(self, scene, spp: int, stats: dict | None = None) -> list[str]:
        """What the user must hear about fits this render cannot make (default: nothing): from the
        budget alone (`stats` None, before a render) or from a finished render's concrete stats."""
        return []

    @property
    def domains(self) -> dict:
        """{traced parameter: (predicate on its value, "what is expected")}: the domains `guarded`
        enforces, also under jit and after `eqx.tree_at` (which bypasses the constructor)."""
        return {}

    def guarded(self) -> "Estimator":
        """This estimator with each traced parameter checked against its domain: concrete values
        on the host (RenderError naming the parameter), traced ones by `eqx.error_if` (the program
        stops with the same message when it runs)."""
        est = self
        for name, (ok, what) in self.domains.items():
            v = getattr(self, name)
            msg = f"{type(self).__name__}: {name} must be {what}"
            if isinstance(v, jax.core.Tracer):
                v = eqx.error_if(v, ~ok(v), msg)
                est = eqx.tree_at(lambda e, n=name: getattr(e, n), est, v)
            elif not bool(np.all(ok(np.asarray(v)))):
                raise RenderError(f"{msg}, got {np.asarray(v)!r}")
        return est

    @property
    def no_gradient(self) -> dict:
        """{traced parameter: why a render's gradient in it is not the gradient of the expected
        loss}: the parameters `refusing_gradients` refuses to differentiate (default none)."""
        return {}

    def refusing_gradients(self) -> "Estimator":
        """This estimator with each `no_gradient` parameter passed through an identity whose JVP
        raises a RenderError naming it (at trace time, only when jax.grad or jax.jvp actually
        differentiates with respect to it; values, vmap and the other parameters' gradients are
        unchanged). Render programs apply it; `jaxmcv.tune` reads the same weights unrefused."""
        est = self
        for name, why in self.no_gradient.items():
            v = getattr(est, name)
            if isinstance(v, jax.Array):
                est = eqx.tree_at(lambda e, n=name: getattr(e, n), est,
                                  _refuse_gradient(v, f"{type(self).__name__}: no gradient in {name}: {why}"))
        return est

    def needs_guard(self) -> bool:
        """Whether a program must check this estimator's parameters when it runs: some are traced
        (under the caller's jit or grad). Concrete ones are checked on the host by `guarded` before
        a render, and a program without `eqx.error_if` holds no host callback, so JAX's persistent
        compilation cache can keep it (it skips programs with callbacks)."""
        return any(isinstance(getattr(self, n), jax.core.Tracer) for n in self.domains)

    @property
    def base(self) -> "Estimator":
        """The estimator whose fits and options a render reports: itself, or the one a wrapper
        (`jaxmcv.Replicates`) runs."""
        return self

    @property
    def replicates(self) -> int:
        """How many independent streams the samples interleave (`jaxmcv.Replicates`; default 1)."""
        return 1

    def check_budget(self, spp: int) -> None:
        """Host-side checks of a sample budget before a render (default: none)."""

    @property
    def stream_block(self) -> int:
        """Passes must hold a multiple of this many samples (e.g. an SGD's batch size)."""
        return 1

    def pixel_layout(self, resolution: tuple[int, int]) -> np.ndarray | None:
        """The order in which a render's tiles take the pixels of a W × H image: slot → pixel id
        (L,), each pixel at least once (a repeat of it is a padding slot the estimator knows), or
        None for row-major order (the default). MCV's blocks keep each block in one tile."""
        return None

    @property
    def tile_group(self) -> int:
        """A tile holds a multiple of this many slots of `pixel_layout` (MCV's blocks: B²)."""
        return 1

    @property
    def passes_ok(self) -> bool:
        """Whether the estimate can be accumulated over several passes (False for a fit that
        needs all samples at once)."""
        return True

    @abc.abstractmethod
    def init(self, scene, pixels: Int[Array, " P"]) -> PyTree:
        """The empty state of P pixels (and any key-independent per-pixel work)."""

    @abc.abstractmethod
    def accumulate(self, scene, state: PyTree, pixels: Int[Array, " P"], batch: Batch) -> PyTree:
        """The state with the valid samples of `batch` added."""

    @abc.abstractmethod
    def finalize(self, scene, state: PyTree, pixels: Int[Array, " P"]
                 ) -> tuple[Float[Array, "P 3"], Float[Array, "P 3"], dict]:
        """(rgb (P, 3), variance of the estimate (P, 3), stats {name: (P,)})."""
