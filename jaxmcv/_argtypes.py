"""argparse value types shared by the command line and the estimator registry (no JAX: the parser
is built before anything heavy loads). Each raises `argparse.ArgumentTypeError` saying what was
expected."""

from __future__ import annotations

import argparse
import math

# The most samples per pixel of a render (and of a pass): sample indices are int32, and a render's
# last pass may run past its count by up to a pass (jaxmcv._rendering.check_render_args).
MAX_SPP = 2**30


def positive(kind):
    """An argparse type: a `kind` (int or float) > 0."""
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            v = None
        if v is None or not v > 0:
            raise argparse.ArgumentTypeError(f"expected a positive {kind.__name__}, got {text!r}")
        return v

    return parse


def non_negative(text: str) -> float:
    """An argparse type: a finite float >= 0."""
    try:
        v = float(text)
    except ValueError:
        v = None
    if v is None or not 0 <= v < math.inf:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def count(most: int, why: str):
    """An argparse type: an integer 1 .. `most`, the limit named with `why` in the error."""
    def parse(text):
        v = positive(int)(text)
        if v > most:
            raise argparse.ArgumentTypeError(f"expected at most {most} ({why}), got {text!r}")
        return v

    return parse


def spp(text: str) -> int:
    """Samples per pixel: 1 .. `MAX_SPP`."""
    return count(MAX_SPP, "2^30 samples per pixel: sample indices are int32")(text)


def interval(text: str) -> float:
    """A finite number of seconds >= 0 (0: every time)."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0 <= v < math.inf:
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds >= 0, got {text!r}")
    return v


def seconds(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0 < v < math.inf:
        raise argparse.ArgumentTypeError(f"expected a positive, finite number of seconds, got {text!r}")
    return v


def seed(text: str) -> int:
    """A PRNG seed 0 .. 2^32 - 1."""
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v < 2**32:
        raise argparse.ArgumentTypeError(f"expected an integer 0 .. 2^32 - 1, got {text!r}")
    return v


def order(text: str):
    """A polynomial order 0..6, or 'auto'."""
    if text == "auto":
        return text
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 6:
        raise argparse.ArgumentTypeError(f"expected an integer 0..6 or 'auto', got {text!r}")
    return v


def alpha(text: str):
    """A CV weight: a number, or 'optimal'."""
    if text == "optimal":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'optimal', got {text!r}") from None


_UNITS = {"": 1, "B": 1, "K": 10**3, "KB": 10**3, "M": 10**6, "MB": 10**6, "G": 10**9, "GB": 10**9,
          "T": 10**12, "TB": 10**12, "KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40}


def size(text: str) -> int:
    """A memory size in bytes: a number with an optional unit, KB, MB, GB, TB (powers of 1000, as
    jaxmcv prints sizes) or KiB, MiB, GiB, TiB (powers of 1024), e.g. 4GB, 512MB, 1.5GiB."""
    t = text.strip().upper()
    num = t.rstrip("KMGTIB")
    unit = t[len(num):]
    try:
        v = float(num) * _UNITS[unit]
    except (ValueError, KeyError):
        v = math.nan
    if not 1 <= v < math.inf:
        raise argparse.ArgumentTypeError(f"expected a size such as 4GB, 512MB or a number of bytes, got {text!r}")
    return int(v)


def coordinator(text: str) -> str:
    """A coordinator address HOST:PORT (jax.distributed's process 0), PORT 1 .. 65535; an IPv6 host
    in brackets, [::1]:1234."""
    host, sep, port = text.rpartition(":")
    ok = (sep and host and not any(c.isspace() for c in host) and host.count("[") == host.count("]")
          and port.isascii() and port.isdigit() and len(port) <= 5 and 1 <= int(port) <= 65535)
    if not ok:
        shown = text if len(text) <= 80 else text[:80] + f"... ({len(text)} characters)"
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with a PORT 1 .. 65535, e.g. localhost:1234, "
                                         f"got {shown!r}")
    return text
