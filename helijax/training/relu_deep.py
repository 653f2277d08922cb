"""Training ``relu-deep`` (:mod:`helijax.models.deep`): AdamW on the one-step loss (Eq. 2), σ-scaled.

The loss is the mean over the minibatch and the six components of
``((f̂ − f̃) / σ)²``, σ the per-component RMS of the Quadratic Lag residual on the
training split, so every component weighs the same. ``training="block"``
moves η only (the paper's block-coordinate step); ``"joint"`` moves QL's
coefficients too. Selection on validation uses the RMS over all six components
(m/s² and rad/s² mixed, as the paper's overall RMS).

The chunk keys follow the run key's split chain: chunk c of a run draws its
steps from the (c + 1)-th split of the run key, so chunks — and a run resumed at
a chunk boundary — replay the same minibatches.

Axis legend: B minibatch, W window rows, F features per row, S steps.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from helijax import features
from helijax.configs import DeepConfig
from helijax.models import deep, one_step_rms
from helijax.training.loop import FitReport, Schedule, TrainState, apply_gradients, init_state, train


def one_step_loss(params, win_BxWxF, f_Bx6):
    """Eq. 2 per component, scaled by σ: mean over B and the 6 components of ((f̂ − f̃)/σ)²."""
    err = (deep.predict_window(params, win_BxWxF) - f_Bx6) / params["norm"]["f_std"]
    return jnp.mean(err**2)


def sample_batch(data, key, batch_size: int, num_lags: int):
    """A uniform minibatch of windows and targets, cut from the per-sample features on the fly."""
    pick = jax.random.randint(key, (batch_size,), 0, data["index"].shape[0])
    idx = data["index"][pick]
    return features.window(data["xy"], idx, num_lags), features.at_index(data["f"], idx)


def step(state: TrainState, data, key, config: DeepConfig, num_lags: int):
    """One AdamW step on the minibatch ``key`` draws from ``data``: ``-> (state, {"loss": scalar})``."""
    win, f = sample_batch(data, key, config.batch_size, num_lags)
    loss, grads = jax.value_and_grad(lambda t: one_step_loss(deep.merge(data["fixed"], t), win, f))(state.params)
    return apply_gradients(state, grads, config.optimizer_config()), {"loss": loss}


@functools.partial(jax.jit, static_argnames=("config", "length", "num_lags"))
def scan_steps(state: TrainState, data, chunk_key, config: DeepConfig, length: int, num_lags: int):
    """``length`` :func:`step` calls in one ``lax.scan``, on the keys ``split(chunk_key, length)``."""
    return jax.lax.scan(lambda s, k: step(s, data, k, config, num_lags), state, jax.random.split(chunk_key, length))


def chunk_key(run_key, chunk_index: int):
    """The key of chunk ``chunk_index``: the (chunk_index + 1)-th split of the run key."""
    key = run_key
    for _ in range(chunk_index + 1):
        key, sub = jax.random.split(key)
    return sub


def train_arrays(split, fixed) -> dict:
    """What a step draws from: per-sample features, targets, the example index and the frozen params."""
    return {"xy": split.xy, "f": split.f, "index": jnp.asarray(split.index), "fixed": fixed}


class OneStepTrainer:
    """A net trained on the one-step loss, validated after every chunk as one selection group (the whole net)."""

    name = ""

    def __init__(self, config, params, prepared, **schedule):
        self.config, self.fixed, self.num_lags = config, params, prepared.num_lags
        self.data = train_arrays(prepared.splits["train"], params)
        self.val = prepared.splits.get("val")
        self.has_validation = self.val is not None and self.val.num_examples > 0
        self.schedule = Schedule(name=self.name, steps=config.steps, chunk=config.chunk_steps,
                                 eval_every=config.chunk_steps, checkpoint_every=config.chunk_steps,
                                 max_to_keep=config.max_to_keep, **schedule)

    def summary(self, metrics) -> dict:
        return {"train_loss": float(np.mean(np.asarray(metrics["loss"])))}


class Trainer(OneStepTrainer):
    """relu-deep for :func:`helijax.training.loop.train`."""

    name = "relu-deep"

    def __init__(self, config: DeepConfig, params, prepared):
        super().__init__(config, params, prepared, select_best=config.select_best)

    def advance(self, state, run_key, length):
        key = chunk_key(run_key, int(state.step) // self.config.chunk_steps)
        state, metrics = scan_steps(state, self.data, key, self.config, length, self.num_lags)
        return state, metrics

    def val_score(self, train_params) -> np.ndarray:
        rms = one_step_rms(deep.predict_window, deep.merge(self.fixed, train_params), self.val)
        return np.array([float(np.sqrt(np.mean(rms**2)))])


def fit(prepared, config: DeepConfig | None = None, key=None, *, base=None, checkpoints=None, progress=False,
        on_chunk=None):
    """Fit ``relu-deep`` on ``prepared.splits["train"]``; ``key`` seeds η's init and the minibatches.

    ``-> (params, FitReport)``; ``base`` reuses a Quadratic Lag fit.
    """
    config = (config or DeepConfig()).validate()
    key = jax.random.PRNGKey(0) if key is None else key
    k_init, k_train = jax.random.split(key)
    params = deep.init_params(prepared, config, k_init, base)
    return train_from(Trainer, params, prepared, config, k_train, checkpoints=checkpoints, progress=progress,
                      on_chunk=on_chunk)


def train_from(trainer_class, params, prepared, config, run_key, *, checkpoints=None, progress=False,
               on_chunk=None):
    """Train relu-deep ``params`` with ``trainer_class`` (this module's or the K-step one): ``-> (params, report)``.

    Only ``deep.trainable(params, config.training)`` moves; the best on validation
    is kept when ``config.select_best``.
    """
    state = init_state(deep.trainable(params, config.training), config.optimizer_config())
    result = train(trainer_class(config, params, prepared), state, run_key, checkpoints=checkpoints,
                   progress=progress, on_chunk=on_chunk)
    report = FitReport(config, np.asarray(result.best_score).tolist(), np.asarray(result.best_step).tolist(),
                       result.history, result.resumed_from)
    return deep.merge(params, result.best_params), report
