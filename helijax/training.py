"""Training the ReLU Network Model's six heads (Section IV-B, V-B): block-coordinate descent.

P, Q (Quadratic Lag, Eq. 5) are fitted in closed form and frozen; the six networks
η of Eq. 7 then learn the residual f̃ − P β(x_t) − Σ Q_i β(y_{t−i}) by minibatch SGD,
all six in one jitted, vmapped (batched-einsum) step, each head on its own target
component and its own random minibatch (the paper's six independent sub-problems).

A run is a function of its key: the minibatch of step s is drawn from
``fold_in(key, s)``, so a run resumed from a checkpoint at step s replays exactly
the batches an uninterrupted run would have seen and ends bit-identical on the CPU.

Loss scaling: the loss of a head is the *mean* squared error over its minibatch
(Eq. 2 with T = B); the six heads' losses are summed, which leaves each head's
gradient equal to that of its own sub-problem.

Lowering (what makes the step fast on a CPU, measured in experiments/benchmarks/relu_step.py):
minibatches for up to ``DRAW_STEPS`` steps are drawn by one jitted call and handed
to the jitted ``lax.scan`` in both layouts, ``x [H, B, D]`` and ``xᵀ [H, D, B]``, so
the forward pass and the weight gradient are each one canonical batched matmul
(XLA folds an in-graph transpose into the dot and then picks a slow kernel); the
gradient is written out by hand for the same reason. With ``matmul_dtype =
"bfloat16"`` both matmuls take bf16 operands with fp32 accumulation (W is cast
from its fp32 master at the start of each step, which measured faster than
carrying a bf16 copy); parameters, optimiser state and the loss stay fp32.

Axis legend: H heads (6), B minibatch, E examples, D window width, N hidden units.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from helijax import features
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import pad_chunk, relu


@dataclasses.dataclass(frozen=True)
class Recipe:
    """Every hyper-parameter of one ReLU training run (units and meaning beside each)."""

    name: str = "paper"
    hidden_units: int = 2500  # N, hidden units per head (Section V-D)
    steps: int = 200_000  # SGD iterations; all six heads step together (Section V-B)
    batch_size: int = 100  # examples per minibatch, per head (Section V-B)
    optimizer: str = "momentum"  # "momentum": SGD + heavy-ball momentum (paper) | "adam"
    # Peak learning rate for our loss (mean squared error over the minibatch, inputs as
    # the network sees them: raw for paper, standardised for fast). See Recipe.paper().
    learning_rate: float = 1e-9
    momentum: float = 0.95  # heavy-ball coefficient (Section V-B)
    schedule: str = "halve"  # "halve": ×0.5 at decay_step (paper) | "cosine": warm-up then cosine to 0
    decay_step: int = 100_000  # step at which "halve" halves the learning rate
    warmup_steps: int = 0  # linear warm-up steps for "cosine"
    # Train on (p − mean) / std of the training windows and on residual targets divided by
    # their per-head std; both folded into W, B, w, b at the end (params act on raw p, f units).
    standardise: bool = False
    unit_gain: bool = False  # exemplar W_i, B_i divided by |W_i|² (same hyperplane, O(1) activations)
    init: str = "exemplar"  # "exemplar" (Section V-C) | "gaussian" (the ablation)
    gaussian_scale: float = 0.01  # std of W under gaussian init (in the network's input units)
    chunk: int = 500  # steps per jitted lax.scan call (the progress bar ticks per chunk)
    eval_every: int = 10_000  # steps between validation RMS checks (best-on-validation per head)
    checkpoint_every: int = 10_000  # steps between orbax checkpoints (and one at the end)
    max_to_keep: int = 2  # checkpoints kept on disk
    exemplar_pool: int = 65_536  # training windows gathered to draw exemplars from
    # Operand type of the two big matmuls of a step (fp32 accumulation either way):
    # "bfloat16" (1.5-1.9x faster on the AVX-512-bf16 CI CPU) | "float32". A backend that
    # cannot run bf16 matmuls falls back to float32 with a warning (runnable_recipe).
    matmul_dtype: str = "float32"

    @classmethod
    def paper(cls, **overrides) -> "Recipe":
        """Section V-B literally: SGD + momentum 0.95, B = 100, 200 000 steps, lr halved at 100 000, N = 2500, raw p.

        The learning rate is the one value that cannot be copied. Our loss is the mean
        squared error over the minibatch (Eq. 2); if the paper's Theano loss was the
        minibatch *sum*, its 1e-8 would be 1e-6 here, if the mean, 1e-8. Neither is
        stable on raw windows in our units: with exemplar weights a hidden activation
        grows like |p|², so the output layer's curvature grows like N·E|p|⁴ and the
        stable step like 1 / (N·E|p|⁴). On the simulator's 50 Hz windows
        (E|p|² ≈ 2400, N = 2500) 1e-6 and 1e-7 overflow within 10 steps and 1e-8 blows
        the validation RMS up to ~10³ m/s²; 1e-9 is the largest power of ten that is
        stable and learns (validation RMS below Quadratic Lag after 400 steps). We
        therefore use 1e-9 (the paper's value scaled by 1/10 for our input units) and
        keep everything else literal. Data with larger windows may need less: the NaN
        guard stops such a run with a message; pass ``--learning-rate``.

        The two big matmuls take bf16 operands (fp32 accumulation, fp32 parameters
        and momentum): on the paper preset, 3 000 steps end at a mean validation RMS
        of 1.25096 against 1.25093 with fp32 matmuls, and the step is 1.5-1.9x faster.
        """
        return dataclasses.replace(cls(name="paper", matmul_dtype="bfloat16"), **overrides)

    @classmethod
    def fast(cls, **overrides) -> "Recipe":
        """Our recipe: standardised inputs and targets, unit-gain exemplars, Adam, warm-up + cosine, 1/10 of the steps.

        Measured on the simulator's paper preset (N = 500, mean validation RMS over
        the six components): fast at 2 000 steps 1.92, paper at 20 000 steps 3.86
        (Quadratic Lag 4.39); fast passes paper's 20 000-step level before step 400.
        bf16 matmuls as in ``paper`` (N = 2500, 4 000 steps: mean validation RMS
        0.7859 against 0.7850 with fp32 matmuls).
        """
        base = cls(name="fast", steps=20_000, optimizer="adam", learning_rate=1e-3, schedule="cosine",
                   warmup_steps=500, standardise=True, unit_gain=True, eval_every=2_000, checkpoint_every=2_000,
                   matmul_dtype="bfloat16")
        return dataclasses.replace(base, **overrides)

    @classmethod
    def tiny(cls, **overrides) -> "Recipe":
        """A CI-sized run: N = 32, 300 steps, fp32 matmuls (exact golden values), everything else like ``fast``."""
        base = cls.fast(name="tiny", hidden_units=32, steps=300, batch_size=32, warmup_steps=20, chunk=50,
                        eval_every=100, checkpoint_every=100, exemplar_pool=4096, matmul_dtype="float32")
        return dataclasses.replace(base, **overrides)

    @classmethod
    def named(cls, name: str, **overrides) -> "Recipe":
        """``paper`` | ``fast`` | ``tiny`` with overrides."""
        if name not in RECIPES:
            raise HelijaxError(f"unknown recipe {name!r}; choose one of {', '.join(RECIPES)}")
        return getattr(cls, name)(**overrides)

    def validate(self) -> "Recipe":
        """Raise :class:`HelijaxError` on values a user could mistype."""
        if self.optimizer not in ("momentum", "adam"):
            raise HelijaxError(f"optimizer must be 'momentum' or 'adam', not {self.optimizer!r}")
        if self.schedule not in ("halve", "cosine"):
            raise HelijaxError(f"schedule must be 'halve' or 'cosine', not {self.schedule!r}")
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise HelijaxError(f"matmul dtype must be one of {', '.join(MATMUL_DTYPES)}, not {self.matmul_dtype!r}")
        if self.init not in ("exemplar", "gaussian"):
            raise HelijaxError(f"init must be 'exemplar' or 'gaussian', not {self.init!r}")
        for field in ("hidden_units", "steps", "batch_size", "chunk", "eval_every", "checkpoint_every"):
            if getattr(self, field) < 1:
                raise HelijaxError(f"{field} must be a positive integer (got {getattr(self, field)})")
        if self.schedule == "cosine" and self.warmup_steps >= self.steps:
            raise HelijaxError(f"warm-up ({self.warmup_steps} steps) must be shorter than the run ({self.steps})")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise HelijaxError(f"learning rate must be positive and finite (got {self.learning_rate})")
        for field in ("eval_every", "checkpoint_every"):
            if getattr(self, field) % self.chunk:
                raise HelijaxError(f"{field} ({getattr(self, field)}) must be a multiple of chunk ({self.chunk})")
        return self


RECIPES = ("paper", "fast", "tiny")
MATMUL_DTYPES = ("float32", "bfloat16")
DRAW_STEPS = 100  # minibatches drawn per jitted call: 2 x 47 MB of bf16 windows at the paper's shapes


# ----------------------------------------------------------------------------- data and state


@struct.dataclass
class TrainData:
    """What a step needs, on the device: per-sample features, the example index and residual targets."""

    xy: jnp.ndarray  # [P, T, 15] per-sample x_t, y_t
    index: jnp.ndarray  # [E, 2] (part, t) of every training example
    residual: jnp.ndarray  # [E, 6] (f̃ − Quadratic Lag prediction) / target_std, in units of target_std
    mean_D: jnp.ndarray  # [D] subtracted from windows (0 for raw inputs)
    inv_std_D: jnp.ndarray  # [D] multiplies windows after centring (1 for raw inputs)
    target_std_H: jnp.ndarray  # [6] residual targets are divided by this (1 for raw targets)
    num_lags: int = struct.field(pytree_node=False, default=25)


@struct.dataclass
class TrainState:
    """Everything a step changes: the step count, the stacked heads and the optimiser state."""

    step: jnp.ndarray  # int32 scalar
    heads: dict  # W [H, D, N], B [H, N], w [H, N], b [H]
    opt_state: optax.OptState


def optimizer(recipe: Recipe) -> optax.GradientTransformation:
    """The optax transformation of ``recipe`` (its learning-rate schedule included)."""
    if recipe.schedule == "halve":
        lr = optax.piecewise_constant_schedule(recipe.learning_rate, {recipe.decay_step: 0.5})
    else:
        lr = optax.warmup_cosine_decay_schedule(0.0, recipe.learning_rate, recipe.warmup_steps, recipe.steps)
    if recipe.optimizer == "momentum":
        return optax.sgd(lr, momentum=recipe.momentum)
    return optax.adam(lr)


def init_state(heads, recipe: Recipe) -> TrainState:
    """Step 0 of a run from initial heads."""
    return TrainState(step=jnp.zeros((), jnp.int32), heads=heads, opt_state=optimizer(recipe).init(heads))


def sample_batch(data: TrainData, key, batch_size: int, num_heads: int = relu.NUM_HEADS):
    """Each head's own random minibatch: windows ``[H, B, D]`` (as the network sees them) and targets ``[H, B]``."""
    pick_HxB = jax.random.randint(key, (num_heads, batch_size), 0, data.index.shape[0])
    win = features.window(data.xy, data.index[pick_HxB.reshape(-1)], data.num_lags)
    x_HxBxD = (win.reshape(num_heads, batch_size, -1) - data.mean_D) * data.inv_std_D
    r_HxB = jnp.take_along_axis(data.residual[pick_HxB], jnp.arange(num_heads)[:, None, None], axis=-1)[..., 0]
    return x_HxBxD, r_HxB


