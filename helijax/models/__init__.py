"""The model registry: every model is a :class:`ModelSpec` looked up by name.

Everyone calls a model the same way::

    spec = models.get("quadratic-lag")
    params = spec.fit(prepared, config, key)          # config None = defaults
    f_Ex6 = spec.predict_window(params, win_ExWx15)   # W = K + 1 window rows
    f_Ex6 = spec.predict(params, split)               # chunked over examples
    spec.save(params, run_dir); params = spec.load(run_dir)

``predict_window`` is *the* prediction function (pure, jit-able); it takes the
windows of per-sample features exactly as :func:`helijax.features.window` cuts
them and may use only its trailing rows. Multi-step rollouts call only it.

Adding a model is one line in ``_ENTRIES`` ("name": "module:ATTRIBUTE"); the
module is imported on first use, so a heavy or optional model costs nothing
until someone asks for it.

Axis legend: E examples, W window rows (K + 1), P parts, T samples.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from typing import Any, Callable

import jax
import numpy as np

from helijax import features
from helijax.errors import HelijaxError

# name -> "module:attribute" of its ModelSpec, in the order reports list them.
_ENTRIES = {
    "linear-accel": "helijax.models.linear:LINEAR_ACCEL",
    "linear-lag": "helijax.models.linear:LINEAR_LAG",
    "quadratic-lag": "helijax.models.linear:QUADRATIC_LAG",
    "linear-lag-states": "helijax.models.linear:LINEAR_LAG_STATES",
    "relu-net": "helijax.models.relu:RELU_NET",
    "relu-deep": "helijax.models.deep:RELU_DEEP",
}
MODEL_NAMES = tuple(_ENTRIES)

PREDICT_CHUNK = 8192  # examples per jitted prediction call (bounds memory, not results)


def _no_arguments(group: argparse._ArgumentGroup) -> None:
    """Default CLI hook: the model has no flags of its own."""


def _default_config(args: argparse.Namespace) -> Any:
    """Default CLI hook: the model's defaults (``config=None``)."""
    return None


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """How to fit, run, save and load one model (see the module docstring).

    ``add_arguments(group)`` adds model-specific flags to ``helijax fit`` (prefix
    them, e.g. ``--relu-hidden-units``, since all models share one parser);
    ``config_from_args(args)`` turns parsed flags (the generic ``--ridge`` etc.
    included) into the ``config`` that ``fit`` takes.
    """

    name: str
    description: str
    fit: Callable  # (prepared, config | None, key) -> params
    predict_window: Callable  # (params, win [E, W, 15]) -> f [E, 6]; pure, jit-able
    save: Callable  # (params, directory) -> None
    load: Callable  # (directory) -> params
    predict: Callable | None = None  # (params, split) -> f [E, 6]; default: chunked predict_window
    add_arguments: Callable = _no_arguments
    config_from_args: Callable = _default_config

    def __post_init__(self):
        if self.predict is None:
            object.__setattr__(self, "predict", lambda params, split: predict_split(self.predict_window, params, split))


def get(name: str) -> ModelSpec:
    """The :class:`ModelSpec` called ``name``; :class:`HelijaxError` for an unknown name."""
    if name not in _ENTRIES:
        raise HelijaxError(f"unknown model '{name}' (known: {', '.join(MODEL_NAMES)})")
    module, attr = _ENTRIES[name].split(":")
    return getattr(importlib.import_module(module), attr)


def _windowed_predict(predict_window, params, xy_PTF, index_E2, num_lags):
    return predict_window(params, features.window(xy_PTF, index_E2, num_lags))


_windowed_predict_jit = jax.jit(_windowed_predict, static_argnums=(0, 4))


def predict_split(predict_window, params, split, chunk: int = PREDICT_CHUNK) -> np.ndarray:
    """``predict_window`` over every example of ``split`` in fixed-size chunks: ``-> [E, 6]`` float32.

    The last chunk is padded (repeating its first example) so one compiled
    shape serves the whole split.
    """
    index = np.asarray(split.index)
    n = index.shape[0]
    if n == 0:
        return np.zeros((0, 6), np.float32)
    chunk = min(chunk, n)
    out = []
    for start in range(0, n, chunk):
        idx, m = pad_chunk(index[start : start + chunk], chunk)
        out.append(np.asarray(_windowed_predict_jit(predict_window, params, split.xy, idx, split.num_lags))[:m])
    return np.concatenate(out)


def pad_chunk(index_C2: np.ndarray, chunk: int) -> tuple[np.ndarray, int]:
    """Pad an index chunk to ``chunk`` rows with copies of its first row; returns (padded, real rows)."""
    m = index_C2.shape[0]
    if m == chunk:
        return index_C2, m
    pad = np.repeat(index_C2[:1], chunk - m, axis=0)
    return np.concatenate([index_C2, pad]), m
