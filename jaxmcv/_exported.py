"""Render programs kept across processes as `jax.export` artefacts, so that a warm start skips
tracing them.

JAX's persistent compilation cache (`compile_cache`) keeps XLA's executables, keyed by the lowered
program: every process must still trace and lower a program to find its entry, and for MCV that
is most of a warm start (benchmarks/RESULTS.md, "Compile time through the CLI"). `prepare` keeps
the lowered program itself, serialised by `jax.export`, in ``<compilation cache>/jaxmcv-export``,
keyed by everything that determines it: the program's name and static arguments, the structure
(static fields included) and shapes of its arguments, jaxmcv's source, the JAX version, the backend
and JAX's configuration. A later process with the same key deserialises it and only compiles the
call to it, which XLA's cache then answers.

Used only where it is exact and possible: a compilation cache folder is configured, one device
and one process, no traced-parameter guard (`eqx.error_if`), and a program without host callbacks
(`tracer="embree"` programs cannot be exported); anything else, or an unreadable entry, takes the
plain path (`jitted.trace`), as does ``JAXMCV_EXPORT_CACHE=0``. Deleting the folder is always safe.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import pickle
from pathlib import Path

import jax

from . import _xla

FOLDER = "jaxmcv-export"
ENV = "JAXMCV_EXPORT_CACHE"   # 0: trace every program (the folder is not used)
_unexportable: set[str] = set()   # keys of the programs whose export failed in this process (host callbacks)


@functools.cache
def _source_digest() -> str:
    """A digest of jaxmcv's Python sources (an edit gives new keys)."""
    h = hashlib.sha256()
    root = Path(__file__).parent
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


@functools.cache
def _jaxlib_version() -> str:
    try:
        return importlib.metadata.version("jaxlib")
    except importlib.metadata.PackageNotFoundError:
        return ""


def folder() -> Path | None:
    """Where exported programs are kept: under JAX's compilation cache folder, if one is set and
    ``JAXMCV_EXPORT_CACHE`` is not 0."""
    d = jax.config.jax_compilation_cache_dir
    return Path(d) / FOLDER if d and os.environ.get(ENV, "1") != "0" else None


def _key(name: str, static: dict, args) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(args)
    avals = [(tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False))) for a in leaves]
    config = sorted((k, repr(v)) for k, v in jax.config.values.items() if isinstance(v, (bool, int, float, str)))
    dev = jax.devices()[0]
    parts = (name, repr(sorted(static.items())), str(treedef), repr(avals), _source_digest(), jax.__version__,
             _jaxlib_version(), dev.platform, dev.device_kind, repr(config),
             repr(sorted(_xla.compiler_options().items())))
    return hashlib.sha256("\x00".join(parts).encode()).hexdigest()


class Flat:
    """A compiled program over flattened arguments, called with the original pytrees."""

    def __init__(self, compiled, out_tree):
        self.compiled, self.out_tree = compiled, out_tree

    def __call__(self, *args):
        return jax.tree_util.tree_unflatten(self.out_tree, self.compiled(*jax.tree_util.tree_leaves(args)))

    def memory_analysis(self):
        return self.compiled.memory_analysis()


class Program:
    """A program about to be compiled: ``out_shapes`` (a pytree of ShapeDtypeStructs) and
    `compile()` -> a callable taking the arguments as given to `prepare`."""

    def __init__(self, out_shapes, compile_fn, exported: bool):
        self.out_shapes, self._compile, self.exported = out_shapes, compile_fn, exported

    def compile(self):
        return self._compile()


def _shapes(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), tree)


def _from_exported(exp, out_shapes, args, donate_args: tuple[int, ...], fun_name: str) -> Program:
    leaves = jax.tree_util.tree_leaves(args)
    sizes = [len(jax.tree_util.tree_leaves(a)) for a in args]
    starts = [sum(sizes[:i]) for i in range(len(args))]
    donate = tuple(j for i in donate_args for j in range(starts[i], starts[i] + sizes[i]))
    out_tree = jax.tree_util.tree_structure(out_shapes)

    def run(*leaves):
        return exp.call(*leaves)

    run.__name__ = run.__qualname__ = fun_name   # XLA's cache names its entry after the program, as a traced one

    def compile_fn():
        call = jax.jit(run, donate_argnums=donate, compiler_options=_xla.compiler_options())
        return Flat(call.lower(*_shapes(leaves)).compile(), out_tree)

    return Program(out_shapes, compile_fn, True)


def prepare(jitted, name: str, args: tuple, static: dict, donate_args: tuple[int, ...] = ()) -> Program:
    """The program ``jitted(*args, **static)`` (a `_xla.jit` whose static arguments are ``static``),
    from the export folder where its key is kept, else traced (module doc); ``donate_args``: the
    positions in ``args`` whose buffers the program may reuse (as the jit's donate_argnums)."""
    d = folder()
    usable = (d is not None and jax.process_count() == 1
              and static.get("devices", 1) == 1 and not static.get("guard", False)
              and all(hasattr(a, "shape") and hasattr(a, "dtype") for a in jax.tree_util.tree_leaves(args)))
    key = _key(name, static, args) if usable else None
    if usable and key not in _unexportable:
        path = d / f"{name}-{key[:32]}"
        try:
            exp = jax.export.deserialize(bytearray(path.with_suffix(".exp").read_bytes()))
            out_shapes = pickle.loads(path.with_suffix(".out").read_bytes())
            return _from_exported(exp, out_shapes, args, donate_args, jitted._fun.__name__)
        except Exception:   # absent, unreadable or from an incompatible JAX: export it anew
            pass
        leaves, treedef = jax.tree_util.tree_flatten(args)
        out_box = []

        def flat(*lv):
            out = jitted._fun(*jax.tree_util.tree_unflatten(treedef, lv), **static)
            out_box.append(_shapes(out))
            return jax.tree_util.tree_leaves(out)

        try:
            exp = jax.export.export(jax.jit(flat))(*_shapes(leaves))
            blob = exp.serialize()
        except Exception:   # host callbacks (the Embree tracer) and the like cannot be exported
            _unexportable.add(key)
        else:
            out_shapes = out_box[-1]
            try:
                d.mkdir(parents=True, exist_ok=True)
                for suffix, data in ((".exp", bytes(blob)), (".out", pickle.dumps(out_shapes))):
                    tmp = path.with_suffix(f"{suffix}.{os.getpid()}.tmp")
                    tmp.write_bytes(data)
                    os.replace(tmp, path.with_suffix(suffix))
            except OSError:   # a read-only cache: the program still runs
                pass
            return _from_exported(exp, out_shapes, args, donate_args, jitted._fun.__name__)
    traced = jitted.trace(*args, **static)
    return Program(_shapes(traced.out_info), lambda: traced.lower().compile(), False)
