"""What the subcommands share: argument types that name the flag, ``--set``/``--print-config``, and loading
prepared data."""

from __future__ import annotations

import argparse
import json
import math

from helijax import overrides
from helijax.data import pipeline
from helijax.data.dataset import load_dataset
from helijax.errors import HelijaxError


def _number(kind, text: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a{'n integer' if kind is int else ' number'}: {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _bounded(kind, low, strict: bool, what: str):
    """An argparse type: a finite ``kind`` above ``low`` (strictly if ``strict``); argparse names the flag."""

    def parse(text: str):
        value = _number(kind, text)
        if value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text}")
        return value

    parse.__name__ = f"{'positive' if strict else 'non-negative'} {kind.__name__}"
    return parse


positive_float = _bounded(float, 0.0, True, "> 0")
nonnegative_float = _bounded(float, 0.0, False, "≥ 0")
positive_int = _bounded(int, 1, False, "a positive integer")
nonnegative_int = _bounded(int, 0, False, "an integer ≥ 0")


def add_config_flags(parser, what: str, example: str) -> None:
    """``--set PATH=VALUE`` (repeatable) and ``--print-config`` on ``parser``, for the config tree ``what``."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="PATH=VALUE",
                        help=f"override one setting of {what}, e.g. --set {example} (repeatable; applied after the "
                             "other flags; --print-config lists them); every setting is checked before any work")
    parser.add_argument("--print-config", action="store_true",
                        help=f"print {what} (the other flags and --set applied) as JSON and exit")


def configured(config, args, rate_hz: float | None = None):
    """``config`` with the command line's ``--set`` applied and its whole tree checked (durations at ``rate_hz``,
    default its protocol's); printed as JSON when ``--print-config`` asks (the caller then exits 0)."""
    config = overrides.apply(config, args.overrides, rate_hz)
    if args.print_config:
        print(json.dumps(overrides.tree(config), indent=1))
    return config


def prepare_data(directory, rate_hz: float, horizon_s: float, seed: int, split=None):
    """Load and prepare a dataset; pipeline errors become one-line :class:`HelijaxError`."""
    parts = load_dataset(directory)
    try:
        return pipeline.prepare(parts, rate_hz=rate_hz, horizon_s=horizon_s, seed=seed,
                                **({"sizes": tuple(split)} if split else {}))
    except ValueError as e:
        raise HelijaxError(f"{directory}: {e}") from None


def prepared_for(meta: dict, data_dir, cache: dict):
    """The data prepared as the run was (rate, horizon, seed, split), shared between runs through ``cache``."""
    prep = meta["prepare"]
    key = (prep["rate_hz"], prep["horizon_s"], prep["seed"], tuple(prep.get("split") or ()))
    if key not in cache:
        cache[key] = prepare_data(data_dir, *key)
    return cache[key]
