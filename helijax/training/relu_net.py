"""Training the ReLU Network Model's six heads (Section IV-B, V-B): block-coordinate descent.

P, Q (Quadratic Lag, Eq. 5) are fitted in closed form and frozen; the six networks
η of Eq. 7 then learn the residual f̃ − P β(x_t) − Σ Q_i β(y_{t−i}) by minibatch SGD,
all six in one jitted batched step, each head on its own target component and
its own random minibatch (the paper's six independent sub-problems).

The minibatch of step s is drawn from ``fold_in(run_key, s)``, so a run resumed
from a checkpoint at step s replays exactly the batches an uninterrupted run
would have seen.

Loss scaling: the loss of a head is the *mean* squared error over its minibatch
(Eq. 2 with T = B); the six heads' losses are summed, which leaves each head's
gradient equal to that of its own sub-problem.

Lowering (what makes the step fast on a CPU; ``make bench`` measures it):
minibatches for up to ``DRAW_STEPS`` steps are drawn by one jitted call and handed
to the jitted ``lax.scan`` in both layouts, ``x [H, B, D]`` and ``xᵀ [H, D, B]``, so
the forward pass and the weight gradient are each one canonical batched matmul
(XLA folds an in-graph transpose into the dot and then picks a slow kernel); the
gradient is written out by hand for the same reason. With ``matmul_dtype =
"bfloat16"`` both matmuls take bf16 operands with fp32 accumulation (W is cast
from its fp32 master at the start of each step); parameters, optimiser state and
the loss stay fp32.

Axis legend: H heads (6), B minibatch, S steps, E examples, D flat window width, N hidden units.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from helijax import features
from helijax.configs import ReluRecipe
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import base_choice, linear, one_step_rms, pad_chunk, relu
from helijax.training import loop, parallel, relu_budget, relu_ridge
from helijax.training.loop import Schedule, TrainState, apply_gradients, train

DRAW_STEPS = 100  # minibatches drawn per jitted call: 2 x 47 MB of bf16 windows at the paper's shapes


@struct.dataclass
class TrainData:
    """What a step needs, on the device: per-sample features, the example index and residual targets."""

    xy: jnp.ndarray  # [P, T, F] per-sample x_t, y_t
    index: jnp.ndarray  # [E, 2] (part, t) of every example
    residual: jnp.ndarray  # [E, 6] (f̃ − Quadratic Lag prediction) / target_std, in units of target_std
    mean_D: jnp.ndarray  # [D] subtracted from windows (0 for raw inputs)
    inv_std_D: jnp.ndarray  # [D] multiplies windows after centring (1 for raw inputs)
    target_std_H: jnp.ndarray  # [6] residual targets are divided by this (1 for raw targets)
    num_lags: int = struct.field(pytree_node=False)
    # Training under the base's state noise (ReluRecipe.head_state_noise; base_choice.head_noise): per head, the
    # std of the noise on each raw window entry [6, D], and the base's change per unit of it [6, D]
    noise_HxD: jnp.ndarray | None = None
    noise_map_HxD: jnp.ndarray | None = None


@struct.dataclass
class Batches:
    """Minibatches of consecutive steps, stacked on a leading step axis S (see :func:`draw_batches`)."""

    x: jnp.ndarray  # [S, H, B, D] windows as the network sees them, in the matmul dtype
    xT: jnp.ndarray  # [S, H, D, B] the same, transposed in memory
    r: jnp.ndarray  # [S, H, B] fp32 residual targets


def init_state(heads, recipe: ReluRecipe) -> TrainState:
    """Step 0 of a run from initial heads."""
    return loop.init_state(heads, recipe.optimizer_config())


def sample_batch(data: TrainData, key, batch_size: int, num_heads: int = relu.NUM_HEADS):
    """Each head's own random minibatch: windows ``[H, B, D]`` (as the network sees them) and targets ``[H, B]``."""
    pick_HxB = jax.random.randint(key, (num_heads, batch_size), 0, data.index.shape[0])
    win = features.window(data.xy, data.index[pick_HxB.reshape(-1)], data.num_lags)
    p_HxBxD = win.reshape(num_heads, batch_size, -1)
    r_HxB = jnp.take_along_axis(data.residual[pick_HxB], jnp.arange(num_heads)[:, None, None], axis=-1)[..., 0]
    if data.noise_HxD is not None:
        # the window as a free run might hand it over; the target stays f̃, so the base's share moves with the noise
        e_HxBxD = jax.random.normal(jax.random.fold_in(key, 1), p_HxBxD.shape) * data.noise_HxD[:, None, :]
        p_HxBxD = p_HxBxD + e_HxBxD
        r_HxB = r_HxB - jnp.einsum("hbd,hd->hb", e_HxBxD, data.noise_map_HxD) / data.target_std_H[:, None]
    return (p_HxBxD - data.mean_D) * data.inv_std_D, r_HxB


