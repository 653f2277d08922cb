"""Multi-step training: fine-tune a model by backpropagating through K-step rollouts.

The one-step criterion (Eq. 2) scores f on logged windows only; in simulation
the model reads its own predicted states and errors compound. Following the
"lagged error" idea of Abbeel, Ganapathi & Ng (2005), the K-step loss scores
the model *along its own rollout*: from a logged start (p, t0) with the logged
window, Eq. 1 is integrated K_r steps with f held per sample
(:func:`helijax.models.stepping.step`, the integrator every rollout uses), the
window shifting with predicted x and logged y, and the loss is

    L = (1/K_r) Σ_{k<K_r} mean_c ((f̂_k − f̃_{t0+k}) / σ_c)²                 (acceleration term)
      + λ (1/(K_r−1)) Σ_{1≤k<K_r} mean_j ((x̂_{t0+k} − x_{t0+k}) / σ^x_j)²   (state term, j ∈ v ω)

where f̂_k is the model on the k-th rolled-out window and σ, σ^x are per-
component scales. Only states that enter a window are scored, so for K_r = 1
there are none and L is exactly the one-step loss. Gradients flow through the
whole ``lax.scan`` (states, windows and Eq. 1).

Two fine-tunes share the loss: :func:`fine_tune` for relu-deep (one K_r, selected on the
validation K-step loss) and :func:`fine_tune_relu` for the paper's relu-net (``relu-net-ms``: a
curriculum over K_r, the six η heads and, with ``training = "joint"``, the base's coefficients
(:func:`tuned_base`), selected on validation rollouts and one-step error, never saved worse on
validation rollouts than its one-step start).

Axis legend: B rollouts in a batch, S = K_r rollout steps, W window rows, F features per row,
Y = 2 C control features, D flat window width, H heads (6), N hidden units per head, M = H · N,
R validation rollouts.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import MultistepConfig
from helijax.data import pipeline
from helijax.models import deep, linear, relu, stepping
from helijax.training.loop import FitReport, Schedule, TrainingDiverged, TrainState, apply_gradients, init_state, train
from helijax.training.relu_deep import chunk_key, train_from


def train_data(split) -> dict:
    """What a K-step batch is cut from: logged states ``[P, T, 13]``, features, targets, part lengths."""
    return {"s": jnp.asarray(split.parts.states()), "xy": split.xy, "f": split.f,
            "length": jnp.asarray(split.parts.length)}


def scales(split):
    """σ^x: RMS of each of v, ω over the split's valid samples (floored), for the state term."""
    vw = np.asarray(split.xy)[split.parts.valid_mask()][:, :6]
    return jnp.asarray(np.maximum(np.sqrt(np.mean(vw**2, axis=0)), 1e-3), jnp.float32)


def cut_batch(data, starts_Bx2, num_lags: int, num_steps: int):
    """Logged start state, window, future controls, targets f̃ and x for each start ``(p, t0)``."""
    F = data["xy"].shape[-1]

    def one(pt):
        p, t = pt[0], pt[1]
        s0 = data["s"][p, t]
        win = jax.lax.dynamic_slice(data["xy"][p], (t - num_lags, 0), (num_lags + 1, F))
        ahead = jax.lax.dynamic_slice(data["xy"][p], (t + 1, 0), (num_steps, F))
        f_tgt = jax.lax.dynamic_slice(data["f"][p], (t, 0), (num_steps, 6))
        return s0, win, ahead[:, features.X_SIZE :], f_tgt, ahead[:, :6]

    return jax.vmap(one)(starts_Bx2)


def sample_starts(data, key, batch_size: int, num_lags: int, num_steps: int):
    """Uniform starts: a random part, then t0 uniform in [K, length − 1 − K_r]."""
    k1, k2 = jax.random.split(key)
    P = data["length"].shape[0]
    p = jax.random.randint(k1, (batch_size,), 0, P)
    hi = data["length"][p] - num_steps  # exclusive upper bound of t0
    t = num_lags + jnp.floor(jax.random.uniform(k2, (batch_size,)) * (hi - num_lags)).astype(jnp.int32)
    return jnp.stack([p, t], axis=-1)