def loss_fn(heads, x_HxBxD, r_HxB):
    """Sum over heads of each head's mean squared residual error (Eq. 2 per component): ``(scalar, [H])``."""
    mse_H = jnp.mean((relu.eta(heads, x_HxBxD) - r_HxB) ** 2, axis=-1)
    return jnp.sum(mse_H), mse_H


def loss_grads(heads, W_mm, x_HxBxD, xT_HxDxB, r_HxB):
    """Gradient of :func:`loss_fn` by hand (Eq. 7–8): ``-> (grads like heads, mse [H])``.

    ``x`` and ``xᵀ`` are the same minibatch in both layouts and ``W_mm`` is W in
    their dtype, so the forward pass ``x W`` and the weight gradient ``xᵀ δ`` are
    plain batched matmuls with fp32 accumulation. The input gradient is never
    formed (p is data).
    """
    f32 = jnp.float32
    z_HxBxN = jnp.einsum("hbd,hdn->hbn", x_HxBxD, W_mm, preferred_element_type=f32) + heads["B"][:, None, :]
    a_HxBxN = jnp.maximum(z_HxBxN, 0.0)
    err_HxB = jnp.einsum("hbn,hn->hb", a_HxBxN, heads["w"]) + heads["b"][:, None] - r_HxB
    d_HxB = 2.0 * err_HxB / r_HxB.shape[-1]  # ∂loss/∂η
    dz_HxBxN = jnp.where(z_HxBxN > 0, d_HxB[..., None] * heads["w"][:, None, :], 0.0)
    gW = jnp.einsum("hdb,hbn->hdn", xT_HxDxB, dz_HxBxN.astype(x_HxBxD.dtype), preferred_element_type=f32)
    grads = {"W": gW, "B": jnp.sum(dz_HxBxN, axis=1), "w": jnp.einsum("hbn,hb->hn", a_HxBxN, d_HxB),
             "b": jnp.sum(d_HxB, axis=-1)}
    return grads, jnp.mean(err_HxB**2, axis=-1)