def loss_grads(heads, W_mm, x_HxBxD, xT_HxDxB, r_HxB):
    """Gradient of the summed per-head mean squared error of Eq. 6–8, by hand: ``-> (grads like heads, mse [H])``.

    ``x`` and ``xᵀ`` are the same minibatch in both layouts and ``W_mm`` is W in
    their dtype, so the forward pass ``x W`` and the weight gradient ``xᵀ δ`` are
    plain batched matmuls with fp32 accumulation. The input gradient is never
    formed (p is data).
    """
    z_HxBxN = relu.preactivation(W_mm, heads["B"], x_HxBxD)
    a_HxBxN = relu.phi(z_HxBxN)
    err_HxB = relu.output(heads, a_HxBxN) - r_HxB
    d_HxB = 2.0 * err_HxB / r_HxB.shape[-1]  # ∂loss/∂η
    dz_HxBxN = jnp.where(z_HxBxN > 0, d_HxB[..., None] * heads["w"][:, None, :], 0.0)
    gW = jnp.einsum("hdb,hbn->hdn", xT_HxDxB, dz_HxBxN.astype(x_HxBxD.dtype), preferred_element_type=jnp.float32)
    grads = {"W": gW, "B": jnp.sum(dz_HxBxN, axis=1), "w": jnp.einsum("hbn,hb->hn", a_HxBxN, d_HxB),
             "b": jnp.sum(d_HxB, axis=-1)}
    return grads, jnp.mean(err_HxB**2, axis=-1)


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


def step(state: TrainState, batch: Batches, key, recipe: ReluRecipe, mesh=None, l2_H=None):
    """One optimiser step of all six heads on one pre-drawn minibatch: ``-> (state, {"loss": mse [H]})``.

    ``l2_H``: per head, a penalty l2 |w|² on the output weights added to the loss
    (the ridge's, when :mod:`.relu_budget` chose one; None: none, the paper's loss).
    ``key`` is unused (the minibatch was drawn from it already). With a ``mesh``
    the minibatch is split over its "batch" axis (data parallel); XLA inserts the
    gradient all-reduce, the parameters stay replicated.
    """
    del key
    x_HxBxD, xT_HxDxB, r_HxB = batch.x, batch.xT, batch.r
    if mesh is not None:
        x_HxBxD, xT_HxDxB, r_HxB = parallel.shard_batch(mesh, x_HxBxD, xT_HxDxB, r_HxB)
    W_mm = state.params["W"].astype(recipe.matmul_dtype)
    grads, mse_H = loss_grads(state.params, W_mm, x_HxBxD, xT_HxDxB, r_HxB)
    if l2_H is not None:
        grads = dict(grads, w=grads["w"] + 2.0 * l2_H[:, None] * state.params["w"])
    return apply_gradients(state, grads, recipe.optimizer_config()), {"loss": mse_H}


@functools.partial(jax.jit, static_argnames=("recipe", "mesh"))
def scan_steps(state: TrainState, batches: Batches, recipe: ReluRecipe, mesh=None, l2_H=None):
    """One :func:`step` per pre-drawn minibatch, in one ``lax.scan`` (no per-step Python)."""
    return jax.lax.scan(lambda s, b: step(s, b, None, recipe, mesh, l2_H), state, batches)


