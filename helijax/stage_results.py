"""What a study stage returns, and how it becomes files of a store entry and comes back unchanged.

A stage result is a tree of JSON values (dicts with string keys, lists, tuples,
numbers, strings, None), NumPy/JAX arrays and :class:`Fitted` models. It is kept
as ``value.json`` (tuples and arrays tagged) beside ``arrays.npz`` (every array,
bit for bit) and one ``fit-<i>.npz`` per fitted model (its parameters through the
model's own ``to_arrays`` / ``from_arrays``, the format of :mod:`helijax.runs`).
NaN and infinities survive (the file is helijax's own, not strict JSON), so a
result read back is the result computed: the study scores what it read.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from helijax import models
from helijax.data.dataset import read_arrays
from helijax.errors import HelijaxError

VALUE_JSON = "value.json"
ARRAYS_NPZ = "arrays.npz"
_TAGS = ("__array__", "__tuple__", "__fitted__")


@dataclasses.dataclass(frozen=True)
class Fitted:
    """One fitted model of the study: its registry name, parameters, fit config (JSON) and facts of the fit."""

    model: str  # registry name (helijax.models), e.g. "relu-net"
    params: object  # the model's parameter pytree
    config: dict | None = None  # the fit's configuration as JSON (model.json's 'config')
    facts: dict = dataclasses.field(default_factory=dict)  # seconds, the recipe that ran, validation, ...

    @property
    def spec(self):
        return models.get(self.model)


def save_value(directory: str, value) -> None:
    """Write ``value`` into the (existing, empty) ``directory``: value.json, arrays.npz, fit-<i>.npz."""
    arrays, fits = {}, []
    doc = _encode(value, arrays, fits)
    for i, params_arrays in enumerate(fits):
        with open(os.path.join(directory, f"fit-{i}.npz"), "wb") as fh:  # a file object: savez adds no ".npz"
            np.savez(fh, **params_arrays)
    if arrays:
        with open(os.path.join(directory, ARRAYS_NPZ), "wb") as fh:
            np.savez(fh, **arrays)
    with open(os.path.join(directory, VALUE_JSON), "w") as fh:
        json.dump(doc, fh, allow_nan=True)


def load_value(directory: str):
    """The value :func:`save_value` wrote into ``directory``."""
    path = os.path.join(directory, VALUE_JSON)
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except (OSError, ValueError) as e:
        raise HelijaxError(f"{path}: unreadable stage result ({e}); remove the entry (helijax store gc)") from None
    npz = os.path.join(directory, ARRAYS_NPZ)
    arrays = read_arrays(npz) if os.path.isfile(npz) else {}
    return _decode(doc, arrays, directory)


def _encode(value, arrays: dict, fits: list):
    if isinstance(value, Fitted):
        params_arrays, description = value.spec.to_arrays(value.params)
        fits.append({k: np.asarray(v) for k, v in params_arrays.items()})
        return {"__fitted__": {"index": len(fits) - 1, "model": value.model, "description": description,
                               "config": _encode(value.config, arrays, fits),
                               "facts": _encode(value.facts, arrays, fits)}}
    if isinstance(value, dict):
        bad = [k for k in value if not isinstance(k, str) or k in _TAGS]
        if bad:
            raise TypeError(f"a stage result's dict keys must be plain strings (got {bad[0]!r})")
        return {k: _encode(v, arrays, fits) for k, v in value.items()}
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, arrays, fits) for v in value]}
    if isinstance(value, list):
        return [_encode(v, arrays, fits) for v in value]
    if isinstance(value, (bool, str, type(None))):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, np.generic):
        return value
    if isinstance(value, np.generic) and value.shape == () and value.dtype.kind in "biuf":
        return value.item()  # a NumPy scalar: the same number as a Python one
    if hasattr(value, "shape") and hasattr(value, "dtype"):  # NumPy or JAX array
        name = f"a{len(arrays)}"
        arrays[name] = np.asarray(value)
        return {"__array__": name}
    raise TypeError(f"a stage result cannot hold a {type(value).__name__}")


def _decode(node, arrays: dict, directory: str):
    if isinstance(node, list):
        return [_decode(v, arrays, directory) for v in node]
    if not isinstance(node, dict):
        return node
    if "__array__" in node:
        return arrays[node["__array__"]]
    if "__tuple__" in node:
        return tuple(_decode(v, arrays, directory) for v in node["__tuple__"])
    if "__fitted__" in node:
        f = node["__fitted__"]
        spec = models.get(f["model"])
        params = spec.from_arrays(read_arrays(os.path.join(directory, f"fit-{f['index']}.npz")), f["description"])
        return Fitted(model=f["model"], params=params, config=_decode(f["config"], arrays, directory),
                      facts=_decode(f["facts"], arrays, directory))
    return {k: _decode(v, arrays, directory) for k, v in node.items()}
