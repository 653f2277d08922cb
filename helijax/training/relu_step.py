"""relu-net's training step (Section IV-B, V-B): the six heads of Eq. 7 in one jitted batched step.

P, Q (Quadratic Lag, Eq. 5) are fitted in closed form and frozen (:mod:`.relu_data`); the six networks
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
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from helijax import features
from helijax.configs import ReluRecipe
from helijax.models import pad_chunk, relu
from helijax.training import loop, parallel
from helijax.training.loop import TrainState, apply_gradients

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



def _warn_fp32(recipe: ReluRecipe, err) -> None:
    warnings.warn(f"{jax.devices()[0].device_kind} cannot run the {recipe.matmul_dtype} step "
                  f"({str(err).splitlines()[0][:120]}); training with float32 matmuls instead", stacklevel=3)