@struct.dataclass
class Batches:
    """Minibatches of consecutive steps, stacked on a leading step axis S (see :func:`draw_batches`)."""

    x: jnp.ndarray  # [S, H, B, D] windows as the network sees them, in the matmul dtype
    xT: jnp.ndarray  # [S, H, D, B] the same, transposed in memory
    r: jnp.ndarray  # [S, H, B] fp32 residual targets


@functools.partial(jax.jit, static_argnames=("batch_size", "length", "dtype"))
def draw_batches(data: TrainData, run_key, first_step, batch_size: int, length: int, dtype: str) -> Batches:
    """The minibatches of steps ``first_step … first_step + length − 1``; step s draws from ``fold_in(run_key, s)``.

    A separate jitted call, so that ``xT`` reaches the step as a real array rather
    than as a transpose XLA would fold into the weight-gradient matmul.
    """
    keys = jax.vmap(lambda s: jax.random.fold_in(run_key, s))(first_step + jnp.arange(length))
    x, r = jax.vmap(lambda k: sample_batch(data, k, batch_size))(keys)
    x = x.astype(dtype)
    return Batches(x=x, xT=jnp.swapaxes(x, 2, 3), r=r)


def apply_step(state: TrainState, x_HxBxD, xT_HxDxB, r_HxB, recipe: Recipe, mesh=None):
    """One optimiser step of all six heads on one minibatch: ``-> (state, {"mse": [H]})``.

    With a ``mesh`` the minibatch is split over its "batch" axis (data parallel);
    XLA inserts the gradient all-reduce, the parameters stay replicated.
    """
    if mesh is not None:
        from helijax import parallel

        x_HxBxD, xT_HxDxB, r_HxB = parallel.shard_batch(mesh, x_HxBxD, xT_HxDxB, r_HxB)
    W_mm = state.heads["W"].astype(recipe.matmul_dtype)
    grads, mse_H = loss_grads(state.heads, W_mm, x_HxBxD, xT_HxDxB, r_HxB)
    updates, opt_state = optimizer(recipe).update(grads, state.opt_state, state.heads)
    new = TrainState(step=state.step + 1, heads=optax.apply_updates(state.heads, updates), opt_state=opt_state)
    return new, {"mse": mse_H}


