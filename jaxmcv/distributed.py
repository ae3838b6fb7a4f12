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

Waits and failures. Left to itself, JAX's runtime waits 300 s for a process that never comes and
then aborts with a native stack, and when a process dies mid-render the others abort the same way
at its heartbeat timeout (after the exit of the one that noticed first waited for it in the
shutdown barrier). Its failures are `LOG(FATAL)`s in native threads, which Python cannot catch, and
the one hook it has (the client's `missed_heartbeat_callback`) cannot take a Python function in
jax 0.10.2 (nanobind has no caster for the `absl::Status` it passes: `std::bad_cast`). So every
wait on the other processes has a deadline here, `timeout` (`--distributed-timeout`): joining at
`initialize`, each collective (`agree`, `gather`), and the synchronised shutdown at exit; JAX's own
timeouts are set past it. A wait that passes its deadline, or a collective that fails (gloo reports
a dead peer's closed connection at once), ends the process with one line on stderr, naming the
other process and the checkpoint to resume from, and exit status `EXIT_STATUS`, by `os._exit`: a
normal exit would wait for the lost process in JAX's shutdown barrier. The deadline is how long a
process waits for the others, so it must exceed the time by which they can fall behind (compiling
from an empty cache while this one reads the cache, writing the outputs at the end). Not covered:
when process 0, which runs JAX's coordination service, dies, the others' error polling aborts them
at once, from a native thread: JAX's fatal message comes, and the line here follows only when
gloo's error reaches Python before the abort ends the process.
"""

from __future__ import annotations

import atexit
import math
import os
import socket
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import jax
import numpy as np

from .errors import RenderError

DEFAULT_TIMEOUT = 300.0
MAX_TIMEOUT = 86400.0   # a day: JAX's own timeouts, set past ours, stay within its int32 milliseconds
EXIT_STATUS = 2         # as the CLI's other one-line errors
_NOTICE_AFTER = 1.0     # seconds of waiting to join before saying what for
_JAX_MARGIN = 10        # JAX's own initialization timeout: ours plus this (whole seconds)
_JAX_NEVER = 7 * 86400  # JAX's heartbeat and shutdown timeouts: past any of ours

_timeout = DEFAULT_TIMEOUT
_checkpoint: Path | None = None
_me, _count = 0, 1


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, *, timeout: float = DEFAULT_TIMEOUT,
               checkpoint: str | os.PathLike | None = None) -> None:
    """`jax.distributed.initialize`, with CPU collectives by gloo. Arguments left None are read by
    JAX from its environment (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID, or a
    cluster's own variables such as SLURM's).

    `timeout` (seconds) bounds every wait on the other processes from here on: joining (after a
    second of waiting, a line on stderr says for what), each collective of `agree` and `gather`,
    and the shutdown at exit. Past it, or when a collective fails because another process died,
    the process prints one line (`jaxmcv: error: ...`, naming `checkpoint`, the render's
    resumable state, if given) and ends with `os._exit(EXIT_STATUS)`: JAX's runtime would abort it
    natively instead."""
    address = coordinator if coordinator is not None else os.environ.get("JAX_COORDINATOR_ADDRESS")
    if address is not None:
        _check_address(address, "--coordinator" if coordinator is not None else "JAX_COORDINATOR_ADDRESS")
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not 0 < timeout <= MAX_TIMEOUT:
        raise RenderError(f"--distributed-timeout {timeout!r}: expected a positive number of seconds, at most "
                          f"{MAX_TIMEOUT:g} (a day)")
    if process_id is not None and (process_id < 0 or (num_processes is not None and process_id >= num_processes)):
        raise RenderError(f"--process-id {process_id}: expected 0 .. {'N' if num_processes is None else num_processes} - 1")
    global _timeout, _checkpoint, _me, _count
    _timeout, _checkpoint = float(timeout), None if checkpoint is None else Path(checkpoint)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")

    me = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    count = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    who = f"process {'?' if me is None else me} of {'?' if count is None else count}"
    at = f" at {address}" if address else ""
    if me == 0:
        what = ("the other processes" if count is None else
                f"the other {count - 1} process{'es' * (count != 2)}") + f" to join{at}"
    else:
        what = f"the coordinator{at}" + (" and the other processes" if count is None or count > 2 else "")

    def failed() -> str:
        if me == 0:
            return (f"{who}: not every process joined{at} within {_timeout:g} s (--distributed-timeout); start "
                    f"each of the others with the same --coordinator and --num-processes, and its --process-id")
        return f"{who}: {_probe(address)}"

    _watchdog.arm(_timeout, failed, notice=(min(_NOTICE_AFTER, _timeout / 2), f"jaxmcv: {who} waiting for {what} "
                                            f"(up to {_timeout:g} s, --distributed-timeout)"))
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id, initialization_timeout=math.ceil(_timeout) + _JAX_MARGIN,
                                   heartbeat_timeout_seconds=_JAX_NEVER, shutdown_timeout_seconds=_JAX_NEVER)
    except (RuntimeError, ValueError) as e:
        raise RenderError(f"--distributed: jax.distributed.initialize failed: {_reason(e)}") from None
    finally:
        _watchdog.disarm()
    from jax._src import distributed as jax_distributed   # the process and count JAX settled on

    state = jax_distributed.global_state
    _me = int(getattr(state, "process_id", me or 0))
    _count = int(getattr(state, "num_processes", count or 1))
    atexit.register(_at_exit)   # runs before JAX's own handler (registered at import), which shuts down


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

            with _exchange():
                return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def agree(flag: bool) -> bool:
    """Process 0's `flag`, on every process (itself with one process)."""
    if not multiprocess():
        return bool(flag)
    from jax.experimental import multihost_utils

    with _exchange():
        return bool(multihost_utils.broadcast_one_to_all(np.int32(bool(flag))))


# -- deadlines ---------------------------------------------------------------------------------

class _Watchdog:
    """One daemon thread that ends the process when a deadline passes (`arm` ... `disarm`), with
    an optional notice printed on the way. Arming and disarming take a lock and no thread start,
    so a collective pays microseconds."""

    def __init__(self):
        self._cond = threading.Condition()
        self._deadline = self._message = self._notice = self._thread = None

    def arm(self, seconds: float, message, notice: tuple[float, str] | None = None) -> None:
        """End the process in `seconds` with the line `message()` unless disarmed first; print
        `notice[1]` after `notice[0]` seconds."""
        with self._cond:
            now = time.monotonic()
            self._deadline, self._message = now + seconds, message
            self._notice = None if notice is None else (now + notice[0], notice[1])
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="jaxmcv-distributed-watchdog", daemon=True)
                self._thread.start()
            self._cond.notify()

    def disarm(self) -> None:
        with self._cond:
            self._deadline = self._message = self._notice = None

    def _run(self) -> None:
        with self._cond:
            while True:
                if self._deadline is None:
                    self._cond.wait()
                    continue
                now = time.monotonic()
                if self._notice is not None and now >= self._notice[0]:
                    _write(self._notice[1])
                    self._notice = None
                if now >= self._deadline:
                    try:
                        message = self._message()
                    except Exception as e:   # a message must not keep the process waiting
                        message = f"{_who()}: stopped waiting for the other processes ({_reason(e)})"
                    _fail(message)
                wake = self._deadline if self._notice is None else min(self._deadline, self._notice[0])
                self._cond.wait(wake - now)


_watchdog = _Watchdog()


@contextmanager
def _exchange():
    """Around a collective of a multi-process render: if it fails (a peer's connection closed) or
    does not return within the timeout, one line and `os._exit`."""
    _watchdog.arm(_timeout, lambda: f"{_who()}: {_others()} did not answer within {_timeout:g} s "
                                    f"(--distributed-timeout); {_resume()}")
    try:
        yield
    except (RuntimeError, ValueError) as e:   # jax.errors.JaxRuntimeError, gloo's errors
        _fail(f"{_who()}: lost {_others()}, which stopped or cannot be reached ({_reason(e)}); {_resume()}")
    finally:
        _watchdog.disarm()


def _at_exit() -> None:
    """JAX's exit handler, next, waits in a barrier for every process: bound it too."""
    if _count > 1:
        _watchdog.arm(_timeout, lambda: f"{_who()}: the other processes did not reach the end within "
                                        f"{_timeout:g} s (--distributed-timeout) of this one; stopped waiting for them")


def _who() -> str:
    return f"process {_me} of {_count}"


def _others() -> str:
    others = [i for i in range(_count) if i != _me]
    if len(others) == 1:
        return f"process {others[0]}"
    if len(others) > 8:
        return f"one of the other {len(others)} processes"
    return f"one of processes {', '.join(map(str, others))}"


def _resume() -> str:
    if _checkpoint is None:
        return "the render cannot go on"
    try:
        exists = _checkpoint.exists()
    except OSError:
        exists = False
    if exists:
        return f"re-run the same command on every process to resume from the checkpoint {_checkpoint}"
    return f"no checkpoint was written yet ({_checkpoint}): re-running the same command on every process starts over"


def _probe(address: str | None) -> str:
    """Why process k > 0 did not join: nothing listens at the coordinator's address, or something
    does (process 0 is up, another process is missing)."""
    within = f"within {_timeout:g} s (--distributed-timeout)"
    if not address:
        return f"the coordinator (from the cluster's environment) did not answer {within}"
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=1.0).close()
    except OSError:
        return f"no coordinator answered at {address} {within}; is process 0 started, with the same --coordinator?"
    return f"the coordinator at {address} is up, but not every process joined {within}"


def _check_address(address: str, where: str) -> None:
    from ._argtypes import coordinator

    try:
        coordinator(address)
    except Exception as e:   # argparse.ArgumentTypeError
        raise RenderError(f"{where}: {e}") from None


def _env_int(name: str) -> int | None:
    try:
        return int(os.environ[name])
    except (KeyError, ValueError):
        return None


def _reason(e: BaseException) -> str:
    """An exception's first line, bounded (gloo and gRPC messages run long)."""
    text = (str(e).strip().splitlines() or [type(e).__name__])[0].removeprefix("UNKNOWN: ")
    return text if len(text) <= 200 else text[:200] + "..."


def _write(line: str) -> None:
    try:
        sys.stderr.flush()
    except Exception:
        pass
    os.write(2, (line + "\n").encode("utf-8", "replace"))


def _fail(message: str) -> None:
    """One line, and the end of the process, now: what would run on a normal exit (JAX's shutdown
    barrier) waits for the others."""
    try:
        sys.stdout.flush()
    except Exception:
        pass
    _write(f"jaxmcv: error: {message}")
    os._exit(EXIT_STATUS)