def rollout_loss(predict_window_fn, params, s0_B, win0_B, y_next_BxSxY, f_tgt_BxSx6, x_tgt_BxSx6, dt,
                 f_std, x_std, state_weight=0.0):
    """The K-step loss of the module docstring for a batch of rollouts (differentiable in ``params``)."""

    def one(s0, win0, y_next, f_tgt, x_tgt):
        def body(carry, inp):
            s, win = carry
            y, f_t, x_t = inp
            s, win, f_hat = stepping.step(predict_window_fn, params, s, win, y, dt)
            acc = jnp.mean(((f_hat - f_t) / f_std) ** 2)
            st = jnp.mean(((win[-1, :6] - x_t) / x_std) ** 2)
            return (s, win), (acc, st)

        _, (acc_S, st_S) = jax.lax.scan(body, (s0, win0), (y_next, f_tgt, x_tgt))
        return acc_S, st_S

    acc_BxS, st_BxS = jax.vmap(one)(s0_B, win0_B, y_next_BxSxY, f_tgt_BxSx6, x_tgt_BxSx6)
    # The last step's state is predicted but never read by the model: only states that feed a window count.
    state = jnp.mean(st_BxS[:, :-1]) if st_BxS.shape[1] > 1 else 0.0
    return jnp.mean(acc_BxS) + state_weight * state


def one_step_loss(predict_window_fn, params, win_B, f_Bx6, f_std):
    """Eq. 2 on logged windows, mean over B and the 6 σ-scaled components (the K_r = 1 reference)."""
    return jnp.mean(((predict_window_fn(params, win_B) - f_Bx6) / f_std) ** 2)


def _batch_loss(train_params, fixed, data, starts, dt, x_std, config: MultistepConfig, num_lags: int):
    full = deep.merge(fixed, train_params)
    batch = cut_batch(data, starts, num_lags, config.rollout_steps)
    return rollout_loss(deep.predict_window, full, *batch, dt, full["norm"]["f_std"], x_std, config.state_weight)


def step(state: TrainState, data, key, config: MultistepConfig, num_lags: int):
    """One clipped-Adam step on fresh K-step rollouts drawn by ``key``: ``-> (state, {"loss": scalar})``."""
    starts = sample_starts(data, key, config.batch_size, num_lags, config.rollout_steps)
    loss, g = jax.value_and_grad(_batch_loss)(state.params, data["fixed"], data, starts, data["dt"], data["x_std"],
                                              config, num_lags)
    return apply_gradients(state, g, config.optimizer_config()), {"loss": loss}


@functools.partial(jax.jit, static_argnames=("config", "num_lags", "length"))
def scan_steps(state: TrainState, data, chunk_key, config: MultistepConfig, num_lags: int, length: int):
    """``length`` :func:`step` calls in one ``lax.scan``, on the keys ``split(chunk_key, length)``."""
    return jax.lax.scan(lambda s, k: step(s, data, k, config, num_lags), state, jax.random.split(chunk_key, length))


@functools.partial(jax.jit, static_argnames=("config", "num_lags"))
def _eval_loss(params, data, starts, dt, x_std, config: MultistepConfig, num_lags: int):
    return _batch_loss({"net": params["net"]}, params, data, starts, dt, x_std, config, num_lags)