def train_step(state: TrainState, data: TrainData, key, recipe: Recipe, mesh=None):
    """One step on the minibatch of ``key``, all in one graph (tests use it; training uses :func:`train_chunk`)."""
    x_HxBxD, r_HxB = sample_batch(data, key, recipe.batch_size)
    return apply_step(state, x_HxBxD, jnp.swapaxes(x_HxBxD, 1, 2), r_HxB, recipe, mesh)


@functools.partial(jax.jit, static_argnames=("recipe", "mesh"))
def scan_steps(state: TrainState, batches: Batches, recipe: Recipe, mesh=None):
    """One step per pre-drawn minibatch, in one ``lax.scan`` (no per-step Python)."""

    def body(s, batch):
        return apply_step(s, batch.x, batch.xT, batch.r, recipe, mesh)

    return jax.lax.scan(body, state, batches)


def train_chunk(state: TrainState, data: TrainData, run_key, recipe: Recipe, length: int, mesh=None):
    """``length`` steps from ``state.step``: draws of up to ``DRAW_STEPS`` minibatches, each scanned in one call.

    ``-> (state, {"mse": [length, H]})``. Step s trains on the minibatch of
    ``fold_in(run_key, s)`` whatever the chunking, so a resumed run is bit-identical.
    """
    mse = []
    done = 0
    while done < length:
        n = min(DRAW_STEPS, length - done)
        batches = draw_batches(data, run_key, state.step, recipe.batch_size, n, recipe.matmul_dtype)
        state, metrics = scan_steps(state, batches, recipe, mesh)
        mse.append(metrics["mse"])
        done += n
    return state, {"mse": jnp.concatenate(mse) if len(mse) > 1 else mse[0]}


