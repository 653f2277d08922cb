"""Training the generic ``mlp`` (:mod:`helijax.models.mlp`): AdamW with early stopping on validation.

The loss is the mean over the minibatch and the six components of
``((f̂ − f̃) / σ_f)²`` (targets standardised on train). Validation uses the RMS over
all six components; the run stops after ``patience`` validations without a new
best and keeps the best (scikit-learn's ``early_stopping``, on helijax's own
validation split instead of a random tenth of the windows).

``state_noise`` α > 0 trains on windows whose every v, ω entry carries i.i.d.
Gaussian noise of α × that channel's std on train, the target f̃ unchanged: the
windows a free run hands over are the model's own, imperfect states, and exact
differencing of ω stops paying (the MLP's share of issue 33's state noise; relu-net's
closed-form base gets it in closed form, :mod:`helijax.models.base_choice`).

Axis legend: B minibatch, W window rows, F features per row.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from helijax.configs import MLPConfig
from helijax.models import base_choice, mlp, one_step_rms
from helijax.training.loop import FitReport, TrainState, apply_gradients, init_state, train
from helijax.training.relu_deep import OneStepTrainer, sample_batch


def loss(net, params: mlp.MLPParams, win_BxWxF, f_Bx6):
    """Six unit-scale squared errors, averaged: the one-step loss (Eq. 2) on standardised targets."""
    err = (mlp.predict_window(params.replace(net=net), win_BxWxF) - f_Bx6) / params.norm["f_std"]
    return jnp.mean(err**2)


def state_noise_std(split, alpha: float) -> np.ndarray:
    """The noise std of each feature of a window row ``[F]``: α × the channel's std on v, ω, zero elsewhere."""
    std = np.zeros(int(split.xy.shape[-1]), np.float32)
    std[:6] = alpha * base_choice.state_std(split)
    return std


def step(state: TrainState, data, key, config: MLPConfig):
    """One AdamW step on the minibatch ``key`` draws: ``-> (state, {"loss": scalar})``."""
    win, f = sample_batch(data, key, config.batch_size, data["fixed"].num_lags)
    if config.state_noise > 0:
        win = win + jax.random.normal(jax.random.fold_in(key, 1), win.shape) * data["noise_F"]
    value, grads = jax.value_and_grad(loss)(state.params, data["fixed"], win, f)
    return apply_gradients(state, grads, config.optimizer_config()), {"loss": value}


@functools.partial(jax.jit, static_argnames=("config", "length"))
def scan_steps(state: TrainState, data, run_key, config: MLPConfig, length: int):
    """``length`` steps from ``state.step``; step s draws its minibatch from ``fold_in(run_key, s)``."""
    keys = jax.vmap(lambda s: jax.random.fold_in(run_key, s))(state.step + jnp.arange(length))
    return jax.lax.scan(lambda s, k: step(s, data, k, config), state, keys)


class Trainer(OneStepTrainer):
    """The MLP for :func:`helijax.training.loop.train`: one selection group, early stopping."""

    name = "mlp"

    def __init__(self, config: MLPConfig, params: mlp.MLPParams, prepared):
        super().__init__(config, params, prepared, patience=config.patience)
        self.data["noise_F"] = jnp.asarray(state_noise_std(prepared.splits["train"], config.state_noise))

    def advance(self, state, run_key, length):
        return scan_steps(state, self.data, run_key, self.config, length)

    def val_score(self, net) -> np.ndarray:
        rms = one_step_rms(mlp.predict_window, self.fixed.replace(net=net), self.val)
        return np.array([float(np.sqrt(np.mean(rms**2)))])


def fit(prepared, config: MLPConfig | None = None, key=None, *, checkpoints=None, progress=False, on_chunk=None):
    """Fit the MLP on ``prepared.splits["train"]`` with early stopping on validation: ``-> (params, FitReport)``."""
    config = (config or MLPConfig()).validate()
    key = jax.random.PRNGKey(0) if key is None else key
    k_init, k_train = jax.random.split(key)
    params = mlp.init_params(prepared, config, k_init)
    state = init_state(params.net, config.optimizer_config())
    result = train(Trainer(config, params, prepared), state, k_train, checkpoints=checkpoints, progress=progress,
                   on_chunk=on_chunk)
    report = FitReport(config, np.asarray(result.best_score).tolist(), np.asarray(result.best_step).tolist(),
                       result.history, result.resumed_from)
    return params.replace(net=result.best_params), report