def advance(state: TrainState, data: TrainData, run_key, recipe: ReluRecipe, length: int, mesh=None, l2_H=None):
    """``length`` steps from ``state.step``: draws of up to ``DRAW_STEPS`` minibatches, each scanned in one call.

    ``-> (state, {"loss": [length, H]})``. Step s trains on the minibatch of
    ``fold_in(run_key, s)`` whatever the chunking, so a resumed run is bit-identical.
    """
    losses, done = [], 0
    while done < length:
        n = min(DRAW_STEPS, length - done)
        batches = draw_batches(data, run_key, state.step, recipe.batch_size, n, recipe.matmul_dtype)
        state, metrics = scan_steps(state, batches, recipe, mesh, l2_H)
        losses.append(metrics["loss"])
        done += n
    return state, {"loss": jnp.concatenate(losses) if len(losses) > 1 else losses[0]}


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


# ----------------------------------------------------------------------------- validation


def residual_rms(heads, data: TrainData, chunk: int = 4096, matmul_dtype: str = "float32"):
    """RMS error of Eq. 6 per component over every example of ``data``, in f units: ``[H]``.

    ``matmul_dtype`` as in :class:`~helijax.configs.ReluRecipe` (training validates with its own matmul
    arithmetic).
    """
    index_Ex2, residual_Ex6 = np.asarray(data.index), np.asarray(data.residual)
    num = index_Ex2.shape[0]
    W_mm = None if matmul_dtype == "float32" else heads["W"].astype(matmul_dtype)
    sq = jnp.zeros((relu.NUM_HEADS,), jnp.float32)
    for s in range(0, num, chunk):
        idx, _ = pad_chunk(index_Ex2[s : s + chunk], chunk)
        res, _ = pad_chunk(residual_Ex6[s : s + chunk], chunk)
        sq = sq + _sq_err_chunk(heads, W_mm, data, idx, res, min(chunk, num - s))
    return jnp.sqrt(sq / num) * data.target_std_H


@jax.jit
def _sq_err_chunk(heads, W_mm, data, index_Ex2, residual_Ex6, valid):
    p = features.flat_window(data.xy, index_Ex2, data.num_lags)
    err_ExH = relu.eta_shared(heads, (p - data.mean_D) * data.inv_std_D, W_mm) - residual_Ex6
    keep_E = jnp.arange(index_Ex2.shape[0]) < valid
    return jnp.sum(jnp.where(keep_E[:, None], err_ExH**2, 0.0), axis=0)


# ----------------------------------------------------------------------------- the trainer


def runnable_recipe(recipe: ReluRecipe, state: TrainState, data: TrainData, key, mesh=None) -> ReluRecipe:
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
        _warn_fp32(recipe, err)
        return dataclasses.replace(recipe, matmul_dtype="float32")


class Trainer:
    """relu-net for :func:`helijax.training.loop.train`: six heads, chosen head by head."""

    def __init__(self, recipe: ReluRecipe, data: TrainData, val: TrainData | None, mesh=None, l2_H=None,
                 deadline_s: float | None = None, stop_step: int | None = None):
        self.recipe, self.data, self.val, self.mesh, self.l2_H = recipe, data, val, mesh, l2_H
        advice = "Lower the learning rate (--learning-rate)" + ("" if recipe.name == "fast" else
                                                                 " or use --recipe fast")
        self.schedule = Schedule(name="relu-net", steps=recipe.steps, chunk=recipe.chunk,
                                 eval_every=recipe.eval_every, checkpoint_every=recipe.checkpoint_every,
                                 max_to_keep=recipe.max_to_keep, groups=relu.NUM_HEADS,
                                 patience=recipe.patience or None, deadline_s=deadline_s, stop_step=stop_step,
                                 retries=recipe.retries, advice=advice + ".")
        self.has_validation = val is not None

    @property
    def learning_rate(self) -> float:
        return self.recipe.learning_rate

    def backed_off(self) -> "Trainer":
        """The same run at ``recipe.backoff`` × its learning rate (the loop rewinds it after a blow-up)."""
        recipe = dataclasses.replace(self.recipe, learning_rate=self.recipe.learning_rate * self.recipe.backoff)
        return Trainer(recipe, self.data, self.val, self.mesh, self.l2_H, self.schedule.deadline_s,
                       self.schedule.stop_step)

    def advance(self, state, run_key, length):
        return advance(state, self.data, run_key, self.recipe, length, self.mesh, self.l2_H)

    def place(self, state):
        """Put a restored state where the run's arrays live (every device of the mesh)."""
        if self.mesh is None:
            return state
        return parallel.replicate(self.mesh, state)

    def val_score(self, heads) -> np.ndarray:
        return np.asarray(residual_rms(heads, self.val, matmul_dtype=self.recipe.matmul_dtype))

    def summary(self, metrics) -> dict:
        train_rms_H = np.sqrt(np.asarray(metrics["loss"]).mean(0)) * np.asarray(self.data.target_std_H)
        return {"train_rms": train_rms_H.tolist()}


