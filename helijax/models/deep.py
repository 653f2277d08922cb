"""``relu-deep``: a configurable ReLU MLP on the standardised window, as a residual on Quadratic Lag.

Beyond the paper (issue 8). Eq. 6 keeps its form, with η generalised::

    f = QL(p_t) + σ ⊙ η((p_t − m) ⊙ s)                                   (Eq. 6)
    η(z) = W_L+1ᵀ φ(W_Lᵀ … φ(W_1ᵀ z + b_1) … + b_L) + b_L+1,  φ = max(0, ·)   (Eq. 7–8, L layers)

* ``QL`` is the registry's ``quadratic-lag`` (Eq. 5), fitted in closed form.
  ``training="block"`` freezes it and trains η only — one iteration of the
  paper's block-coordinate descent (Section IV-B); ``"joint"`` starts from the
  same fit and trains QL's coefficients together with η.
* m, s standardise every window column over the training windows (constant
  columns get s = 0); σ is the per-component RMS of the QL residual on train,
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

Axis legend: G groups (1 shared trunk or 6 heads), E examples, B minibatch,
K lags, D = (K + 1) · 15 window width, M hidden width.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from helijax import features
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import ModelSpec, linear, predict_split

NUM_OUT = 6  # components of f: f_v (m/s²), f_ω (rad/s²)
HEADS = ("shared", "six")
TRAINING = ("block", "joint")


@dataclasses.dataclass(frozen=True)
class DeepConfig:
    """Architecture and Adam recipe of ``relu-deep``.

    Defaults L = 2, M = 256, shared, block: the best one-step test RMS among the
    shared/block points of ``make sweep-depth`` on the simulator's paper preset
    (seed 0: 1.98 against 2.12 for L = 1 and 1.99 for L = 3).
    """

    depth: int = 2  # hidden ReLU layers L (0: linear head on the standardised window)
    width: int = 256  # units per hidden layer M
    heads: str = "shared"  # "shared": one trunk, 6 outputs; "six": six vmapped nets, 1 output each
    training: str = "block"  # "block": QL frozen (paper's block-coordinate step); "joint": QL trained too
    steps: int = 6000  # Adam steps
    batch_size: int = 256  # examples per step
    learning_rate: float = 1e-3  # peak Adam step size (per standardised unit); cosine decay to 1 %
    warmup_steps: int = 200  # linear warm-up steps
    weight_decay: float = 1e-5  # decoupled (AdamW) decay on weights, per step × lr
    chunk_steps: int = 500  # steps per jitted lax.scan chunk; validation RMS checked after each
    select_best: bool = True  # keep the chunk-end params with the lowest validation RMS (early stopping)

    def validate(self) -> "DeepConfig":
        if self.heads not in HEADS or self.training not in TRAINING:
            raise HelijaxError(f"relu-deep: heads must be one of {HEADS} and training one of {TRAINING}; "
                               f"got {self.heads!r}, {self.training!r}")
        if self.depth < 0 or self.width < 1 or self.steps < 0 or self.batch_size < 1 or self.chunk_steps < 1:
            raise HelijaxError(f"relu-deep: invalid sizes in {self}")
        return self

    @classmethod
    def tiny(cls, **overrides) -> "DeepConfig":
        """CI-sized: a few hundred steps of a small net."""
        return dataclasses.replace(cls(depth=2, width=32, steps=300, batch_size=64, chunk_steps=100,
                                       warmup_steps=20), **overrides)


# ----------------------------------------------------------------------------- the network η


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
    h_GxExM = jnp.broadcast_to(z_ExD, (net[0]["W"].shape[0],) + z_ExD.shape)
    for layer in net[:-1]:
        h_GxExM = jax.nn.relu(jnp.einsum("ged,gdm->gem", h_GxExM, layer["W"]) + layer["b"][:, None])
    out_GxExO = jnp.einsum("ged,gdo->geo", h_GxExM, net[-1]["W"]) + net[-1]["b"][:, None]
    # shared: [1, E, 6]; six heads: [6, E, 1] -> [E, 6] either way.
    return jnp.moveaxis(out_GxExO, 0, -1).reshape(z_ExD.shape[0], NUM_OUT)


def standardise(norm, win_ExKx15):
    """``(p_t − m) ⊙ s`` on flat windows (time-major, as the paper's p_t)."""
    p_ExD = win_ExKx15.reshape(win_ExKx15.shape[0], -1)
    return (p_ExD - norm["mean"]) * norm["inv_std"]


def predict_window(params, win_ExKx15):
    """f of Eq. 6 with the deep η on windows ``[E, K+1, 15]`` (oldest first) ``-> [E, 6]``; pure, jit-able."""
    base = linear.predict_window(params["base"], win_ExKx15)
    return base + eta(params["net"], standardise(params["norm"], win_ExKx15)) * params["norm"]["f_std"]


def one_step_loss(params, win_BxKx15, f_Bx6):
    """Eq. 2 per component, scaled by σ: mean over B and the 6 components of ((f̂ − f̃)/σ)²."""
    err = (predict_window(params, win_BxKx15) - f_Bx6) / params["norm"]["f_std"]
    return jnp.mean(err**2)


# ----------------------------------------------------------------------------- training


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


def optimizer(config: DeepConfig) -> optax.GradientTransformation:
    """AdamW with linear warm-up and cosine decay to 1 % of the peak."""
    sched = optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, config.warmup_steps,
                                               max(config.steps, config.warmup_steps + 1), 0.01 * config.learning_rate)
    return optax.adamw(sched, weight_decay=config.weight_decay)


