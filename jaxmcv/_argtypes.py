"""argparse value types shared by the command line and the estimator registry (no JAX: the parser
is built before anything heavy loads). Each raises `argparse.ArgumentTypeError` saying what was
expected."""

from __future__ import annotations

import argparse
import math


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
