"""Many processes (hosts) on JAX's own multi-process runtime, `jax.distributed`.

After `initialize`, `jax.devices()` holds every process's devices, and a render splits its tiles
over all of them (`jaxmcv._rendering.map_tiles`): each process runs the same program on its share,
the collectives (gloo on CPU) bring the image together, and every process gets the whole image
(`gather`), of which process 0 writes the outputs (`jaxmcv render --distributed`). Decisions that
a process takes from its own clock or files (a time budget's next pass, when to write a
checkpoint, whether to resume from one, stopping after a Ctrl-C) are process 0's, broadcast to the
others (`agree`), so every process runs the same passes and collectives. Outputs and checkpoints
need a filesystem all processes share. A checkpoint gathers the whole state onto every process
(process 0 writes it), so each needs memory for all of it then.
"""

from __future__ import annotations

import jax
import numpy as np

from .errors import RenderError


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """`jax.distributed.initialize`, with CPU collectives by gloo. Arguments left None are read by
    JAX from its environment (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID, or a
    cluster's own variables such as SLURM's)."""
    if process_id is not None and (process_id < 0 or (num_processes is not None and process_id >= num_processes)):
        raise RenderError(f"--process-id {process_id}: expected 0 .. {'N' if num_processes is None else num_processes} - 1")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    except (RuntimeError, ValueError) as e:
        raise RenderError(f"--distributed: jax.distributed.initialize failed: {e}") from None


def multiprocess() -> bool:
    return jax.process_count() > 1


def is_main() -> bool:
    """Process 0: the one that writes outputs and shows progress."""
    return jax.process_index() == 0


def gather(tree):
    """Every array of `tree` as a NumPy array of its whole value on this process (an all-gather
    where the array spans several processes)."""
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def agree(flag: bool) -> bool:
    """Process 0's `flag`, on every process (itself with one process)."""
    if not multiprocess():
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.int32(bool(flag))))
