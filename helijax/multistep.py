"""Multi-step training: fine-tune a model by backpropagating through K-step rollouts (issue 8).

The one-step criterion (Eq. 2) scores f on logged windows only; in simulation
the model reads its own predicted states and errors compound. Following the
"lagged error" idea of Abbeel, Ganapathi & Ng (2005), the K-step loss scores
the model *along its own rollout*: from a logged start (p, t0) with the logged
window, Eq. 1 is integrated K_r steps with f held per sample
(:func:`helijax.dynamics.step_constant_f`), the window shifting with predicted
x and logged y exactly as in :mod:`helijax.rollout`, and the loss is

    L = (1/K_r) Σ_{k<K_r} mean_c ((f̂_k − f̃_{t0+k}) / σ_c)²                 (acceleration term)
      + λ (1/(K_r−1)) Σ_{1≤k<K_r} mean_j ((x̂_{t0+k} − x_{t0+k}) / σ^x_j)²   (state term, j ∈ v ω)

where f̂_k is the model on the k-th rolled-out window and σ, σ^x are per-
component scales. Only states that enter a window are scored, so for K_r = 1
there are none and L is exactly the one-step loss. Gradients flow through the
whole ``lax.scan`` (states, windows and Eq. 1).

Axis legend: B rollouts in a batch, N = K_r rollout steps, K lags.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from helijax import dynamics, features, rollout
from helijax.errors import HelijaxError
from helijax.models import deep


@dataclasses.dataclass(frozen=True)
class MultistepConfig:
    """K-step fine-tuning recipe (Adam) for ``relu-deep``."""

    rollout_steps: int = 25  # K_r, samples per training rollout (25 = 0.5 s at 50 Hz); 1 = one-step loss
    state_weight: float = 0.0  # λ, weight of the state term (dimensionless; both terms are unit-scale)
    steps: int = 1500  # Adam steps
    batch_size: int = 64  # rollouts per step
    learning_rate: float = 2e-4  # Adam step size; cosine decay to 10 %
    clip_norm: float = 1.0  # global gradient-norm clip (long rollouts can spike)
    training: str = "block"  # "block": η only; "joint": η and QL's coefficients
    chunk_steps: int = 250  # steps per jitted chunk; validation checked after each
    select_best: bool = True  # keep the chunk-end params with the lowest validation rollout loss

    def validate(self) -> "MultistepConfig":
        if self.rollout_steps < 1 or self.steps < 0 or self.batch_size < 1 or self.chunk_steps < 1:
            raise HelijaxError(f"multistep: invalid sizes in {self}")
        return self


def train_data(split):
    """What a K-step batch is cut from: logged states ``[P, T, 13]``, features, targets, part lengths."""
    parts = split.parts
    s_PT = np.concatenate([parts.r, parts.q, parts.v, parts.w], axis=-1).astype(np.float32)
    return {"s": jnp.asarray(s_PT), "xy": split.xy, "f": split.f, "length": jnp.asarray(parts.length)}


def scales(split):
    """σ^x: RMS of each of v, ω over the split's valid samples (floored), for the state term."""
    vw = np.asarray(split.xy)[split.parts.valid_mask()][:, :6]
    return jnp.asarray(np.maximum(np.sqrt(np.mean(vw**2, axis=0)), 1e-3), jnp.float32)


def cut_batch(data, starts_B2, num_lags: int, num_steps: int):
    """Logged start state, window, future controls, targets f̃ and x for each start ``(p, t0)``."""

    def one(pt):
        p, t = pt[0], pt[1]
        s0 = data["s"][p, t]
        win = jax.lax.dynamic_slice(data["xy"][p], (t - num_lags, 0), (num_lags + 1, features.XY_SIZE))
        ahead = jax.lax.dynamic_slice(data["xy"][p], (t + 1, 0), (num_steps, features.XY_SIZE))
        f_tgt = jax.lax.dynamic_slice(data["f"][p], (t, 0), (num_steps, 6))
        return s0, win, ahead[:, features.X_SIZE :], f_tgt, ahead[:, :6]

    return jax.vmap(one)(starts_B2)


def sample_starts(data, key, batch_size: int, num_lags: int, num_steps: int):
    """Uniform starts: a random part, then t0 uniform in [K, length − 1 − K_r]."""
    k1, k2 = jax.random.split(key)
    P = data["length"].shape[0]
    p = jax.random.randint(k1, (batch_size,), 0, P)
    hi = data["length"][p] - num_steps  # exclusive upper bound of t0
    t = num_lags + jnp.floor(jax.random.uniform(k2, (batch_size,)) * (hi - num_lags)).astype(jnp.int32)
    return jnp.stack([p, t], axis=-1)


