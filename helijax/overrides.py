"""``--set path=value``: one override syntax for every frozen config dataclass of :mod:`helijax.configs`.

A path names a field through the tree, ``mpc.seeds`` or ``relu_hidden_units``;
the value is read as JSON where it parses (``3``, ``1e-3``, ``null``, ``true``,
``[10, 100]``) and as a plain string otherwise, then checked against the field's
current value: a number for a number (an int field takes only whole numbers), a
bool for a bool, a list for a tuple (stored as a tuple), and anything the field's
annotation names where it is None today. Every refusal is one
:class:`~helijax.errors.HelijaxError` naming the path. The tree is rebuilt with
``dataclasses.replace``, so the result is a new frozen config; ``validate()`` then
checks every value's domain (:mod:`helijax.config_domains`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

from helijax.errors import HelijaxError


def apply(config, assignments=(), rate_hz: float | None = None):
    """``config`` with every ``path=value`` of ``assignments`` set, in order, then its whole tree checked
    (:mod:`helijax.config_domains`; durations at ``rate_hz``, default the tree's protocol's): a value outside its
    domain is refused here, before any work, in one line naming its path."""
    for assignment in assignments:
        path, text = split(assignment)
        config = _set(config, path.split("."), text, path)
    # checked once at the end: settings that constrain each other may be changed in any order
    return config.validate(rate_hz) if hasattr(config, "validate") else config


def split(assignment: str) -> tuple[str, str]:
    """``"a.b=1" -> ("a.b", "1")``; a missing ``=`` or an empty path is an error."""
    path, eq, text = assignment.partition("=")
    path = path.strip()
    if not eq or not path or any(not k for k in path.split(".")):
        raise HelijaxError(f"--set {assignment!r}: expected PATH=VALUE, for example mpc.seeds=4")
    return path, text.strip()


def tree(config) -> dict:
    """The config as nested JSON-ready dicts (what ``--print-config`` shows)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def digest(assignments) -> str:
    """A short hash of the assignments as given (order kept: later ones win), for output names."""
    return hashlib.sha256("\n".join(assignments).encode()).hexdigest()[:8]


def _set(obj, keys: list[str], text: str, path: str):
    if not dataclasses.is_dataclass(obj):
        raise HelijaxError(f"--set {path}: '{'.'.join(keys)}' is below a {type(obj).__name__} value, not a setting")
    fields = {f.name: f for f in dataclasses.fields(obj) if f.init}
    name = keys[0]
    if name not in fields:
        raise HelijaxError(f"--set {path}: {type(obj).__name__} has no setting '{name}' "
                           f"(it has {', '.join(sorted(fields))})")
    current = getattr(obj, name)
    if len(keys) > 1:
        value = _set(current, keys[1:], text, path)
    elif dataclasses.is_dataclass(current):
        raise HelijaxError(f"--set {path}: is a group of settings; set one of its fields ({path}.<field>)")
    else:
        value = _value(text, current, str(fields[name].type), path)
    return dataclasses.replace(obj, **{name: value})


def _value(text: str, current, annotation: str, path: str):
    try:
        value = json.loads(text)
    except ValueError:
        value = text
    want = _kind(current, annotation)
    if value is None and (current is None or "None" in annotation):
        return None
    ok = {"bool": isinstance(value, bool),
          "int": isinstance(value, int) and not isinstance(value, bool),
          "float": isinstance(value, (int, float)) and not isinstance(value, bool),
          "str": isinstance(value, str),
          "tuple": isinstance(value, list)}.get(want, False)
    if not ok:
        raise HelijaxError(f"--set {path}: expects {_WORDS.get(want, want)}, got {text!r}")
    if want == "float":
        return float(value)
    if want == "tuple":
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    return value


_WORDS = {"bool": "true or false", "int": "a whole number", "float": "a number", "str": "a string",
          "tuple": "a JSON list such as [1, 2]"}


def _kind(current, annotation: str) -> str:
    """What a field holds: from its current value, or (where that is None) from its annotation's words."""
    if isinstance(current, int) and not isinstance(current, bool) and "float" in annotation:
        return "float"
    for kind, types in (("bool", bool), ("int", int), ("float", float), ("str", str), ("tuple", tuple)):
        if isinstance(current, types) and not (kind == "int" and isinstance(current, bool)):
            return kind
    for kind in ("bool", "int", "float", "str", "tuple"):
        if kind in annotation:
            return kind
    return "unknown"
