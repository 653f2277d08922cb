"""The domain of every config setting, declared beside its default, and the one walk that checks a tree.

A field of a config dataclass says what it may hold with ``checked(default, DOMAIN)``
(``dataclasses.field`` metadata); a class adds the rules between its fields in a
``cross_checks(self, rate_hz)`` method yielding ``(field, "must …")``. :func:`problems`
walks a whole tree (nested configs, tuples of configs) and returns one line per
failure, naming the dotted path, the value as ``--set`` would write it, and the
domain::

    config: rollout.horizon_s = -1.0: must be a positive multiple of 1/rate_hz (0.02 s)

A tree is checked when it is built (``configs.get``) and after ``--set``, so a bad
value stops a run before any work rather than at the stage that first reads it.

Durations that become sample counts (horizons, strides) are checked against the
model rate ``rate_hz`` of the tree's protocol (or the one a command is given): a
value that is no whole number of samples would fail late in
:func:`helijax.features.lags_for`. Where the rate is not known (``None``: a model's
config checked by the library, which meets the data's rate later) they need only
be positive.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Callable

from helijax.errors import HelijaxError

SAMPLE_TOLERANCE = 1e-6  # samples: as helijax.features.lags_for rounds a horizon


class ConfigError(HelijaxError):
    """One or more settings outside their domains; the message holds one line per setting."""

    def __init__(self, lines: list[str]):
        super().__init__("\n".join(lines))
        self.lines = lines


@dataclasses.dataclass(frozen=True)
class Domain:
    """What a setting may hold: ``test(value, rate_hz)``, and its description as a noun, singular and plural
    (each a string or a function of ``rate_hz``, for the domains that depend on the model rate)."""

    test: Callable[[Any, float | None], bool]
    noun: str | Callable[[float | None], str]
    plural: str | Callable[[float | None], str] | None = None

    def describe(self, rate_hz: float | None, plural: bool = False) -> str:
        text = (self.plural or self.noun) if plural else self.noun
        return text(rate_hz) if callable(text) else text

    def holds(self, value, rate_hz: float | None) -> bool:
        try:
            return bool(self.test(value, rate_hz))
        except (TypeError, ValueError):  # a value of the wrong kind is outside the domain, not a crash
            return False


def checked(default, domain: Domain):
    """A dataclass field with ``default`` whose values must lie in ``domain``."""
    return dataclasses.field(default=default, metadata={"domain": domain})


# ----------------------------------------------------------------------------- the domains


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


POSITIVE = Domain(lambda v, _: _number(v) and v > 0, "a finite number > 0", "finite numbers > 0")
NONNEGATIVE = Domain(lambda v, _: _number(v) and v >= 0, "a finite number ≥ 0", "finite numbers ≥ 0")
POSITIVE_INT = Domain(lambda v, _: _integer(v) and v >= 1, "a positive integer", "positive integers")
NONNEGATIVE_INT = Domain(lambda v, _: _integer(v) and v >= 0, "an integer ≥ 0", "integers ≥ 0")
BOOL = Domain(lambda v, _: isinstance(v, bool), "true or false")
NAME = Domain(lambda v, _: isinstance(v, str) and v.strip() != "", "a non-empty string", "non-empty strings")


def at_least(low: int) -> Domain:
    """Integers ≥ ``low``."""
    return Domain(lambda v, _: _integer(v) and v >= low, f"an integer ≥ {low}", f"integers ≥ {low}")


def interval(text: str) -> Domain:
    """Finite numbers in an interval written as in maths: ``"(0, 1]"``, ``"[1, inf)"``."""
    lo_text, hi_text = (t.strip() for t in text[1:-1].split(","))
    lo, hi = float(lo_text), float(hi_text)
    lo_open, hi_open = text[0] == "(", text[-1] == ")"

    def test(v, _):
        return (_number(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi))

    return Domain(test, f"a number in {text}", f"numbers in {text}")


def one_of(choices: tuple[str, ...]) -> Domain:
    """One of the strings ``choices``."""
    return Domain(lambda v, _: isinstance(v, str) and v in choices, f"one of {', '.join(choices)}",
                  f"names from {', '.join(choices)}")


def optional(domain: Domain) -> Domain:
    """``None`` or a value of ``domain``."""
    return Domain(lambda v, r: v is None or domain.test(v, r), lambda r: f"null or {domain.describe(r)}")


def list_of(item: Domain, nonempty: bool = True, length: int | None = None) -> Domain:
    """A tuple whose every entry lies in ``item``; non-empty unless told, of exactly ``length`` entries if given."""

    def test(v, r):
        return (isinstance(v, tuple) and (len(v) > 0 or not nonempty) and (length is None or len(v) == length)
                and all(item.test(x, r) for x in v))

    def noun(r):
        size = f"a list of {length}" if length else "a non-empty list of" if nonempty else "a list of"
        return f"{size} {item.describe(r, plural=True)}"

    return Domain(test, noun)


def increasing_pair(item: Domain) -> Domain:
    """``(lo, hi)``, both in ``item``, with lo < hi."""
    return Domain(lambda v, r: list_of(item, length=2).test(v, r) and v[0] < v[1],
                  lambda r: f"a pair [lo, hi] of {item.describe(r, plural=True)} with lo < hi")


def _known(rate_hz) -> bool:
    """Whether there is a rate to count samples against (None: not known here; a bad one is reported itself)."""
    return _number(rate_hz) and rate_hz > 0


def _whole_samples(seconds, rate_hz: float | None) -> bool:
    if not _known(rate_hz):
        return True
    k = seconds * rate_hz
    return abs(k - round(k)) <= SAMPLE_TOLERANCE


def samples(positive: bool = True) -> Domain:
    """Seconds that are a whole number of samples at the model rate (> 0, or ≥ 0 with ``positive=False``)."""
    sign = "positive" if positive else "non-negative"
    return Domain(lambda v, r: _number(v) and (v > 0 if positive else v >= 0) and _whole_samples(v, r),
                  lambda r: f"a {sign} multiple of 1/rate_hz ({1 / r:g} s)" if _known(r) else f"{sign} seconds",
                  lambda r: f"{sign} multiples of 1/rate_hz ({1 / r:g} s)" if _known(r) else f"{sign} seconds")


def divides_rate() -> Domain:
    """A rate in Hz that divides the model rate (a whole number of samples per event)."""
    return Domain(lambda v, r: _number(v) and v > 0 and (not _known(r) or (
        r / v >= 1 and abs(r / v - round(r / v)) <= SAMPLE_TOLERANCE)),
        lambda r: f"a rate in Hz that divides rate_hz ({r:g} Hz)" if _known(r) else "a rate in Hz > 0")


# ----------------------------------------------------------------------------- the walk


def shown(value) -> str:
    """A value as ``--set`` takes it (JSON: lists for tuples, null for None)."""
    try:
        return json.dumps(value, ensure_ascii=False, default=dataclasses.asdict)
    except (TypeError, ValueError):
        return repr(value)


def problems(config, rate_hz: float | None, path: str = "") -> list[str]:
    """One line per setting of the tree ``config`` outside its domain, fields in order, nested groups in place."""
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        where = f"{path}{f.name}"
        domain = f.metadata.get("domain")
        if domain is not None and not domain.holds(value, rate_hz):
            out.append(f"config: {where} = {shown(value)}: must be {domain.describe(rate_hz)}")
        elif dataclasses.is_dataclass(value):
            out.extend(problems(value, rate_hz, f"{where}."))
        elif isinstance(value, tuple) and any(dataclasses.is_dataclass(v) for v in value):
            for i, item in enumerate(value):
                out.extend(problems(item, rate_hz, f"{where}[{i}]."))
    if not out and hasattr(config, "cross_checks"):  # cross rules read fields already known to be in domain
        out.extend(f"config: {path}{name} = {shown(_at(config, name))}: {rule}"
                   for name, rule in config.cross_checks(rate_hz))
    return out


def _at(config, dotted: str):
    for name in dotted.split("."):
        config = getattr(config, name)
    return config


def validate(config, rate_hz: float | None):
    """``config`` unchanged, or a :class:`ConfigError` listing every setting outside its domain."""
    lines = problems(config, rate_hz)
    if lines:
        raise ConfigError(lines)
    return config
