"""``relu-deep``: a configurable ReLU MLP on the standardised window, as a residual on Quadratic Lag.

Beyond the paper. Eq. 6 keeps its form, with η generalised::

    f = QL(p_t) + σ ⊙ η((p_t − m) ⊙ s)                                   (Eq. 6)
    η(z) = W_L+1ᵀ φ(W_Lᵀ … φ(W_1ᵀ z + b_1) … + b_L) + b_L+1,  φ = max(0, ·)   (Eq. 7–8, L layers)

* ``QL`` is the registry's ``quadratic-lag`` (Eq. 5), fitted in closed form, or with
  ``base="auto"`` relu-net's base chosen for the free run
  (:func:`helijax.models.relu.base_fit`): the name keeps the paper's default.
  ``training="block"`` freezes it and trains η only — one iteration of the
  paper's block-coordinate descent (Section IV-B); ``"joint"`` starts from the
  same fit and trains QL's coefficients together with η.
* m, s standardise every window column over the training windows
  (:func:`helijax.data.pipeline.window_moments`); σ is the per-component RMS of the QL residual on train,
  so the loss is the mean of six unit-scale squared errors.
* ``heads="shared"``: one trunk with 6 outputs; ``"six"``: six independent
  nets with one output each (the paper's six sub-problems), vmapped as one
  stacked pytree with a leading group axis G.
* ``depth=0`` is a linear head on the standardised window: QL + linear.
* The output layer starts at zero, so the untrained model *is* Quadratic Lag.

Params::

    {"base": LinearParams (quadratic-lag),
     "norm": {"mean": [D], "inv_std": [D], "f_std": [6]},
     "net": [{"W": [G, d_in, d_out], "b": [G, d_out]}, … L + 1 layers]}

Training lives in :mod:`helijax.training.relu_deep`; the hidden layers are Eq. 7's
grouped form (:func:`helijax.models.relu.preactivation`).

Axis legend: G groups (1 shared trunk or 6 heads), E examples, W window rows,
F features per row, D = W · F flat window width, N units per hidden layer.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import DeepConfig
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import check_window_width, linear, predict_split, relu, require_arrays, residual_spec

NUM_OUT = 6  # components of f: f_v (m/s²), f_ω (rad/s²)


def init_net(key, width_in: int, config: DeepConfig):
    """He-normal hidden layers, zero output layer (so η = 0 and the model starts as QL)."""
    groups, out = (1, NUM_OUT) if config.heads == "shared" else (NUM_OUT, 1)
    sizes = [width_in] + [config.width] * config.depth
    keys = jax.random.split(key, max(config.depth, 1))
    layers = []
    for i in range(config.depth):
        W = jax.random.normal(keys[i], (groups, sizes[i], sizes[i + 1])) * jnp.sqrt(2.0 / sizes[i])
        layers.append({"W": W, "b": jnp.zeros((groups, sizes[i + 1]))})
    layers.append({"W": jnp.zeros((groups, sizes[-1], out)), "b": jnp.zeros((groups, out))})
    return layers


def eta(net, z_ExD):
    """η of Eq. 7 generalised to L ReLU layers: standardised windows ``[E, D] -> [E, 6]`` (unit-σ f)."""
    first = net[0]
    h_GxExN = relu.preactivation_shared(first["W"], first["b"], z_ExD)
    if len(net) == 1:  # depth 0: a linear head on the standardised window
        out_GxExO = h_GxExN
    else:
        h_GxExN = relu.phi(h_GxExN)
        for layer in net[1:-1]:
            h_GxExN = relu.phi(relu.preactivation(layer["W"], layer["b"], h_GxExN))
        out_GxExO = relu.preactivation(net[-1]["W"], net[-1]["b"], h_GxExN)
    # shared: [1, E, 6]; six heads: [6, E, 1] -> [E, 6] either way.
    return jnp.moveaxis(out_GxExO, 0, -1).reshape(z_ExD.shape[0], NUM_OUT)


def standardise(norm, win_ExWxF):
    """``(p_t − m) ⊙ s`` on flat windows (time-major, as the paper's p_t)."""
    p_ExD = win_ExWxF.reshape(win_ExWxF.shape[0], -1)
    return (p_ExD - norm["mean"]) * norm["inv_std"]


def predict_window(params, win_ExWxF):
    """f of Eq. 6 with the deep η on windows ``[E, W, F]`` (oldest first) ``-> [E, 6]``; pure, jit-able."""
    base = linear.predict_window(params["base"], win_ExWxF)
    return base + eta(params["net"], standardise(params["norm"], win_ExWxF)) * params["norm"]["f_std"]


def trainable(params, training: str):
    """The part of ``params`` the optimiser moves: η only (block) or η and QL's coefficients (joint)."""
    if training == "block":
        return {"net": params["net"]}
    return {"net": params["net"], "coef": params["base"].coef}


def merge(params, train):
    """Put trained leaves back into the full params."""
    out = dict(params, net=train["net"])
    if "coef" in train:
        out["base"] = dataclasses.replace(params["base"], coef=train["coef"])
    return out


def residual_std(base, split):
    """Per-component RMS of the QL residual on ``split`` (σ of Eq. 6; floors at 1e-6)."""
    f_hat = predict_split(linear.predict_window, base, split)
    f = np.asarray(features.at_index(split.f, split.index))
    return jnp.asarray(np.maximum(np.sqrt(np.mean((f - f_hat) ** 2, axis=0)), 1e-6), jnp.float32)


def init_params(prepared, config: DeepConfig, key, base=None):
    """QL fit (closed form), window moments, σ and a fresh η: the untrained model equals QL."""
    train = prepared.splits["train"]
    base = relu.base_fit(prepared, base=config.base) if base is None else base
    base = dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32))
    mean, inv_std = pipeline.window_moments(train)
    mean, inv_std = jnp.asarray(mean), jnp.asarray(inv_std)
    norm = {"mean": mean, "inv_std": inv_std, "f_std": residual_std(base, train)}
    return {"base": base, "norm": norm, "net": init_net(key, mean.shape[0], config)}