@dataclasses.dataclass
class FitReport:
    """Side information of a fit: the recipe that ran, validation per group and the training history."""

    config: object
    best_val: list
    best_step: list
    history: list
    resumed_from: int | None
    choice: dict | None = None  # what was chosen on validation before or instead of training (relu-net)
    setup_s: float | None = None  # wall seconds from the call to the first training step (base, init, ridge)


def fit(prepared, recipe: ReluRecipe, key, *, checkpoints=None, progress=True, mesh=None, on_chunk=None,
        plan: dict | None = None):
    """Fit the ReLU Network Model (Eq. 6) to ``prepared``: base first, then the six heads. ``-> (params, FitReport)``.

    Returned ``params`` act on raw windows (standardisation folded in) and hold the
    per-head best-on-validation heads. A planned recipe (a work or wall-clock
    budget) plans N, λ and the steps first (:mod:`.relu_budget`); ``plan``, one
    such fit's record (``model.json``'s ``fit.choice.budget``), is replayed exactly.
    """
    recipe.validate()
    if plan is not None and not recipe.planned:
        raise HelijaxError("a recorded plan replays a planned fit: the recipe must plan (the fast recipe without "
                           "--steps, or --budget-s)")
    started = time.perf_counter()
    base, data, val = prepare_data(prepared, recipe)
    key_init, key_run = jax.random.split(key)
    heads = init_heads(data, recipe, key_init)
    # keys of the new options are folded from key_init, so runs without them stay bit-identical
    val_train = validation_subset(val, recipe, jax.random.fold_in(key_init, 1))
    if mesh is not None:
        parallel.check_batch(mesh, recipe.batch_size)
        data = parallel.replicate(mesh, data)
    if recipe.matmul_dtype != "float32":  # a backend without bf16 matmuls: fp32 (a capability, never a timing)
        probe = relu_budget.truncate(heads, relu_budget.unit_grid(recipe.hidden_units)[-1]) if recipe.planned else heads
        recipe = runnable_recipe(recipe, init_state(probe, recipe), data, key_run, mesh)
    l2_H, record = None, None
    if recipe.planned:
        planned = plan_budget(heads, data, val_train, val, recipe, jax.random.fold_in(key_init, 2), key_run, started,
                              checkpoints, mesh, replay=plan)
        recipe, heads, l2_H, record = planned["recipe"], planned["heads"], planned["l2"], planned["record"]
        choice = {"budget": record}
    else:
        heads, choice = output_start(heads, data, val_train, recipe, jax.random.fold_in(key_init, 2))
    state = init_state(heads, recipe)
    if mesh is not None:
        state = parallel.replicate(mesh, state)
    setup_s = time.perf_counter() - started
    deadline_s, stop_step = _deadline(record, setup_s)
    relu_budget.save_plan(checkpoints, record)
    result = train(Trainer(recipe, data, val_train, mesh, l2_H, deadline_s, stop_step), state, key_run,
                   checkpoints=checkpoints, progress=progress, on_chunk=on_chunk)
    if record is not None:  # where a wall-clock plan's deadline stopped it: what a replay stops at
        record["deadline_step"] = next((h["step"] for h in result.history if h.get("stopped_at_deadline")), None)
    heads = relu.fold_standardisation(result.best_params, data.mean_D, data.inv_std_D, data.target_std_H)
    params, final_val = never_worse_than_base({"base": base, "heads": heads}, prepared.splits.get("val"))
    # chosen on the subsample, scored on the whole split (the fp32 check's numbers)
    best_val = result.best_score if val_train is val else final_val
    report = FitReport(recipe, np.asarray(best_val).tolist(), np.asarray(result.best_step).tolist(),
                       result.history, result.resumed_from, choice, setup_s)
    return params, report


