"""XLA compiler options for jaxmcv's programs, and `jit`, a `jax.jit` that applies them.

On the CPU, XLA hands reductions and dot products over short axes (the 3 of a vector) to
YNNPACK, one library call per operation, which the surrounding element-wise work cannot fuse
with; turned off (``xla_cpu_experimental_ynn_fusion_type`` empty), XLA emits them into its own
loop fusions (benchmarks/xla_options.py measures what that changes). The option applies to the programs jaxmcv compiles; a render called inside your own
``jax.jit`` gets your program's options, so pass ``compiler_options=jaxmcv.compiler_options()``
there for the same code.
"""

from __future__ import annotations

import functools

import jax

_CPU = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def compiler_options() -> dict:
    """The XLA options jaxmcv compiles with on this backend: `_CPU` on a CPU whose XLA knows
    them (a probe compile, once per process), else none."""
    if jax.default_backend() != "cpu":
        return {}
    try:
        jax.jit(lambda x: x + 1, compiler_options=_CPU).lower(1.0).compile()
    except Exception:  # an XLA without the option: compile as JAX would
        return {}
    return dict(_CPU)


class _Jit:
    """`jax.jit(fun, **kw)` with `compiler_options()`, built on first use (the backend is known
    then, and importing jaxmcv stays free of JAX's start-up). Called inside another trace (your
    ``jax.jit``, ``jax.grad``, ``jax.vmap``), where XLA compiles the outer program with its own
    options and JAX refuses options on a nested jit, it is the plain ``jax.jit``."""

    def __init__(self, fun, kw):
        functools.update_wrapper(self, fun)
        self._fun, self._kw, self._jitted, self._plain = fun, kw, None, jax.jit(fun, **kw)

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fun, compiler_options=compiler_options(), **self._kw)
        return self._jitted

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            return self._plain(*args, **kwargs)
        try:
            return self._get()(*args, **kwargs)
        except ValueError as e:   # inside a trace that closed over every argument
            if "top-level" not in str(e):
                raise
            return self._plain(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._get().lower(*args, **kwargs)

    def trace(self, *args, **kwargs):
        return self._get().trace(*args, **kwargs)


def jit(fun=None, **kw):
    """`jax.jit` with jaxmcv's compiler options; as ``@jit`` or ``@jit(static_argnames=...)``."""
    if fun is None:
        return lambda f: _Jit(f, kw)
    return _Jit(fun, kw)