def rollout_loss(predict_window_fn, params, s0_B, win0_B, y_next_BN8, f_tgt_BN6, x_tgt_BN6, dt,
                 f_std, x_std, state_weight=0.0):
    """The K-step loss of the module docstring for a batch of rollouts (differentiable in ``params``)."""

    def one(s0, win0, y_next, f_tgt, x_tgt):
        def body(carry, inp):
            s, win = carry
            y, f_t, x_t = inp
            f_hat = predict_window_fn(params, win[None])[0]
            s = dynamics.step_constant_f(s, f_hat, dt)
            win = rollout.shift_window(win, s, y)
            acc = jnp.mean(((f_hat - f_t) / f_std) ** 2)
            st = jnp.mean(((win[-1, :6] - x_t) / x_std) ** 2)
            return (s, win), (acc, st)

        _, (acc_N, st_N) = jax.lax.scan(body, (s0, win0), (y_next, f_tgt, x_tgt))
        return acc_N, st_N

    acc_BN, st_BN = jax.vmap(one)(s0_B, win0_B, y_next_BN8, f_tgt_BN6, x_tgt_BN6)
    # The last step's state is predicted but never read by the model: only states that feed a window count.
    state = jnp.mean(st_BN[:, :-1]) if st_BN.shape[1] > 1 else 0.0
    return jnp.mean(acc_BN) + state_weight * state


def one_step_loss(predict_window_fn, params, win_B, f_B6, f_std):
    """Eq. 2 on logged windows, mean over B and the 6 σ-scaled components (the K_r = 1 reference)."""
    return jnp.mean(((predict_window_fn(params, win_B) - f_B6) / f_std) ** 2)


def _optimizer(config: MultistepConfig):
    sched = optax.cosine_decay_schedule(config.learning_rate, max(config.steps, 1), alpha=0.1)
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(sched))


def _batch_loss(train, params, data, starts, dt, x_std, config: MultistepConfig, num_lags: int):
    full = deep.merge(params, train)
    batch = cut_batch(data, starts, num_lags, config.rollout_steps)
    return rollout_loss(deep.predict_window, full, *batch, dt, full["norm"]["f_std"], x_std, config.state_weight)


@functools.partial(jax.jit, static_argnames=("config", "num_lags", "length"))
def train_chunk(state, data, key, dt, x_std, config: MultistepConfig, num_lags: int, length: int):
    """``length`` Adam steps on fresh K-step batches in one ``lax.scan``: ``-> (state, mean loss)``."""
    opt = _optimizer(config)

    def step(st, k):
        params, train, opt_state = st
        starts = sample_starts(data, k, config.batch_size, num_lags, config.rollout_steps)
        loss, g = jax.value_and_grad(_batch_loss)(train, params, data, starts, dt, x_std, config, num_lags)
        upd, opt_state = opt.update(g, opt_state, train)
        return (params, optax.apply_updates(train, upd), opt_state), loss

    state, losses = jax.lax.scan(step, state, jax.random.split(key, length))
    return state, jnp.mean(losses)


@functools.partial(jax.jit, static_argnames=("config", "num_lags"))
def _eval_loss(params, data, starts, dt, x_std, config: MultistepConfig, num_lags: int):
    return _batch_loss({"net": params["net"]}, params, data, starts, dt, x_std, config, num_lags)


def validation_starts(split, num_steps: int, stride: int) -> np.ndarray:
    """Fixed, evenly spaced validation starts (so chunk-to-chunk scores are comparable)."""
    return rollout.start_index(split.parts.length, split.num_lags, num_steps, stride)


def fine_tune(params, prepared, config: MultistepConfig | None = None, key=None, log=None):
    """Fine-tune fitted ``relu-deep`` params with the K-step loss on the train split; returns params.

    Model selection (``select_best``) uses the same K-step loss on fixed
    validation starts. ``log`` (a list) collects per-chunk losses and wall time.
    """
    config = (config or MultistepConfig()).validate()
    key = jax.random.PRNGKey(0) if key is None else key
    train_split, val = prepared.splits["train"], prepared.splits.get("val")
    K, dt = prepared.num_lags, float(train_split.parts.dt)
    data, x_std = train_data(train_split), scales(train_split)
    train = deep.trainable(params, config.training)
    state = (params, train, _optimizer(config).init(train))
    score = _val_scorer(val, config, dt, x_std, K)
    best, best_score = params, score(params)
    done, t0 = 0, time.perf_counter()
    while done < config.steps:
        length = min(config.chunk_steps, config.steps - done)
        key, k = jax.random.split(key)
        state, loss = train_chunk(state, data, k, dt, x_std, config, K, length)
        done += length
        if not np.isfinite(float(loss)):
            raise HelijaxError(f"multistep: fine-tuning diverged at step {done} (loss {float(loss)})")
        current = deep.merge(state[0], state[1])
        val_score = score(current)
        if log is not None:
            log.append({"step": done, "train_loss": float(loss), "val_loss": val_score,
                        "wall_s": time.perf_counter() - t0})
        if not config.select_best or val_score <= best_score:
            best, best_score = current, val_score
    return best


def _val_scorer(val, config: MultistepConfig, dt, x_std, num_lags: int):
    """K-step loss on fixed validation starts (0.0 when there is no validation split)."""
    if val is None:
        return lambda params: 0.0
    starts = validation_starts(val, config.rollout_steps, max(config.rollout_steps, 10))
    if starts.shape[0] == 0:
        return lambda params: 0.0
    data = train_data(val)
    return lambda params: float(_eval_loss(params, data, jnp.asarray(starts), dt, x_std, config, num_lags))