def _deadline(record: dict | None, setup_s: float) -> tuple[float | None, int | None]:
    """``-> (deadline in training seconds, or None; step to stop at, or None)`` of a plan's record.

    A work plan has neither. A wall-clock plan stops at what was left of its budget
    when training began (a resumed run keeps the deadline its plan recorded); a
    replayed plan stops at the step its original stopped at, not on the clock.
    """
    if record is None:
        return None, None
    if record.get("replayed"):
        return None, record.get("deadline_step")
    if record["budget"] == "work":
        return None, None
    if record.get("deadline_s") is None:
        record["deadline_s"] = max(0.0, record["planned_s"] - (setup_s - record["planned_at_s"]))
    return record["deadline_s"], None


def plan_budget(heads, data, val_train, val, recipe: ReluRecipe, key, run_key, started: float, checkpoints=None,
                mesh=None, replay: dict | None = None) -> dict:
    """The run :mod:`.relu_budget` plans within ``recipe.work_budget`` (or ``recipe.budget_s`` seconds from
    ``started``): ``-> {"recipe", "heads", "l2" [H] or None, "record"}``.

    A resumed run (``checkpoints`` holding a plan) and ``replay`` (a recorded plan)
    replay the saved N, steps and dtype; λ comes from the same ridge table.
    """
    recipe = dataclasses.replace(recipe, steps=relu_budget.step_cap(recipe, data.index.shape[0]))
    counts = relu_budget.unit_grid(recipe.hidden_units)
    saved = relu_budget.load_plan(checkpoints)
    if saved is None and replay is not None:
        saved = dict(replay, replayed=True)
    clock = None
    if saved is not None:
        _check_replayable(saved, counts)
        recipe = dataclasses.replace(recipe, matmul_dtype=saved["matmul_dtype"])
        affordable = tuple(int(c) for c in saved["ridge_counts"])
        steps_at = lambda n: int(saved["steps"])  # noqa: E731
    elif recipe.budget_s is not None:
        clock = _Clock(heads, counts[-1], data, val_train, val, recipe, run_key, started, mesh)
        affordable = relu_budget.affordable(counts, clock.steps_at, recipe)
        steps_at = clock.steps_at
    else:
        steps_at = lambda n: relu_budget.steps_for_work(recipe.work_budget, n, recipe)  # noqa: E731
        affordable = relu_budget.affordable(counts, steps_at, recipe)
    n, table, pick_H = affordable[0] if saved is None else int(saved["hidden_units"]), None, None
    if val_train is not None:  # validation's choice among the affordable n (the data may want fewer units)
        k, _, table = relu_budget.choose_capacity(relu_budget.truncate(heads, affordable[0]), data, val_train,
                                                  dataclasses.replace(recipe, hidden_units=affordable[0]), key,
                                                  data.target_std_H, counts=affordable)
        n = affordable[k] if saved is None else n
        pick_H = table["pick"][affordable.index(n)] if saved is None else _recorded_pick(saved, recipe)
    steps = steps_at(n)
    heads, l2_H, lam_H = _planned_heads(relu_budget.truncate(heads, n), table, affordable, n, pick_H, recipe)
    if saved is not None:
        record = saved
    else:
        record = relu_budget.Plan(
            budget="work" if clock is None else "time", hidden_units=int(n), steps=int(steps),
            lam=tuple(float(v) for v in lam_H),
            l2=tuple(float(v) for v in (np.zeros(relu.NUM_HEADS) if l2_H is None else np.asarray(l2_H))),
            unit_counts=tuple(int(c) for c in counts), ridge_counts=tuple(int(c) for c in affordable),
            ridge_val_rms=[] if table is None else np.asarray(table["rms_f"]).tolist(),
            ridge_overall=[] if table is None else np.asarray(table["overall"]).tolist(),
            matmul_dtype=recipe.matmul_dtype, work=float(steps * recipe.batch_size * n),
            step_ms={} if clock is None else clock.step_ms(),
            planned_s=None if clock is None else float(clock.left_s()),
            planned_at_s=None if clock is None else float(time.perf_counter() - started),
            deadline_s=None).as_dict()
    return {"recipe": relu_budget.planned_recipe(recipe, n, steps), "heads": heads, "l2": l2_H, "record": record}