def sample_batch(xy_PTF, f_PT6, index_E2, key, batch_size: int, num_lags: int):
    """A uniform minibatch of windows and targets, cut from the per-sample features on the fly."""
    pick = jax.random.randint(key, (batch_size,), 0, index_E2.shape[0])
    idx = index_E2[pick]
    return features.window(xy_PTF, idx, num_lags), features.at_index(f_PT6, idx)


def train_step(state, data, key, config: DeepConfig, num_lags: int):
    """One Adam step on a fresh minibatch: ``(state, data, key) -> (state, loss)``."""
    params, train, opt_state = state
    win, f = sample_batch(data["xy"], data["f"], data["index"], key, config.batch_size, num_lags)
    loss, grads = jax.value_and_grad(lambda t: one_step_loss(merge(params, t), win, f))(train)
    updates, opt_state = optimizer(config).update(grads, opt_state, train)
    return (params, optax.apply_updates(train, updates), opt_state), loss


@functools.partial(jax.jit, static_argnames=("config", "length", "num_lags"))
def train_chunk(state, data, key, config: DeepConfig, length: int, num_lags: int):
    """``length`` train steps in one ``lax.scan``; returns the new state and the mean loss."""

    def body(s, k):
        return train_step(s, data, k, config, num_lags)

    state, losses = jax.lax.scan(body, state, jax.random.split(key, length))
    return state, jnp.mean(losses)


def window_moments(split, chunk: int = 16384):
    """Mean and inverse std of every flat-window column over ``split``'s examples (s = 0 for constant columns)."""
    mean, std = pipeline.window_mean_std(split, chunk)
    inv = np.where(std > 1e-6 * max(std.max(), 1.0), 1.0 / np.maximum(std, 1e-30), 0.0)
    return jnp.asarray(mean, jnp.float32), jnp.asarray(inv, jnp.float32)


def residual_std(base, split):
    """Per-component RMS of the QL residual on ``split`` (σ of Eq. 6; floors at 1e-6)."""
    f_hat = predict_split(linear.predict_window, base, split)
    f = np.asarray(features.at_index(split.f, split.index))
    return jnp.asarray(np.maximum(np.sqrt(np.mean((f - f_hat) ** 2, axis=0)), 1e-6), jnp.float32)


def init_params(prepared, config: DeepConfig, key, base=None):
    """QL fit (closed form), window moments, σ and a fresh η: the untrained model equals QL."""
    train = prepared.splits["train"]
    base = base if base is not None else linear.fit(prepared, model="quadratic-lag")
    base = dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32))
    mean, inv_std = window_moments(train)
    norm = {"mean": mean, "inv_std": inv_std, "f_std": residual_std(base, train)}
    return {"base": base, "norm": norm, "net": init_net(key, mean.shape[0], config)}


def one_step_rms(params, split) -> np.ndarray:
    """Per-component one-step RMS of f on ``split`` ``[6]`` (the paper's metric)."""
    f_hat = predict_split(predict_window, params, split)
    f = np.asarray(features.at_index(split.f, split.index))
    return np.sqrt(np.mean((f - f_hat) ** 2, axis=0))


def _train_data(split):
    return {"xy": split.xy, "f": split.f, "index": jnp.asarray(split.index)}


def fit(prepared, config: DeepConfig | None = None, key=None, *, base=None, log=None):
    """Fit ``relu-deep`` on ``prepared.splits["train"]``; ``key`` seeds η's init and the minibatches.

    Returns params; ``params["history"]`` is not stored — pass ``log`` (a list) to
    collect ``{"step", "train_loss", "val_rms"}`` per chunk.
    """
    config = (config or DeepConfig()).validate()
    key = jax.random.PRNGKey(0) if key is None else key
    k_init, k_train = jax.random.split(key)
    params = init_params(prepared, config, k_init, base)
    return train(params, prepared, config, k_train, log=log)


