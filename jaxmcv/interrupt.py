"""Ctrl-C and SIGTERM on the command line: one line and exit code 128 + the signal's number (130,
143), never a traceback, and never lost.

`handled` installs, for the duration of a command, a handler of SIGINT and SIGTERM that records the
request and then raises KeyboardInterrupt as Python's own does for SIGINT. Python cannot raise it
everywhere: in a garbage-collection callback (JAX registers one) it is reported as "Exception
ignored" and dropped, and the render went on to its end. The handler's record survives that:
`check`, which `render_passes` calls after every pass (having saved its checkpoint), raises it
again, and the unraisable report of a dropped KeyboardInterrupt is not printed.

Within `deferred` (a render's pass, the writing of its outputs) a signal is only recorded: the
pass ends, the render saves its checkpoint and then stops (`check`), so a SIGTERM from a job
scheduler loses nothing. A second Ctrl-C within it raises at once.

`after_command` covers the rest of the process's life (the interpreter's teardown, JAX's exit
hooks): a signal then ends the process at once with the command's exit code, its work done,
instead of a traceback from whatever Python was running. Outside `handled` (a library user's own
process) `check` never raises.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys

SIGNALS = (signal.SIGINT, signal.SIGTERM)

_requested: int = 0    # the signal received under `handled` (0: none)
_deferring = 0         # depth of `deferred`
_closing = False       # `handled` is restoring the previous handlers: record only


def _handler(signum, frame):
    global _requested
    again = _requested == signal.SIGINT and signum == signal.SIGINT
    _requested = _requested or signum
    if _closing or (_deferring and not again):
        return
    raise KeyboardInterrupt


def _quiet_unraisable(default):
    def hook(unraisable):
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            default(unraisable)
    return hook


@contextlib.contextmanager
def handled():
    """Within: SIGINT and SIGTERM raise KeyboardInterrupt and are remembered (module doc);
    restored after."""
    global _requested, _closing
    _requested, _closing = 0, False
    previous = {s: signal.signal(s, _handler) for s in SIGNALS}
    hook = sys.unraisablehook
    sys.unraisablehook = _quiet_unraisable(hook)
    try:
        yield
    finally:
        _closing = True   # a signal while the handlers are restored is recorded, not raised here
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook = hook
        _requested, _closing = 0, False


@contextlib.contextmanager
def deferred():
    """Within: a signal is recorded and acted on by the next `check` (module doc)."""
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1


def requested() -> bool:
    """Whether SIGINT or SIGTERM arrived under `handled` (even if Python dropped its KeyboardInterrupt)."""
    return bool(_requested)


def signal_number() -> int:
    """The signal that arrived under `handled` (0: none)."""
    return int(_requested)


def exit_code(signum: int | None = None) -> int:
    """The shell's exit code of a command stopped by `signum` (default: the one received; SIGINT)."""
    return 128 + int(signum or _requested or signal.SIGINT)


def check() -> None:
    """Raise KeyboardInterrupt if a signal arrived under `handled` (even if it was dropped)."""
    if _requested:
        raise KeyboardInterrupt


def after_command(code: int) -> None:
    """From now on SIGINT and SIGTERM end the process at once with `code` (module doc)."""
    def finish(signum, frame):
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)

    for s in SIGNALS:
        signal.signal(s, finish)
