"""The model registry: every model is a :class:`ModelSpec` looked up by name.

A model here is maths only: how it predicts f from a window (Eq. 3–8) and how
its parameters become plain arrays and back. Fitting lives in
:mod:`helijax.training` (closed form or trained), saving in :mod:`helijax.runs`::

    spec = models.get("quadratic-lag")
    f_Ex6 = spec.predict_window(params, win_ExWxF)   # W = K + 1 window rows, F = 7 + 2 C
    f_Ex6 = predict_split(spec.predict_window, params, split)   # chunked over examples
    arrays, description = spec.to_arrays(params); params = spec.from_arrays(arrays, description)

``predict_window`` is *the* prediction function (pure, jit-able); it takes the
windows of per-sample features exactly as :func:`helijax.features.window` cuts
them and may use only its trailing rows. Evaluation, rollouts, training
validation and the exported controller model all call only it.

Adding a model is one line in ``_ENTRIES`` ("name": "module:ATTRIBUTE"); the
module is imported on first use.

Axis legend: E examples, W window rows (K + 1), F features per row, P parts, T samples.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Callable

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
    "relu-net-ms": "helijax.models.relu_ms:RELU_NET_MS",
    "relu-deep": "helijax.models.deep:RELU_DEEP",
    "mlp": "helijax.models.mlp:MLP",
}
MODEL_NAMES = tuple(_ENTRIES)
CLOSED_FORM = ("linear-accel", "linear-lag", "quadratic-lag", "linear-lag-states")

PREDICT_CHUNK = 8192  # examples per jitted prediction call (bounds memory, not results)


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """How to run one model and turn its parameters into arrays (see the module docstring).

    ``config_class`` is the configuration its fit takes (:mod:`helijax.configs`).
    ``num_lags(params)`` is the K its windows need (window length K + 1), and
    ``num_controls(params)`` the control channels it was fitted on. ``title``
    names it in report tables, ``label`` in figure legends; ``colour`` and
    ``marker`` draw it in every figure (None: a stable fallback, see :mod:`helijax.plots`).
    """

    name: str
    description: str
    predict_window: Callable  # (params, win [E, W, F]) -> f [E, 6]; pure, jit-able
    to_arrays: Callable  # params -> (dict name -> np.ndarray, JSON-able description)
    from_arrays: Callable  # (arrays, description) -> params; HelijaxError if inconsistent
    num_lags: Callable  # params -> K
    num_controls: Callable  # params -> C
    config_class: type
    title: str = ""  # report tables (default: the name)
    label: str = ""  # figure legends (default: the name)
    colour: str | None = None
    marker: str | None = None


def find(name: str) -> ModelSpec | None:
    """The registered :class:`ModelSpec` called ``name``, or None (figures and tables also show other rows)."""
    return get(name) if name in _ENTRIES else None


def get(name: str) -> ModelSpec:
    """The :class:`ModelSpec` called ``name``; :class:`HelijaxError` for an unknown name."""
    if name not in _ENTRIES:
        raise HelijaxError(f"unknown model '{name}' (known: {', '.join(MODEL_NAMES)})")
    module, attr = _ENTRIES[name].split(":")
    return getattr(importlib.import_module(module), attr)


def _windowed_predict(predict_window, params, xy_PxTxF, index_Ex2, num_lags):
    return predict_window(params, features.window(xy_PxTxF, index_Ex2, num_lags))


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


def one_step_rms(predict_window, params, split) -> np.ndarray:
    """Per-component one-step RMS of f on ``split``: ``[6]`` (Eq. 2's error, the paper's metric)."""
    f = np.asarray(features.at_index(split.f, split.index))
    return np.sqrt(np.mean((f - predict_split(predict_window, params, split)) ** 2, axis=0))


def pad_chunk(index_Cx2: np.ndarray, chunk: int) -> tuple[np.ndarray, int]:
    """Pad an index chunk to ``chunk`` rows with copies of its first row; returns (padded, real rows)."""
    m = index_Cx2.shape[0]
    if m == chunk:
        return index_Cx2, m
    pad = np.repeat(index_Cx2[:1], chunk - m, axis=0)
    return np.concatenate([index_Cx2, pad]), m


def residual_spec(name: str, description: str, predict_window, to_arrays, from_arrays, config_class,
                  **look) -> ModelSpec:
    """The spec of a model built on a closed-form base (``params["base"]``), which sets its K and C; ``look``:
    its ``title``, ``label``, ``colour`` and ``marker``."""
    return ModelSpec(name=name, description=description, predict_window=predict_window, to_arrays=to_arrays,
                     from_arrays=from_arrays, num_lags=lambda params: params["base"].num_lags,
                     num_controls=lambda params: params["base"].num_controls, config_class=config_class, **look)


def check_window_width(base, width: int, model: str) -> None:
    """A network's input width must be the base's window: (K + 1) · (7 + 2 C) numbers."""
    want = (base.num_lags + 1) * features.row_size(base.num_controls)
    if width != want:
        raise HelijaxError(f"{model} reads windows of {width} numbers, but K = {base.num_lags} lags of "
                           f"{features.row_size(base.num_controls)} features give {want}")


def require_arrays(arrays: dict, names, model: str) -> None:
    """A saved model's arrays file must hold ``names``; one line naming the missing ones otherwise."""
    missing = [n for n in names if n not in arrays]
    if missing:
        raise HelijaxError(f"saved {model} parameters lack arrays {missing}")
