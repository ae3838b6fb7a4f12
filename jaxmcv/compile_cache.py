"""JAX's persistent compilation cache for the command line: compiled programs kept on disk, so
that a second run of the same render skips most of its compilation.

The folder is ``$JAXMCV_COMPILE_CACHE``, else ``$XDG_CACHE_HOME/jaxmcv/xla``, else
``~/.cache/jaxmcv/xla``; `jaxmcv render` and `jaxmcv reference` use it unless given
``--no-compile-cache`` or another ``--compile-cache DIR``. JAX reads the setting when it first
compiles, so `enable` must run before anything is compiled in the process (the CLI calls it first
thing); later calls change nothing. Entries are keyed by the program, the JAX version and the
device, so a stale one is never used; deleting the folder is always safe.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "JAXMCV_COMPILE_CACHE"


def default_dir() -> Path:
    """The cache folder (module doc)."""
    if os.environ.get(ENV):
        return Path(os.environ[ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxmcv" / "xla"


def enable(path) -> str | None:
    """Point JAX's persistent compilation cache at `path` (created if needed). Returns None, or why
    the cache is off (a folder that cannot be created or written): a render works without it."""
    import jax

    path = Path(path).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK):
            raise PermissionError(f"{path} is not writable")
    except OSError as e:
        return f"the compilation cache {path} is off ({e.strerror or e}); compiling from scratch"
    jax.config.update("jax_compilation_cache_dir", str(path))
    return None