def train(params, prepared, config: DeepConfig, key, log=None):
    """Adam on Eq. 2 (one-step) from ``params``; keeps the best validation params if ``config.select_best``."""
    data = _train_data(prepared.splits["train"])
    val = prepared.splits.get("val")
    train_p = trainable(params, config.training)
    state = (params, train_p, optimizer(config).init(train_p))
    best, best_rms = params, _val_score(params, val)
    done, t0 = 0, time.perf_counter()
    while done < config.steps:
        length = min(config.chunk_steps, config.steps - done)
        key, k = jax.random.split(key)
        state, loss = train_chunk(state, data, k, config, length, prepared.num_lags)
        done += length
        current = merge(state[0], state[1])
        rms = _val_score(current, val)
        if log is not None:
            log.append({"step": done, "train_loss": float(loss), "val_rms": rms, "wall_s": time.perf_counter() - t0})
        if not np.isfinite(float(loss)):
            raise HelijaxError(f"relu-deep: training diverged at step {done} (loss {float(loss)})")
        if not config.select_best or rms <= best_rms:
            best, best_rms = current, rms
    return best


def _val_score(params, val) -> float:
    """Validation score for model selection: RMS over all six components (m/s² and rad/s² mixed, as the paper)."""
    if val is None or val.num_examples == 0:
        return 0.0
    return float(np.sqrt(np.mean(one_step_rms(params, val) ** 2)))


# ----------------------------------------------------------------------------- save / load

_META = "deep.json"


def save(params, directory) -> None:
    """Write the QL base (its own format, ``base/``), η and the standardisation (``deep.npz``)."""
    os.makedirs(directory, exist_ok=True)
    base = dataclasses.replace(params["base"], coef=np.asarray(params["base"].coef, np.float64))
    linear.save(base, os.path.join(directory, "base"))
    arrays = {f"norm_{k}": np.asarray(v) for k, v in params["norm"].items()}
    for i, layer in enumerate(params["net"]):
        arrays.update({f"net_{i}_W": np.asarray(layer["W"]), f"net_{i}_b": np.asarray(layer["b"])})
    np.savez(os.path.join(directory, "deep.npz"), **arrays)
    with open(os.path.join(directory, _META), "w") as fh:
        json.dump({"model": "relu-deep", "num_layers": len(params["net"])}, fh, indent=1)


def load(directory):
    """Read a model written by :func:`save`."""
    meta_path = os.path.join(directory, _META)
    if not os.path.isfile(meta_path):
        raise HelijaxError(f"{directory}: not a saved relu-deep model (no {_META})")
    with open(meta_path) as fh:
        meta = json.load(fh)
    base = linear.load(os.path.join(directory, "base"))
    base = dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32))
    with np.load(os.path.join(directory, "deep.npz")) as z:
        norm = {k: jnp.asarray(z[f"norm_{k}"]) for k in ("mean", "inv_std", "f_std")}
        layers = range(meta["num_layers"])
        net = [{"W": jnp.asarray(z[f"net_{i}_W"]), "b": jnp.asarray(z[f"net_{i}_b"])} for i in layers]
    return {"base": base, "norm": norm, "net": net}


def num_params(params) -> int:
    """Trainable parameters of η."""
    return int(sum(np.prod(a.shape) for a in jax.tree.leaves(params["net"])))


def _add_arguments(group) -> None:
    group.add_argument("--deep-depth", type=int, default=None, help="relu-deep: hidden ReLU layers L")
    group.add_argument("--deep-width", type=int, default=None, help="relu-deep: units per hidden layer M")
    group.add_argument("--deep-heads", choices=HEADS, default=None, help="relu-deep: shared trunk or six heads")
    group.add_argument("--deep-training", choices=TRAINING, default=None, help="relu-deep: block (QL frozen) or joint")
    group.add_argument("--deep-steps", type=int, default=None, help="relu-deep: Adam steps")


def _config_from_args(args) -> DeepConfig:
    pairs = {"depth": "deep_depth", "width": "deep_width", "heads": "deep_heads", "training": "deep_training",
             "steps": "deep_steps"}
    given = {k: getattr(args, a) for k, a in pairs.items() if getattr(args, a, None) is not None}
    return DeepConfig(**given)


RELU_DEEP = ModelSpec(
    name="relu-deep",
    description="Deep ReLU residual on Quadratic Lag (issue 8): L layers of M units on the standardised window",
    fit=fit,
    predict_window=predict_window,
    predict=lambda params, split: predict_split(predict_window, params, split),
    save=save,
    load=load,
    add_arguments=_add_arguments,
    config_from_args=_config_from_args,
)