def num_params(params) -> int:
    """Trainable parameters of η."""
    return int(sum(np.prod(a.shape) for a in jax.tree.leaves(params["net"])))


# ----------------------------------------------------------------------------- parameters as arrays

NORM_KEYS = ("mean", "inv_std", "f_std")


def to_arrays(params) -> tuple[dict, dict]:
    base_arrays, base_desc = linear.to_arrays(params["base"])
    arrays = {f"base_{k}": v for k, v in base_arrays.items()}
    arrays.update({f"norm_{k}": np.asarray(params["norm"][k]) for k in NORM_KEYS})
    for i, layer in enumerate(params["net"]):
        arrays.update({f"net_{i}_W": np.asarray(layer["W"]), f"net_{i}_b": np.asarray(layer["b"])})
    return arrays, {"base": base_desc, "num_layers": len(params["net"])}


def from_arrays(arrays: dict, description: dict):
    layers = description.get("num_layers")
    if not isinstance(layers, int) or layers < 1:
        raise HelijaxError(f"saved relu-deep description has no valid num_layers (got {layers!r})")
    names = [f"norm_{k}" for k in NORM_KEYS] + [f"net_{i}_{x}" for i in range(layers) for x in "Wb"]
    require_arrays(arrays, names, "relu-deep")
    base = linear.from_arrays(arrays, description.get("base", {}), prefix="base_")
    norm = {k: jnp.asarray(arrays[f"norm_{k}"]) for k in NORM_KEYS}
    net = [{"W": jnp.asarray(arrays[f"net_{i}_W"]), "b": jnp.asarray(arrays[f"net_{i}_b"])} for i in range(layers)]
    check_window_width(base, int(net[0]["W"].shape[1]), "relu-deep")
    check_window_width(base, int(norm["mean"].shape[0]), "relu-deep's standardisation")
    return {"base": dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32)), "norm": norm, "net": net}


RELU_DEEP = residual_spec("relu-deep", "Deep ReLU residual on Quadratic Lag: L layers of N units on the "
                          "standardised window", predict_window, to_arrays, from_arrays, DeepConfig,
                          title="ReLU deep (beyond the paper)", label="ReLU Deep", colour="#56B4E9", marker="P")