# ----------------------------------------------------------------------------- preparing a split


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
def _residual_chunk(base, xy, f, index_E2, num_lags):
    return features.at_index(f, index_E2) - relu.base_predict_window(base, features.window(xy, index_E2, num_lags))


def window_moments(split, chunk: int = 16384):
    """Mean and 1/std of every window feature over the examples of ``split`` (a constant feature gets 1/std = 1)."""
    mean, std = pipeline.window_mean_std(split, chunk)
    inv_std = np.where(std > 1e-6 * (1.0 + np.abs(mean)), 1.0 / np.maximum(std, 1e-30), 1.0)
    return mean.astype(np.float32), inv_std.astype(np.float32)


def exemplar_pool(data: TrainData, key, size: int):
    """``size`` training windows drawn at random (as the network sees them), to pick exemplars from."""
    pick = jax.random.choice(key, data.index.shape[0], (min(size, data.index.shape[0]),), replace=False)
    p = features.flat_window(data.xy, data.index[pick], data.num_lags)
    return (p - data.mean_D) * data.inv_std_D


def init_heads(data: TrainData, recipe: Recipe, key):
    """Initial heads in the network's input units, by ``recipe.init``."""
    width = (data.num_lags + 1) * features.XY_SIZE
    if recipe.init == "gaussian":
        return relu.init_gaussian(key, width, recipe.hidden_units, recipe.gaussian_scale)
    key_pool, key_init = jax.random.split(key)
    pool = exemplar_pool(data, key_pool, recipe.exemplar_pool)
    return relu.init_exemplar(key_init, pool, recipe.hidden_units, unit_gain=recipe.unit_gain)


# ----------------------------------------------------------------------------- validation


def residual_rms(heads, data: TrainData, chunk: int = 4096, matmul_dtype: str = "float32"):
    """RMS error of Eq. 6 per component over every example of ``data``, in f units: ``[H]``.

    ``matmul_dtype`` as in :class:`Recipe` (training validates with its own matmul arithmetic).
    """
    index_E2, residual_Ex6 = np.asarray(data.index), np.asarray(data.residual)
    num = index_E2.shape[0]
    W_mm = None if matmul_dtype == "float32" else heads["W"].astype(matmul_dtype)
    sq = jnp.zeros((relu.NUM_HEADS,), jnp.float32)
    for s in range(0, num, chunk):
        idx, _ = pad_chunk(index_E2[s : s + chunk], chunk)
        res, _ = pad_chunk(residual_Ex6[s : s + chunk], chunk)
        sq = sq + _sq_err_chunk(heads, W_mm, data, idx, res, min(chunk, num - s))
    return jnp.sqrt(sq / num) * data.target_std_H


@jax.jit
def _sq_err_chunk(heads, W_mm, data, index_E2, residual_Ex6, valid):
    p = features.flat_window(data.xy, index_E2, data.num_lags)
    err_ExH = relu.eta_shared(heads, (p - data.mean_D) * data.inv_std_D, W_mm) - residual_Ex6
    keep_E = jnp.arange(index_E2.shape[0]) < valid
    return jnp.sum(jnp.where(keep_E[:, None], err_ExH**2, 0.0), axis=0)