def _recorded_pick(saved: dict, recipe: ReluRecipe) -> np.ndarray:
    """``[H]`` index into ``recipe.ridge_lambdas`` of each head's recorded λ (a replay keeps the plan's λ)."""
    grid = [float(v) for v in recipe.ridge_lambdas]
    missing = [v for v in saved["lam"] if float(v) not in grid]
    if missing:
        raise HelijaxError(f"the recorded plan's ridge λ {missing} are not in this recipe's grid {grid}")
    return np.asarray([grid.index(float(v)) for v in saved["lam"]])


def _check_replayable(saved: dict, counts: tuple) -> None:
    if tuple(saved.get("unit_counts", ())) != counts:
        raise HelijaxError(f"the recorded plan chose among N = {list(saved.get('unit_counts', []))}, this recipe's "
                           f"grid is {list(counts)}: replay it with the --hidden-units it was planned with")


class _Clock:
    """The opt-in wall-clock budget's costs: the steps that fit at n, from timed trials (each n timed once)."""

    def __init__(self, heads, smallest: int, data, val_train, val, recipe: ReluRecipe, run_key, started, mesh=None):
        self.heads, self.data, self.val_train, self.recipe = heads, data, val_train, recipe
        self.run_key, self.started, self.mesh = run_key, started, mesh
        self.timing = {}
        self._time(smallest)
        self.final_s = _final_check_s(self.timing[smallest][1], val_train, val)

    def _time(self, n: int) -> None:
        if n not in self.timing:
            self.timing[n] = _timed_trial(self.heads, n, self.data, self.val_train, self.recipe, self.run_key,
                                          self.mesh)

    def per_step_s(self, n: int) -> float:
        """Seconds per step at n, its share of the validation checks included."""
        step_s, check_s = self.timing[n]
        return step_s + check_s / min(self.recipe.eval_every, self.recipe.steps)

    def left_s(self) -> float:
        return self.recipe.budget_s - (time.perf_counter() - self.started) - self.final_s

    def steps_at(self, n: int) -> int:
        """The steps that fit at n in what is left; an n whose cost, extrapolated as fixed + per unit from the
        two largest n timed, misses the need by more than ``EXTRAPOLATION_SLACK`` is not timed (0)."""
        if n not in self.timing:
            below = sorted(self.timing)[-2:]
            if len(below) == 2:
                (n0, n1), (t0, t1) = below, [self.per_step_s(c) for c in below]
                guess = t1 + (t1 - t0) * (n - n1) / (n1 - n0)
                need = self.recipe.budget_min_fraction * self.recipe.steps
                if relu_budget.steps_within(self.left_s(), guess, self.recipe) < relu_budget.EXTRAPOLATION_SLACK * need:
                    return 0
            self._time(n)
        return relu_budget.steps_within(self.left_s(), self.per_step_s(n), self.recipe)

    def step_ms(self) -> dict:
        return {int(n): 1e3 * self.per_step_s(n) for n in self.timing}