class Trainer:
    """The K-step fine-tune for :func:`helijax.training.loop.train`, selected on the validation K-step loss."""

    def __init__(self, config: MultistepConfig, params, prepared):
        train_split = prepared.splits["train"]
        self.config, self.fixed, self.num_lags = config, params, prepared.num_lags
        dt, x_std = float(train_split.parts.dt), scales(train_split)
        self.data = dict(train_data(train_split), fixed=params, dt=dt, x_std=x_std)
        self.val_data, self.val_starts = None, None
        val = prepared.splits.get("val")
        if val is not None:
            starts = features.rollout_starts(val.parts.length, val.num_lags, config.rollout_steps,
                                             max(config.rollout_steps, 10))
            if starts.shape[0]:
                self.val_data, self.val_starts = train_data(val), jnp.asarray(starts)
        self.has_validation = self.val_data is not None
        self.schedule = Schedule(name="multistep", steps=config.steps, chunk=config.chunk_steps,
                                 eval_every=config.chunk_steps, checkpoint_every=config.chunk_steps,
                                 max_to_keep=config.max_to_keep, select_best=config.select_best)

    def advance(self, state, run_key, length):
        key = chunk_key(run_key, int(state.step) // self.config.chunk_steps)
        return scan_steps(state, self.data, key, self.config, self.num_lags, length)

    def val_score(self, train_params) -> np.ndarray:
        params = deep.merge(self.fixed, train_params)
        loss = _eval_loss(params, self.val_data, self.val_starts, self.data["dt"], self.data["x_std"], self.config,
                          self.num_lags)
        return np.array([float(loss)])

    def summary(self, metrics) -> dict:
        return {"train_loss": float(np.mean(np.asarray(metrics["loss"])))}


def fine_tune(params, prepared, config: MultistepConfig | None = None, key=None, *, checkpoints=None,
              progress=False, on_chunk=None):
    """Fine-tune fitted ``relu-deep`` params with the K-step loss on the train split: ``-> (params, FitReport)``."""
    config = (config or MultistepConfig()).validate()
    key = jax.random.PRNGKey(0) if key is None else key
    return train_from(Trainer, params, prepared, config, key, checkpoints=checkpoints, progress=progress,
                      on_chunk=on_chunk)


# ----------------------------------------------------------------------------- relu-net: the six η heads (Eq. 6–8)
# The same K-step loss for the paper's model. Only η moves (W, B, w, b of the six heads); the closed-form base of
# Eq. 6 stays frozen. η trains in the units the fast recipe trained it in: inputs (p − m)·s, outputs in σ (the
# base residual's per-component RMS), so one Adam step size suits every weight (the fitted heads act on raw p).
# Cost: each predicted sample streams the six heads' first layer (D × 6N, 23 MB in fp32 at N = 2500) forward and
# again for the input gradient, so both matmuls take bf16 operands (fp32 accumulation) with W stored once as
# [D, M] and once transposed [M, D]; the weight gradient is never accumulated step by step inside the scan: a zero
# perturbation ε added to the pre-activation of every step has cotangent ∂L/∂z, and after the scan
# ∂L/∂W = Σ_k p̂_kᵀ (∂L/∂z_k) is one matmul over all steps and rollouts of the batch (M = 6 N).


def relu_norm(params, prepared) -> dict:
    """The fine-tune's fixed units: window moments of the training split and σ of the base residual."""
    train = prepared.splits["train"]
    mean_D, inv_std_D = pipeline.window_moments(train)
    return {"mean_D": jnp.asarray(mean_D), "inv_std_D": jnp.asarray(inv_std_D),
            "f_std": deep.residual_std(params["base"], train)}


def to_unit_heads(heads, norm) -> dict:
    """Fitted heads on raw p -> trainable heads on (p − m)·s with outputs in σ: the inverse of
    :func:`helijax.models.relu.fold_standardisation`, laid out as W ``[D, M]``, B ``[M]`` (M = H · N)."""
    H, D, N = heads["W"].shape
    W_HxDxN = heads["W"] / norm["inv_std_D"][None, :, None]
    B_HxN = heads["B"] + jnp.einsum("d,hdn->hn", norm["mean_D"], heads["W"])
    return {"W_DxM": jnp.transpose(W_HxDxN, (1, 0, 2)).reshape(D, H * N), "B_M": B_HxN.reshape(H * N),
            "w_HxN": heads["w"] / norm["f_std"][:, None], "b_H": heads["b"] / norm["f_std"]}


def from_unit_heads(tp, norm) -> dict:
    """Trainable heads (:func:`to_unit_heads`) -> relu-net heads on raw p, in f units (a joint fine-tune's base
    change, ``dbase_DxH``, is :func:`tuned_base`'s)."""
    H, N = tp["w_HxN"].shape
    D = tp["W_DxM"].shape[0]
    heads = {"W": jnp.transpose(tp["W_DxM"].reshape(D, H, N), (1, 0, 2)), "B": tp["B_M"].reshape(H, N),
             "w": tp["w_HxN"], "b": tp["b_H"]}
    return relu.fold_standardisation(heads, norm["mean_D"], norm["inv_std_D"], norm["f_std"])


@jax.custom_vjp
def _hidden(mm, p_ExD, eps_ExM):
    """First-layer pre-activation p̂ W + ε in ``mm``'s dtype (fp32 accumulation): ``[E, D] -> [E, M]``.

    The reverse pass gives p̂ its cotangent through the stored Wᵀ and ε the
    pre-activation's own; W itself gets none here (see the section comment).
    """
    return jnp.dot(p_ExD.astype(mm["W_DxM"].dtype), mm["W_DxM"], preferred_element_type=jnp.float32) + eps_ExM


def _hidden_fwd(mm, p_ExD, eps_ExM):
    return _hidden(mm, p_ExD, eps_ExM), mm


def _hidden_bwd(mm, ct_ExM):
    ct_p = jnp.dot(ct_ExM.astype(mm["Wt_MxD"].dtype), mm["Wt_MxD"], preferred_element_type=jnp.float32)
    return jax.tree.map(jnp.zeros_like, mm), ct_p, ct_ExM


_hidden.defvjp(_hidden_fwd, _hidden_bwd)


def matmul_weights(W_DxM, dtype: str) -> dict:
    """W in both layouts, in the matmul dtype, materialised (a transpose XLA folds into a dot picks a slow kernel)."""
    W = W_DxM.astype(dtype)
    return jax.lax.stop_gradient(jax.lax.optimization_barrier({"W_DxM": W, "Wt_MxD": W.T}))


def unit_predict_window(params, win_ExWxF):
    """Eq. 6 with the trainable heads: base + σ · η((p − m)·s), ``[E, W, F] -> [E, 6]``.

    ``params``: ``mm`` (:func:`matmul_weights`), ``B_M``, ``w_HxN``, ``b_H``, ``eps`` ``[E, M]`` (zeros; its
    gradient is ∂L/∂z), ``base`` and ``norm`` (frozen).
    """
    norm = params["norm"]
    p_ExD = (win_ExWxF.reshape(win_ExWxF.shape[0], -1) - norm["mean_D"]) * norm["inv_std_D"]
    z_ExM = _hidden(params["mm"], p_ExD, params["eps"]) + params["B_M"]
    a_ExHxN = relu.phi(z_ExM).reshape(p_ExD.shape[0], *params["w_HxN"].shape)
    eta_ExH = jnp.einsum("ehn,hn->eh", a_ExHxN, params["w_HxN"]) + params["b_H"]
    return linear.predict_window(tuned_base(params), win_ExWxF) + eta_ExH * norm["f_std"]


def tuned_base(params):
    """The base of a joint fine-tune: ``coef + Δ ⊙ scale`` (Δ trainable, ``dbase_DxH``); the frozen base otherwise.

    ``scale`` (``norm["base_scale"]``) is σ_h over each design column's RMS on the training split, zero
    outside the block a component's base reads: Δ = 1 moves f_h by about σ_h, and no component takes
    up a design it was not chosen for.
    """
    base = params["base"]
    if "dbase_DxH" not in params:
        return base
    return dataclasses.replace(base, coef=base.coef + params["dbase_DxH"] * params["norm"]["base_scale"])


def base_scale(base, prepared, f_std_H) -> jnp.ndarray:
    """``norm["base_scale"]`` of :func:`tuned_base` for ``base`` on ``prepared``'s training split."""
    rms = []
    for m in linear.mixed_members(base.model):
        G, _, _, n = linear.split_sums(prepared, m, base.num_lags, "train")
        rms.append(np.sqrt(np.diag(G) / n))
    rms_D = np.concatenate(rms)
    used_DxH = np.zeros(np.shape(base.coef), bool)
    start = 0
    for r in rms:
        block = slice(start, start + r.shape[0])
        used_DxH[block] = np.any(np.asarray(base.coef)[block] != 0, axis=0)[None]  # the component reads this member
        start += r.shape[0]
    scale = np.where(used_DxH & (rms_D[:, None] > 0), np.asarray(f_std_H)[None] / np.maximum(rms_D, 1e-12)[:, None],
                     0.0)
    return jnp.asarray(scale, jnp.float32)


def _relu_rollout_terms(small, eps_BxSxM, mm, fixed, batch, dt, x_std):
    """σ-scaled f error ``[B, S]``, state error ``[B, S]`` and the standardised windows ``[B, S, D]`` seen."""
    s0_B, win0_B, y_next_BxSxY, f_tgt_BxSx6, x_tgt_BxSx6 = batch
    norm = fixed["norm"]

    def one(s0, win0, y_next, f_tgt, x_tgt, eps_SxM):
        def body(carry, inp):
            s, win = carry
            y, f_t, x_t, eps = inp
            params = dict(small, mm=mm, base=fixed["base"], norm=norm, eps=eps[None])
            p_hat = (win.reshape(-1) - norm["mean_D"]) * norm["inv_std_D"]
            s, win, f_hat = stepping.step(unit_predict_window, params, s, win, y, dt)
            acc = jnp.mean(((f_hat - f_t) / norm["f_std"]) ** 2)
            st = jnp.mean(((win[-1, :6] - x_t) / x_std) ** 2)
            return (s, win), (acc, st, jax.lax.stop_gradient(p_hat))

        _, out = jax.lax.scan(body, (s0, win0), (y_next, f_tgt, x_tgt, eps_SxM))
        return out

    return jax.vmap(one)(s0_B, win0_B, y_next_BxSxY, f_tgt_BxSx6, x_tgt_BxSx6, eps_BxSxM)


def relu_rollout_loss(tp, fixed, batch, dt, x_std, state_weight: float = 0.0, dtype: str = "float32"):
    """The K-step loss of the module docstring for relu-net's trainable heads ``tp`` (:func:`to_unit_heads`)."""
    return _relu_loss({k: v for k, v in tp.items() if k != "W_DxM"}, _zero_eps(tp, batch),
                      matmul_weights(tp["W_DxM"], dtype), fixed, batch, dt, x_std, state_weight)[0]


def _zero_eps(tp, batch):
    B, S = batch[2].shape[:2]
    return jnp.zeros((B, S, tp["B_M"].shape[0]), jnp.float32)


def _relu_loss(small, eps, mm, fixed, batch, dt, x_std, state_weight):
    acc_BxS, st_BxS, p_BxSxD = _relu_rollout_terms(small, eps, mm, fixed, batch, dt, x_std)
    state = jnp.mean(st_BxS[:, :-1]) if st_BxS.shape[1] > 1 else 0.0
    return jnp.mean(acc_BxS) + state_weight * state, p_BxSxD


def relu_loss_grads(tp, fixed, batch, dt, x_std, state_weight: float = 0.0, dtype: str = "float32"):
    """``(loss, ∂loss/∂tp)`` of :func:`relu_rollout_loss`, W's gradient as one matmul after the scan."""
    small = {k: v for k, v in tp.items() if k != "W_DxM"}
    (loss, p_BxSxD), (g_small, g_eps) = jax.value_and_grad(_relu_loss, argnums=(0, 1), has_aux=True)(
        small, _zero_eps(tp, batch), matmul_weights(tp["W_DxM"], dtype), fixed, batch, dt, x_std, state_weight)
    D, M = tp["W_DxM"].shape
    pT_DxR = jax.lax.optimization_barrier(p_BxSxD.reshape(-1, D).T.astype(dtype))
    gW = jnp.dot(pT_DxR, g_eps.reshape(-1, M).astype(dtype), preferred_element_type=jnp.float32)
    return loss, dict(g_small, W_DxM=gW)


def relu_step(state: TrainState, data, key, config: MultistepConfig, num_lags: int):
    """One clipped-Adam step of relu-net's heads on fresh K-step rollouts drawn by ``key``."""
    starts = sample_starts(data, key, config.batch_size, num_lags, config.rollout_steps)
    batch = cut_batch(data, starts, num_lags, config.rollout_steps)
    loss, g = relu_loss_grads(state.params, data["fixed"], batch, data["dt"], data["x_std"], config.state_weight,
                              config.matmul_dtype)
    return apply_gradients(state, g, config.optimizer_config()), {"loss": loss}


@functools.partial(jax.jit, static_argnames=("config", "num_lags", "length"))
def relu_scan_steps(state: TrainState, data, chunk_key, config: MultistepConfig, num_lags: int, length: int):
    """``length`` :func:`relu_step` calls in one ``lax.scan``, on the keys ``split(chunk_key, length)``."""
    return jax.lax.scan(lambda s, k: relu_step(s, data, k, config, num_lags), state,
                        jax.random.split(chunk_key, length))


# ----------------------------------------------------------------------------- relu-net: choosing on validation


def _logged_window_states(data, starts_Rx2, num_steps: int):
    """Logged states ``[R, S + 1, 13]`` from each start."""
    return jax.vmap(lambda pt: jax.lax.dynamic_slice(data["s"][pt[0]], (pt[1], 0), (num_steps + 1, 13)))(starts_Rx2)


@functools.partial(jax.jit, static_argnames=("num_lags", "num_steps", "dtype"))
def _val_errors(tp, fixed, data, starts_Rx2, one_win, one_f, dt, num_lags: int, num_steps: int, dtype: str):
    """Validation rollouts of the heads ``tp``: per-step RMS of v [m/s], attitude [deg], position [m] over the
    rollouts ``[S + 1]`` each, and the σ-scaled one-step MSE on the windows ``one_win``."""
    mm = matmul_weights(tp["W_DxM"], dtype)
    small = {k: v for k, v in tp.items() if k != "W_DxM"}
    params = dict(small, mm=mm, base=fixed["base"], norm=fixed["norm"])
    s0, win0, y_next, _, _ = cut_batch(data, starts_Rx2, num_lags, num_steps)
    M = tp["B_M"].shape[0]

    def one(s0, win0, y_SxY):
        def body(carry, y):
            s, win = carry
            s, win, _ = stepping.step(unit_predict_window, dict(params, eps=jnp.zeros((1, M))), s, win, y, dt)
            return (s, win), s

        return jnp.concatenate([s0[None], jax.lax.scan(body, (s0, win0), y_SxY)[1]])

    pred = jax.vmap(one)(s0, win0, y_next)
    true = _logged_window_states(data, starts_Rx2, num_steps)
    # a rollout that blows up counts as a large finite error, so it is never chosen and never NaNs the score
    rms = stepping.capped_rms(stepping.state_errors(pred, true))
    f_hat = unit_predict_window(dict(params, eps=jnp.zeros((one_win.shape[0], M))), one_win)
    one_mse = jnp.mean(((f_hat - one_f) / fixed["norm"]["f_std"]) ** 2)
    return rms, one_mse


VAL_ERRORS = ("v", "attitude", "position", "w")  # the free-run errors the selection score averages


class ReluValidation:
    """The fine-tune's selection score on the validation split (lower is better; the one-step start scores 1).

    score = (rollout + w · one_step) / (1 + w), where ``rollout`` is the mean over the horizons of
    ``config.val_horizons_s`` and over v, attitude, position and ω of the validation rollouts' RMS error divided by
    the start's, and ``one_step`` the σ-scaled one-step MSE on ``config.val_one_step_examples`` validation
    windows divided by the start's.
    """

    def __init__(self, split, fixed, config: MultistepConfig, start_tp):
        self.config, self.fixed, self.num_lags = config, fixed, split.num_lags
        rate = 1.0 / float(split.parts.dt)
        self.dt = float(split.parts.dt)
        self.steps_at = [features.lags_for(h, rate) for h in config.val_horizons_s]
        self.num_steps = max(self.steps_at)
        stride = None if config.val_start_stride_s is None else features.lags_for(config.val_start_stride_s, rate)
        self.starts = jnp.asarray(features.rollout_starts(split.parts.length, split.num_lags, self.num_steps, stride))
        self.data = train_data(split)
        index = np.asarray(split.index)
        pick = np.unique(np.linspace(0, index.shape[0] - 1, min(config.val_one_step_examples, index.shape[0]))
                         .astype(np.int64))
        self.one_win = features.window(split.xy, index[pick], split.num_lags)
        self.one_f = features.at_index(split.f, index[pick])
        self.available = self.starts.shape[0] > 0 and index.shape[0] > 0
        self._last = (None, None)  # (params, errors): a stage's start is the stage before's best, scored once
        self.ref = self.errors(start_tp) if self.available else None

    def errors(self, tp) -> dict:
        if self._last[0] is tp:
            return self._last[1]
        out = self._errors(tp)
        self._last = (tp, out)
        return out

    def _errors(self, tp) -> dict:
        rms, one = _val_errors(tp, self.fixed, self.data, self.starts, self.one_win, self.one_f, self.dt,
                               self.num_lags, self.num_steps, self.config.matmul_dtype)
        out = {k: np.asarray(v, np.float64)[self.steps_at] for k, v in rms.items()}
        out["one_step"] = float(one)
        return out

    def parts(self, tp) -> tuple[float, float]:
        """``(rollout, one_step)``: each the candidate's error over the start's (1 at the start)."""
        e = self.errors(tp)
        ratios = [np.mean(e[k] / np.maximum(self.ref[k], 1e-12)) for k in VAL_ERRORS]
        return float(np.mean(ratios)), e["one_step"] / max(self.ref["one_step"], 1e-30)

    def score(self, tp) -> float:
        roll, one = self.parts(tp)
        w = self.config.val_one_step_weight
        return (roll + w * one) / (1.0 + w)


class ReluTrainer:
    """One stage (one K_r) of relu-net's K-step fine-tune for :func:`helijax.training.loop.train`."""

    def __init__(self, config: MultistepConfig, data, validation: ReluValidation | None, num_lags: int):
        self.config, self.data, self.validation, self.num_lags = config, data, validation, num_lags
        self.has_validation = validation is not None and validation.available
        self.schedule = Schedule(name=f"relu-net K={config.rollout_steps}", steps=config.steps,
                                 chunk=config.chunk_steps, eval_every=config.chunk_steps,
                                 checkpoint_every=config.chunk_steps, max_to_keep=config.max_to_keep,
                                 select_best=True)

    def advance(self, state, run_key, length):
        key = chunk_key(run_key, int(state.step) // self.config.chunk_steps)
        return relu_scan_steps(state, self.data, key, self.config, self.num_lags, length)

    def val_score(self, tp) -> np.ndarray:
        return np.array([self.validation.score(tp)])

    def summary(self, metrics) -> dict:
        return {"train_loss": float(np.mean(np.asarray(metrics["loss"])))}


def fine_tune_relu(params, prepared, config: MultistepConfig | None = None, key=None, *, progress=False):
    """K-step fine-tune of a fitted relu-net's η heads through their own rollouts, K_r by ``config.curriculum``;
    with ``config.training == "joint"`` the base's coefficients too (:func:`tuned_base`).

    Each stage starts from the best of the one before; every stage's start is a
    candidate, the one-step model included, and the candidate with the lowest
    :class:`ReluValidation` score is kept. Last, a candidate whose validation
    rollouts are worse than the one-step start's (its ``rollout`` part above 1)
    is dropped for the start: the saved model is never worse on validation
    rollouts than the model it was tuned from. ``-> (params, FitReport)``; the
    report's history lists every stage.
    """
    config = (config or MultistepConfig()).validate()
    key = jax.random.PRNGKey(0) if key is None else key
    train_split = prepared.splits["train"]
    norm = relu_norm(params, prepared)
    start = to_unit_heads(params["heads"], norm)
    if config.training == "joint":  # the base's coefficients train too (tuned_base)
        norm = dict(norm, base_scale=base_scale(params["base"], prepared, norm["f_std"]))
        start = dict(start, dbase_DxH=jnp.zeros(np.shape(params["base"].coef), jnp.float32))
    fixed = {"base": params["base"], "norm": norm}
    data = dict(train_data(train_split), fixed=fixed, dt=float(train_split.parts.dt), x_std=scales(train_split))
    val = prepared.splits.get("val")
    validation = ReluValidation(val, fixed, config, start) if val is not None and val.num_examples else None
    stages = config.curriculum or (config.rollout_steps,)
    tp, history, best_score, best_step = start, [], [1.0], [0]
    for i, k_r in enumerate(stages):
        stage = dataclasses.replace(config, rollout_steps=int(k_r))
        state = init_state(tp, stage.optimizer_config())
        try:
            result = train(ReluTrainer(stage, data, validation, prepared.num_lags), state, jax.random.fold_in(key, i),
                           progress=progress)
        except TrainingDiverged as err:  # keep the best so far; later stages would start from a blown-up model
            history.append({"stage": i, "rollout_steps": int(k_r), "diverged": str(err)})
            break
        history += [dict(h, stage=i, rollout_steps=int(k_r)) for h in result.history]
        tp, best_score, best_step = result.best_params, np.asarray(result.best_score).tolist(), \
            np.asarray(result.best_step).tolist()
    unchanged = all(np.array_equal(np.asarray(tp[k]), np.asarray(start[k])) for k in start)
    kept = "one-step start (no stage improved on its validation score)" if unchanged else "fine-tuned"
    if validation is not None and validation.available and not unchanged:
        roll, _ = validation.parts(tp)
        if not roll <= 1.0:
            tp, kept = start, "one-step start (the fine-tune's validation rollouts were worse)"
    history.append({"kept": kept})
    tuned = dict(params, heads=from_unit_heads(tp, norm), base=tuned_base(dict(tp, base=params["base"], norm=norm)))
    return tuned, FitReport(config, best_score, best_step, history, None)