# ----------------------------------------------------------------------------- the loop


class TrainingDiverged(HelijaxError):
    """A non-finite loss or parameter; ``state`` is the last finite state (also checkpointed)."""

    def __init__(self, message, state):
        super().__init__(message)
        self.state = state


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns: final and best-on-validation heads and the history."""

    state: TrainState  # the state after the last step
    best_heads: dict  # per head, the parameters at its best validation RMS
    best_val_rms: np.ndarray  # [H] their validation RMS (residual units = f units)
    best_step: np.ndarray  # [H] step at which each was reached
    # dicts: step, train_rms [H] (minibatch RMS over the last chunk), val_rms [H] (f units),
    # elapsed_s (wall seconds since this process started the loop, validation included)
    history: list
    resumed_from: int | None  # the checkpoint step a resumed run started from
    recipe: Recipe | None = None  # the recipe that ran (matmul_dtype may have fallen back to float32)


def runnable_recipe(recipe: Recipe, state: TrainState, data: TrainData, key, mesh=None) -> Recipe:
    """``recipe``, or with fp32 matmuls (and a warning) where this backend cannot run its bf16 step.

    XLA's CPU backend runs bf16 × bf16 → fp32 matmuls only where a library kernel
    (YNNPACK on AVX-512-bf16 machines) takes them; elsewhere the step fails at run
    time. One throw-away step finds out before the run starts.
    """
    if recipe.matmul_dtype == "float32":
        return recipe
    try:
        batches = draw_batches(data, key, state.step, recipe.batch_size, 1, recipe.matmul_dtype)
        jax.block_until_ready(scan_steps(state, batches, recipe, mesh))
        return recipe
    except jax.errors.JaxRuntimeError as err:
        warnings.warn(f"{jax.devices()[0].device_kind} cannot run the {recipe.matmul_dtype} step "
                      f"({str(err).splitlines()[0][:120]}); training with float32 matmuls instead", stacklevel=2)
        return dataclasses.replace(recipe, matmul_dtype="float32")


def train(state: TrainState, data: TrainData, val: TrainData | None, key, recipe: Recipe, *,
          ckpt_dir=None, resume: bool = False, progress: bool = True, mesh=None,
          on_chunk: Callable[[int], None] | None = None) -> TrainResult:
    """Run ``recipe.steps`` steps in ``lax.scan`` chunks with validation, NaN guard, checkpoints and a bar.

    ``key`` is the run's key (batches come from ``fold_in(key, step)``). With
    ``resume`` and a checkpoint in ``ckpt_dir`` the run continues from its latest
    step. ``on_chunk(step)`` is called after each chunk (tests use it to interrupt).
    """
    recipe.validate()
    if mesh is not None:
        from helijax import parallel

        parallel.check_batch(mesh, recipe.batch_size)
        state, data = parallel.replicate(mesh, state), parallel.replicate(mesh, data)
    recipe = runnable_recipe(recipe, state, data, key, mesh)
    best = {"heads": state.heads, "val": np.full(relu.NUM_HEADS, np.inf), "step": np.zeros(relu.NUM_HEADS, np.int64)}
    history, resumed_from = [], None
    mgr = _checkpoint_manager(ckpt_dir, recipe) if ckpt_dir is not None else None
    if mgr is not None and mgr.latest_step() is not None:
        if not resume:
            raise HelijaxError(f"{ckpt_dir} already holds a checkpoint (step {mgr.latest_step()}); "
                               "pass --resume to continue it or choose another directory")
        state, best, history = _restore(mgr, state, best)
        resumed_from = int(state.step)
        if mesh is not None:
            state = parallel.replicate(mesh, state)
    bar = _progress_bar(progress, recipe.steps, int(state.step))
    started = time.perf_counter()
    try:
        while int(state.step) < recipe.steps:
            length = min(recipe.chunk, recipe.steps - int(state.step))
            new_state, metrics = train_chunk(state, data, key, recipe, length, mesh)
            _guard(new_state, metrics, state, mgr, best, history)
            state, step = new_state, int(new_state.step)
            train_rms_H = np.sqrt(np.asarray(metrics["mse"]).mean(0)) * np.asarray(data.target_std_H)
            entry = {"step": step, "train_rms": train_rms_H.tolist(), "elapsed_s": time.perf_counter() - started}
            if val is not None and (step % recipe.eval_every == 0 or step == recipe.steps):
                val_rms_H = np.asarray(residual_rms(state.heads, val, matmul_dtype=recipe.matmul_dtype))
                entry["val_rms"] = _update_best(best, state.heads, val_rms_H, step)
            history.append(entry)
            if mgr is not None and (step % recipe.checkpoint_every == 0 or step == recipe.steps):
                _save(mgr, state, best, history)
            _tick(bar, length, entry)
            if on_chunk is not None:
                on_chunk(step)
    finally:
        if bar is not None:
            bar.close()
        if mgr is not None:
            mgr.wait_until_finished()
    if val is None:
        best = {"heads": state.heads, "val": np.full(relu.NUM_HEADS, np.nan),
                "step": np.full(relu.NUM_HEADS, int(state.step))}
    return TrainResult(state, best["heads"], best["val"], best["step"], history, resumed_from, recipe)


def _update_best(best, heads, val_rms_H, step):
    """Keep, head by head, the parameters with the lowest validation RMS (each head is its own problem)."""
    better_H = val_rms_H < best["val"]
    pick = jnp.asarray(better_H)
    best["heads"] = jax.tree.map(lambda new, old: jnp.where(pick.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                                 heads, best["heads"])
    best["val"] = np.where(better_H, val_rms_H, best["val"])
    best["step"] = np.where(better_H, step, best["step"])
    return val_rms_H.tolist()


def _guard(new_state, metrics, last_good, mgr, best, history):
    """Stop on a non-finite loss or parameter, keeping (and checkpointing) the last finite state."""
    finite = bool(jnp.all(jnp.isfinite(metrics["mse"]))) and all(
        bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(new_state.heads))
    if finite:
        return
    mse = np.asarray(metrics["mse"])
    first_bad = int(last_good.step) + int(np.argmax(~np.isfinite(mse).all(axis=1))) + 1
    if mgr is not None:
        _save(mgr, last_good, best, history)
        mgr.wait_until_finished()
    raise TrainingDiverged(
        f"training diverged: non-finite loss or parameters by step {first_bad}; kept the last finite state "
        f"(step {int(last_good.step)}){' in the checkpoint' if mgr is not None else ''}. "
        "Lower the learning rate (--learning-rate) or use --recipe fast.", last_good)


def _progress_bar(progress, total, initial):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="relu-net", unit="step", dynamic_ncols=True)


def _tick(bar, length, entry):
    if bar is None:
        return
    post = {"loss": f"{np.mean(entry['train_rms']):.4g}"}
    if "val_rms" in entry:
        post["val_rms"] = f"{np.mean(entry['val_rms']):.4g}"
    bar.set_postfix(post, refresh=False)
    bar.update(length)


# ----------------------------------------------------------------------------- checkpoints


def _checkpoint_manager(ckpt_dir, recipe: Recipe):
    import orbax.checkpoint as ocp

    ckpt_dir = os.path.abspath(os.fspath(ckpt_dir))
    os.makedirs(ckpt_dir, exist_ok=True)
    meta_path = os.path.join(ckpt_dir, "recipe.json")
    meta = dataclasses.asdict(recipe)
    if os.path.exists(meta_path):
        with open(meta_path) as fh:
            old = json.load(fh)
        if old != meta:
            diff = sorted(k for k in meta if old.get(k) != meta[k])
            raise HelijaxError(f"{ckpt_dir} holds a run with a different recipe (differs in {', '.join(diff)})")
    else:
        with open(meta_path, "w") as fh:
            json.dump(meta, fh, indent=1)
    options = ocp.CheckpointManagerOptions(max_to_keep=recipe.max_to_keep, create=True)
    return ocp.CheckpointManager(ckpt_dir, options=options)


def _payload(state, best, history):
    return {"state": {"step": state.step, "heads": state.heads, "opt_state": state.opt_state},
            "best": {"heads": best["heads"], "val": jnp.asarray(best["val"], jnp.float32),
                     "step": jnp.asarray(best["step"], jnp.int32)}}


def _save(mgr, state, best, history):
    import orbax.checkpoint as ocp

    mgr.save(int(state.step), args=ocp.args.StandardSave(_payload(state, best, history)), force=True)
    mgr.wait_until_finished()
    with open(os.path.join(os.fspath(mgr.directory), f"history-{int(state.step)}.json"), "w") as fh:
        json.dump(history, fh)


def _restore(mgr, state, best):
    import orbax.checkpoint as ocp

    step = mgr.latest_step()
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), jnp.asarray(a).dtype),
                            _payload(state, best, []))
    got = mgr.restore(step, args=ocp.args.StandardRestore(abstract))
    s = got["state"]
    state = TrainState(step=s["step"], heads=s["heads"], opt_state=s["opt_state"])
    best = {"heads": got["best"]["heads"], "val": np.asarray(got["best"]["val"], np.float64),
            "step": np.asarray(got["best"]["step"], np.int64)}
    history_path = os.path.join(os.fspath(mgr.directory), f"history-{step}.json")
    history = json.load(open(history_path)) if os.path.exists(history_path) else []
    return state, best, history


# ----------------------------------------------------------------------------- fitting a Prepared


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """The ``config`` of the relu-net registry entry: a recipe and where its checkpoints go."""

    recipe: Recipe = dataclasses.field(default_factory=Recipe.fast)
    checkpoint_dir: str | None = None  # orbax checkpoints of the run (None: none written)
    resume: bool = False  # continue the run in checkpoint_dir from its latest step
    progress: bool = True  # tqdm bar with step, loss, validation RMS and ETA


@dataclasses.dataclass
class FitReport:
    """Side information of :func:`fit`: the recipe, validation RMS per head and the training history."""

    recipe: Recipe
    best_val_rms: list
    best_step: list
    history: list
    resumed_from: int | None


def fit(prepared, recipe: Recipe, key, *, ckpt_dir=None, resume=False, progress=True, mesh=None, on_chunk=None):
    """Fit the ReLU Network Model (Eq. 6) to ``prepared``: base first, then the six heads. ``-> (params, FitReport)``.

    Returned ``params`` act on raw windows (standardisation folded in) and hold the
    per-head best-on-validation heads.
    """
    recipe.validate()
    base, data, val = prepare_data(prepared, recipe)
    key_init, key_run = jax.random.split(key)
    state = init_state(init_heads(data, recipe, key_init), recipe)
    result = train(state, data, val, key_run, recipe, ckpt_dir=ckpt_dir, resume=resume, progress=progress,
                   mesh=mesh, on_chunk=on_chunk)
    heads = relu.fold_standardisation(result.best_heads, data.mean_D, data.inv_std_D, data.target_std_H)
    report = FitReport(result.recipe, np.asarray(result.best_val_rms).tolist(),
                       np.asarray(result.best_step).tolist(), result.history, result.resumed_from)
    return {"base": base, "heads": heads}, report


def prepare_data(prepared, recipe: Recipe):
    """Block 1 of the descent: the closed-form base, then train/val :class:`TrainData` of its residuals.

    ``-> (base, train_data, val_data or None)``; with ``recipe.standardise`` the
    windows are standardised and the residuals divided by their per-head std.
    """
    train_split = prepared.splits["train"]
    base = relu.base_fit(prepared)
    width = (train_split.num_lags + 1) * features.XY_SIZE
    mean_D, inv_std_D = np.zeros(width, np.float32), np.ones(width, np.float32)
    data = make_train_data(train_split, base, mean_D, inv_std_D)
    target_std_H = None
    if recipe.standardise:
        mean_D, inv_std_D = window_moments(train_split)
        target_std_H = np.maximum(np.asarray(jnp.std(data.residual, axis=0)), 1e-12)
        data = data.replace(mean_D=jnp.asarray(mean_D), inv_std_D=jnp.asarray(inv_std_D),
                            residual=data.residual / target_std_H, target_std_H=jnp.asarray(target_std_H))
    val_split = prepared.splits.get("val")
    val = None
    if val_split is not None and val_split.num_examples:
        val = make_train_data(val_split, base, mean_D, inv_std_D, target_std_H)
    return base, data, val
