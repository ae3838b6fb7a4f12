"""Ctrl-C on the command line: one line and exit code 130, never a traceback, and never lost.

`handled` installs, for the duration of a command, a SIGINT handler that records the request and
then raises KeyboardInterrupt as Python's own does. Python cannot raise it everywhere: in a
garbage-collection callback (JAX registers one) it is reported as "Exception ignored" and dropped,
and the render went on to its end. The handler's record survives that: `check`, which
`render_passes` calls after every pass (having saved its checkpoint), raises it again, and the unraisable report of a dropped
KeyboardInterrupt is not printed. Outside `handled` (a library user's own process) `check` never
raises.
"""

from __future__ import annotations

import contextlib
import signal
import sys

_requested = False


def _handler(signum, frame):
    global _requested
    _requested = True
    raise KeyboardInterrupt


def _quiet_unraisable(default):
    def hook(unraisable):
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            default(unraisable)
    return hook


@contextlib.contextmanager
def handled():
    """Within: Ctrl-C raises KeyboardInterrupt and is remembered (module doc); restored after."""
    global _requested
    _requested = False
    previous, hook = signal.signal(signal.SIGINT, _handler), sys.unraisablehook
    sys.unraisablehook = _quiet_unraisable(hook)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = hook
        _requested = False


def requested() -> bool:
    """Whether Ctrl-C was pressed under `handled` (even if Python dropped its KeyboardInterrupt)."""
    return _requested


def check() -> None:
    """Raise KeyboardInterrupt if Ctrl-C was pressed under `handled` (even if it was dropped)."""
    if _requested:
        raise KeyboardInterrupt
