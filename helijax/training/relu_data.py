"""What relu-net's training starts from: block 1 of the descent (the closed-form base), the residual targets
as :class:`~.relu_step.TrainData`, the initial heads and their output layer.

Axis legend: H heads (6), E examples, D flat window width.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import ReluRecipe
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import base_choice, linear, pad_chunk, relu
from helijax.training import relu_ridge
from helijax.training.relu_step import TrainData


def make_train_data(split, base, mean_D, inv_std_D, target_std_H=None, chunk: int = 16384) -> TrainData:
    """Residual targets of ``split`` under the frozen base model (divided by ``target_std_H``), on the device."""
    if split.num_examples < 1:
        raise HelijaxError("the split has no examples whose window fits the horizon")
    residual = []
    for s in range(0, split.num_examples, chunk):
        idx, _ = pad_chunk(np.asarray(split.index[s : s + chunk]), chunk)
        res = _residual_chunk(base, split.xy, split.f, idx, split.num_lags)
        residual.append(res[: min(chunk, split.num_examples - s)])
    scale_H = np.ones(relu.NUM_HEADS, np.float32) if target_std_H is None else np.asarray(target_std_H, np.float32)
    return TrainData(xy=jnp.asarray(split.xy), index=jnp.asarray(split.index, jnp.int32),
                     residual=jnp.concatenate(residual) / scale_H, mean_D=jnp.asarray(mean_D, jnp.float32),
                     inv_std_D=jnp.asarray(inv_std_D, jnp.float32), target_std_H=jnp.asarray(scale_H),
                     num_lags=split.num_lags)


@functools.partial(jax.jit, static_argnames="num_lags")
def _residual_chunk(base, xy, f, index_Ex2, num_lags):
    return features.at_index(f, index_Ex2) - linear.predict_window(base, features.window(xy, index_Ex2, num_lags))


def exemplar_pool(data: TrainData, key, size: int):
    """``size`` training windows drawn at random (as the network sees them), to pick exemplars from."""
    pick = jax.random.choice(key, data.index.shape[0], (min(size, data.index.shape[0]),), replace=False)
    p = features.flat_window(data.xy, data.index[pick], data.num_lags)
    return (p - data.mean_D) * data.inv_std_D


def init_heads(data: TrainData, recipe: ReluRecipe, key):
    """Initial heads in the network's input units, by ``recipe.init``."""
    width = (data.num_lags + 1) * int(data.xy.shape[-1])
    if recipe.init == "gaussian":
        return relu.init_gaussian(key, width, recipe.hidden_units, recipe.gaussian_scale)
    key_pool, key_init = jax.random.split(key)
    pool = exemplar_pool(data, key_pool, recipe.exemplar_pool)
    return relu.init_exemplar(key_init, pool, recipe.hidden_units, unit_gain=recipe.unit_gain)


def subset(data: TrainData, rows: np.ndarray) -> TrainData:
    """The examples ``rows`` of ``data`` (the same per-sample features and scaling)."""
    rows = jnp.asarray(rows, jnp.int32)
    return data.replace(index=data.index[rows], residual=data.residual[rows])


def validation_subset(val: TrainData | None, recipe: ReluRecipe, key) -> TrainData | None:
    """What training validates on: a fixed random ``recipe.val_rows`` of ``val`` (drawn once), or all of it."""
    if val is None or not recipe.val_rows or recipe.val_rows >= val.index.shape[0]:
        return val
    return subset(val, relu_ridge.subsample(val.index.shape[0], recipe.val_rows, key))


def output_start(heads, data: TrainData, val: TrainData | None, recipe: ReluRecipe, key):
    """The output layer training starts from, by ``recipe.output_init``: ``-> (heads, choice or None)``.

    ``"ridge"`` solves it in closed form on the hidden layer (:mod:`.relu_ridge`),
    λ per head on ``val`` (the training-time validation windows); ``choice`` records
    the λ chosen and the validation RMS of every λ (f units).
    """
    if recipe.output_init == "zero":
        return heads, None
    rows = relu_ridge.subsample(data.index.shape[0], recipe.ridge_rows, key)
    val_rows = np.arange(0 if val is None else val.index.shape[0])
    fit = relu_ridge.fit_output_layer(heads, data, val, recipe.ridge_lambdas, rows, val_rows, recipe.matmul_dtype)
    std_H = np.asarray(data.target_std_H)
    choice = {"lambdas": list(fit.lambdas), "lambda": fit.lam.tolist(), "train_rows": int(rows.shape[0]),
              "val_rows": int(val_rows.shape[0]), "val_rms": (fit.val_rms * std_H).tolist()}
    return dict(heads, w=fit.w, b=fit.b), choice


def prepare_data(prepared, recipe: ReluRecipe, base=None):
    """Block 1 of the descent: the closed-form base, then train/val :class:`TrainData` of its residuals.

    ``-> (base, train_data, val_data or None)``; with ``recipe.standardise`` the
    windows are standardised and the residuals divided by their per-head std.
    """
    train_split = prepared.splits["train"]
    base = relu.base_fit(prepared, base=recipe.base, choice=recipe.base_choice) if base is None else base
    width = (train_split.num_lags + 1) * int(train_split.xy.shape[-1])
    mean_D, inv_std_D = np.zeros(width, np.float32), np.ones(width, np.float32)
    data = make_train_data(train_split, base, mean_D, inv_std_D)
    target_std_H = None
    if recipe.standardise:
        mean_D, inv_std_D = pipeline.window_moments(train_split)
        target_std_H = np.maximum(np.asarray(jnp.std(data.residual, axis=0)), 1e-12)
        data = data.replace(mean_D=jnp.asarray(mean_D), inv_std_D=jnp.asarray(inv_std_D),
                            residual=data.residual / target_std_H, target_std_H=jnp.asarray(target_std_H))
    if recipe.net_inputs == "current":
        # η reads only the newest row: the older rows are centred to 0 and weighted 0 (folded into W as zeros)
        F = int(train_split.xy.shape[-1])
        mean_D, inv_std_D = np.array(mean_D), np.array(inv_std_D)
        mean_D[:-F], inv_std_D[:-F] = 0.0, 0.0
        data = data.replace(mean_D=jnp.asarray(mean_D), inv_std_D=jnp.asarray(inv_std_D))
    noise = base_choice.head_noise(base, train_split) if recipe.head_state_noise else None
    if noise is not None:
        data = data.replace(noise_HxD=jnp.asarray(noise[0]), noise_map_HxD=jnp.asarray(noise[1]))
    val_split = prepared.splits.get("val")
    val = None
    if val_split is not None and val_split.num_examples:
        val = make_train_data(val_split, base, mean_D, inv_std_D, target_std_H)
    return base, data, val
