"""The estimator registry: every estimator's name, the command-line options it takes and how it is
built from them. `jaxmcv render`, `reference` and `compare` know the estimators only from here, so
a new estimator is one module that subclasses `Estimator` and calls `register` at import:

    register("mine", build=lambda a: Mine(order=a.order, sampler=a.sampler),
             takes=("order", "sampler"), help="my estimator")

`takes` lists option names (argparse dests) in the order `compare` reports them. Options are
declared once, by `option` (the shared ones below; an estimator declares its own in its module), and
an option given with an estimator that does not take it is an error (`check_given`), never silently
ignored. An option may apply only when another has one value (``only_with``: --lr with --solver
sgd); an estimator's own default for an option whose command-line default is None goes in
``defaults`` (MCV solves by SGD unless told otherwise).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Callable

from .._argtypes import alpha, order, positive
from ..errors import SceneError


@dataclasses.dataclass(frozen=True)
class Option:
    """One command-line option: its dest, the `add_argument` arguments, and (``only_with``) the
    (dest, value) it applies under."""

    dest: str
    kwargs: dict
    only_with: tuple[str, str] | None = None

    @property
    def flag(self) -> str:
        return "--" + self.dest.replace("_", "-")

    @property
    def boolean(self) -> bool:
        return self.kwargs.get("action") in ("store_true", argparse.BooleanOptionalAction)


@dataclasses.dataclass(frozen=True)
class Entry:
    """A registered estimator: ``build(namespace) -> Estimator`` from the parsed options it takes."""

    name: str
    build: Callable
    takes: tuple[str, ...]
    help: str
    defaults: dict = dataclasses.field(default_factory=dict)
    why_not: dict = dataclasses.field(default_factory=dict)  # dest -> why this estimator does not take it


OPTIONS: dict[str, Option] = {}
ESTIMATORS: dict[str, Entry] = {}


def option(dest: str, only_with: tuple[str, str] | None = None, **kwargs) -> Option:
    """Declare an option (once; a second declaration must be identical) and return it."""
    new = Option(dest, kwargs, only_with)
    old = OPTIONS.setdefault(dest, new)
    if old != new:
        raise ValueError(f"option --{dest.replace('_', '-')} is declared twice, differently")
    return old


def register(name: str, *, build: Callable, takes: tuple[str, ...], help: str, defaults: dict | None = None,
             why_not: dict | None = None) -> Entry:
    """Register an estimator under `name` (module doc). Raises ValueError for a taken name or an
    undeclared option."""
    if name in ESTIMATORS:
        raise ValueError(f"an estimator named {name!r} is already registered")
    unknown = [d for d in takes if d not in OPTIONS]
    if unknown:
        raise ValueError(f"estimator {name!r} takes undeclared options {unknown}; declare them with option()")
    entry = Entry(name, build, tuple(takes), help, dict(defaults or {}), dict(why_not or {}))
    ESTIMATORS[name] = entry
    return entry


def unregister(name: str) -> None:
    """Remove an estimator, and the options no other registered estimator takes."""
    ESTIMATORS.pop(name, None)
    taken = {d for e in ESTIMATORS.values() for d in e.takes}
    for d in [d for d in OPTIONS if d not in taken]:
        del OPTIONS[d]


def add_arguments(parser) -> None:
    """``--estimator`` and every declared option, onto an argparse parser."""
    parser.add_argument("--estimator", default="mc", choices=tuple(ESTIMATORS),
                        help="; ".join(f"{e.name}: {e.help}" for e in ESTIMATORS.values()))
    for opt in OPTIONS.values():
        takers = [e.name for e in ESTIMATORS.values() if opt.dest in e.takes]
        kwargs = dict(opt.kwargs)
        if takers and "help" in kwargs:
            kwargs["help"] = f"{', '.join(takers)}: {kwargs['help']}"
        parser.add_argument(opt.flag, **kwargs)


def make_estimator(args):
    """The estimator `args.estimator` names, built from the parsed options."""
    entry = ESTIMATORS.get(args.estimator)
    if entry is None:
        raise SceneError("--estimator", f"unknown estimator {args.estimator!r}; expected one of: "
                                        f"{', '.join(ESTIMATORS)}")
    return entry.build(args)


def value(args, dest: str):
    """An option's value for the chosen estimator: as given, else the estimator's own default."""
    v = getattr(args, dest, None)
    return ESTIMATORS[args.estimator].defaults.get(dest) if v is None else v


def check_given(args, given: set[str]) -> None:
    """A SceneError naming the first option of `given` (dests given explicitly) that the chosen
    estimator does not take, or that applies only under another option's value it does not have."""
    entry = ESTIMATORS[args.estimator]
    for d in sorted(given - set(entry.takes)):
        why = entry.why_not.get(d) or (f"--estimator {entry.name} takes "
                                       + ", ".join(OPTIONS[x].flag for x in sorted(entry.takes)))
        raise SceneError(OPTIONS[d].flag, f"does not apply to --estimator {entry.name} ({why})")
    for d in sorted(given):
        cond = OPTIONS[d].only_with
        if cond is not None and value(args, cond[0]) != cond[1]:
            raise SceneError(OPTIONS[d].flag, f"applies to --{cond[0]} {cond[1]} only; this {entry.name} uses "
                                              f"--{cond[0]} {value(args, cond[0])}")


# ------------------------------------------------------------------ options several estimators share

option("order", type=order, default=1,
       help="polynomial order (default 1); mcv also 'auto': the order of 0, 1, 2 with the lowest relative "
            "variance x time in a pilot render at the same spp")
option("solver", choices=("ls", "sgd"), default=None,
       help="direct least squares or one SGD pass (default: ls for rmc, sgd for mcv)")
option("lr", only_with=("solver", "sgd"), type=positive(float), default=0.01,
       help="--solver sgd: learning rate (default 0.01)")
option("alpha", type=alpha, default=1.0, help="control-variate weight: a number (rmc also 'optimal')")
option("cross_fit", action=argparse.BooleanOptionalAction, default=None,
       help="fit on one half of the samples (each cluster's; rmc: the pixel's), evaluate on the other, and swap: "
            "unbiased (default: off for mcv, on for rmc)")
option("light_sampler", choices=("uniform", "power", "tree"), default="power",
       help="how a light is chosen (default power)")
option("sampler", choices=("independent", "stratified"), default="stratified",
       help="primary samples: stratified (progressive scrambled Sobol', default) or independent")
option("mis", choices=("auto", "none", "balance", "power"), default="auto",
       help="combine light sampling with BSDF sampling (one BSDF ray per sample); default auto: power on a scene "
            "with glossy materials (conductor, coated diffuse), none where every material is diffuse")
