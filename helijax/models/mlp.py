"""``mlp``: a plain multi-output MLP on the standardised window — the generic model a user tries first.

Beyond the paper, as the row every helijax model has to beat: what a user gets from
a generic library (e.g. scikit-learn's ``MLPRegressor(256, 256)`` with early
stopping) run on helijax's own windows and split. No physics, no closed-form base::

    f = μ_f + σ_f ⊙ η((p_t − m) ⊙ s),   η = ReLU MLP (Eq. 7–8 stacked, one shared trunk, 6 outputs)

m, s standardise every window column over the training windows
(:func:`helijax.data.pipeline.window_moments`); μ_f, σ_f are the mean and std of
each target component on train, so the loss is six unit-scale squared errors.

Params::

    {"norm": {"mean": [D], "inv_std": [D], "f_mean": [6], "f_std": [6]},
     "net": [{"W": [1, d_in, d_out], "b": [1, d_out]}, … hidden layers + 1],
     "num_lags": K, "num_controls": C}            (static)

Training lives in :mod:`helijax.training.mlp`.

Axis legend: E examples, W window rows, F features per row, D = W · F flat window width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from helijax import features
from helijax.configs import MLPConfig
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import ModelSpec, relu, require_arrays

NUM_OUT = 6  # components of f


@struct.dataclass
class MLPParams:
    norm: dict
    net: list
    num_lags: int = struct.field(pytree_node=False)
    num_controls: int = struct.field(pytree_node=False)


def init_net(key, width_in: int, config: MLPConfig):
    """He-normal hidden layers, zero output layer (the untrained model predicts the training mean of f)."""
    sizes = [width_in, *config.hidden]
    keys = jax.random.split(key, max(len(config.hidden), 1))
    layers = [{"W": jax.random.normal(k, (1, a, b)) * jnp.sqrt(2.0 / a), "b": jnp.zeros((1, b))}
              for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)]
    return layers + [{"W": jnp.zeros((1, sizes[-1], NUM_OUT)), "b": jnp.zeros((1, NUM_OUT))}]


def eta(net, z_ExD):
    """The MLP on standardised flat windows ``[E, D] -> [E, 6]`` (unit-σ f)."""
    h = relu.preactivation_shared(net[0]["W"], net[0]["b"], z_ExD)
    for layer in net[1:]:
        h = relu.preactivation(layer["W"], layer["b"], relu.phi(h))
    return h[0]


def predict_window(params: MLPParams, win_ExWxF):
    """f on windows ``[E, W, F]`` (the trailing K + 1 rows) ``-> [E, 6]``; pure, jit-able."""
    need = params.num_lags + 1
    p_ExD = win_ExWxF[:, win_ExWxF.shape[1] - need :].reshape(win_ExWxF.shape[0], -1)
    z_ExD = (p_ExD - params.norm["mean"]) * params.norm["inv_std"]
    return params.norm["f_mean"] + params.norm["f_std"] * eta(params.net, z_ExD)


def init_params(prepared, config: MLPConfig, key) -> MLPParams:
    """Window moments, target mean and std of the training split, and a fresh net."""
    train = prepared.splits["train"]
    mean, inv_std = pipeline.window_moments(train)
    f = np.asarray(features.at_index(train.f, train.index), np.float64)
    norm = {"mean": jnp.asarray(mean), "inv_std": jnp.asarray(inv_std),
            "f_mean": jnp.asarray(f.mean(0), jnp.float32), "f_std": jnp.asarray(np.maximum(f.std(0), 1e-6),
                                                                                 jnp.float32)}
    return MLPParams(norm=norm, net=init_net(key, mean.shape[0], config), num_lags=train.num_lags,
                     num_controls=features.num_controls_of(int(train.xy.shape[-1])))


NORM_KEYS = ("mean", "inv_std", "f_mean", "f_std")


def to_arrays(params: MLPParams) -> tuple[dict, dict]:
    arrays = {f"norm_{k}": np.asarray(params.norm[k]) for k in NORM_KEYS}
    for i, layer in enumerate(params.net):
        arrays.update({f"net_{i}_W": np.asarray(layer["W"]), f"net_{i}_b": np.asarray(layer["b"])})
    return arrays, {"num_layers": len(params.net), "num_lags": params.num_lags,
                    "num_controls": params.num_controls}


def from_arrays(arrays: dict, description: dict) -> MLPParams:
    try:
        layers, K, C = (int(description[k]) for k in ("num_layers", "num_lags", "num_controls"))
    except (KeyError, TypeError, ValueError) as e:
        raise HelijaxError(f"saved mlp description lacks or mistypes {e}") from None
    require_arrays(arrays, [f"norm_{k}" for k in NORM_KEYS] + [f"net_{i}_{x}" for i in range(layers) for x in "Wb"],
                   "mlp")
    net = [{"W": jnp.asarray(arrays[f"net_{i}_W"]), "b": jnp.asarray(arrays[f"net_{i}_b"])} for i in range(layers)]
    width = (K + 1) * features.row_size(C)
    if net[0]["W"].shape[1] != width or arrays["norm_mean"].shape != (width,):
        raise HelijaxError(f"mlp reads windows of {net[0]['W'].shape[1]} numbers, but K = {K} lags of "
                           f"{features.row_size(C)} features give {width}")
    return MLPParams(norm={k: jnp.asarray(arrays[f"norm_{k}"]) for k in NORM_KEYS}, net=net, num_lags=K,
                     num_controls=C)


MLP = ModelSpec(name="mlp", description="Generic multi-output ReLU MLP on the standardised window (the row to beat)",
                predict_window=predict_window, to_arrays=to_arrays, from_arrays=from_arrays,
                num_lags=lambda params: params.num_lags, num_controls=lambda params: params.num_controls,
                config_class=MLPConfig, title="Generic MLP 2×256 (the row to beat)", label="MLP",
                colour="#444444", marker="d")