def _final_check_s(check_s: float, val_train, val) -> float:
    """The final fp32 check on the whole validation split, from the time of one check on the subsample."""
    if val_train is None:
        return 0.0
    return check_s * relu_budget.FINAL_CHECK_FACTOR * val.index.shape[0] / val_train.index.shape[0]


def _planned_heads(heads, table, counts, n: int, pick_H, recipe: ReluRecipe):
    """``-> (heads, l2 [H] or None, λ [H])``: the n-unit layer with its ridge output layer (``output_init``) and
    the ridge's penalty λ · mean unit power, per head; without validation: as drawn, no penalty."""
    if table is None:
        return heads, None, np.full(relu.NUM_HEADS, min(recipe.ridge_lambdas))
    k = counts.index(n)
    lam_H = np.asarray(recipe.ridge_lambdas, float)[pick_H]
    l2_H = jnp.asarray(lam_H * table["power"][:, :n].mean(axis=1), jnp.float32)
    if recipe.output_init == "ridge":
        wb_HxM = table["wb"][k][pick_H, np.arange(relu.NUM_HEADS)]
        ok_H = jnp.all(jnp.isfinite(wb_HxM), axis=-1)  # a head no λ could solve starts at η = 0
        wb_HxM = jnp.where(ok_H[:, None], wb_HxM, 0.0)
        heads = dict(heads, w=wb_HxM[:, :n], b=wb_HxM[:, -1])
    return heads, l2_H, lam_H


def _timed_trial(heads, n: int, data, val_train, recipe: ReluRecipe, run_key, mesh=None):
    """``-> (seconds per step, seconds per validation check)`` at n, timed on thrown-away calls (drawing the
    minibatches included)."""
    trial = relu_budget.planned_recipe(recipe, n, recipe.steps)
    state = init_state(relu_budget.truncate(heads, n), trial)
    step_s = _warm_step_s(state, data, trial, run_key, mesh)
    check_s = 0.0
    if val_train is not None:
        check_s = relu_budget.time_step(lambda: residual_rms(state.params, val_train, matmul_dtype=trial.matmul_dtype))
    return step_s, check_s


def _warm_step_s(state, data, recipe: ReluRecipe, run_key, mesh=None) -> float:
    """Seconds per step of one call drawing and scanning ``TIMED_STEPS`` minibatches, both compiled ahead of
    time, so that the one call timed is warm and no steps run only to compile."""
    length = relu_budget.TIMED_STEPS
    draw = draw_batches.lower(data, run_key, state.step, batch_size=recipe.batch_size, length=length,
                              dtype=recipe.matmul_dtype).compile()
    scan = scan_steps.lower(state, draw.out_info, recipe=recipe, mesh=mesh).compile()
    t0 = time.perf_counter()
    jax.block_until_ready(scan(state, draw(data, run_key, state.step)))
    return (time.perf_counter() - t0) / length


def _warn_fp32(recipe: ReluRecipe, err) -> None:
    warnings.warn(f"{jax.devices()[0].device_kind} cannot run the {recipe.matmul_dtype} step "
                  f"({str(err).splitlines()[0][:120]}); training with float32 matmuls instead", stacklevel=3)


def never_worse_than_base(params, val):
    """Switch off (η = 0) every head whose final fp32 model is worse on validation than the base alone.

    ``-> (params, validation RMS per component of the result [6], None without validation)``.

    Selection during training scores in the step's arithmetic (bf16 matmuls, the
    network's standardised units); this last check in fp32 on raw windows makes
    the guarantee exact: each component is at worst its closed-form base.
    """
    if val is None or val.num_examples == 0:
        return params, None
    full = one_step_rms(relu.predict_window, params, val)
    base = one_step_rms(linear.predict_window, params["base"], val)
    worse = jnp.asarray(full > base)
    if not bool(jnp.any(worse)):
        return params, full
    heads = dict(params["heads"], w=jnp.where(worse[:, None], 0.0, params["heads"]["w"]),
                 b=jnp.where(worse, 0.0, params["heads"]["b"]))
    return dict(params, heads=heads), np.minimum(full, base)
