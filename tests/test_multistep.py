"""Tests of the K-step rollout loss and fine-tuning (helijax.training.multistep)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import features
from helijax.configs import MultistepConfig, tiny_deep
from helijax.data import pipeline
from helijax.models import deep, linear
from helijax.training import multistep, relu_deep


@pytest.fixture(scope="module")
def setup(toy_parts):
    """Toy at 100 Hz, K = 10, and a relu-deep model with a random (non-zero) η."""
    prep = pipeline.prepare(toy_parts, rate_hz=100.0, horizon_s=0.1, seed=0)
    base = linear.fit(prep, model="quadratic-lag")
    cfg = tiny_deep(depth=1, width=16)
    params = deep.init_params(prep, cfg, jax.random.PRNGKey(0), base)
    last = params["net"][-1]
    params["net"][-1] = dict(last, W=0.05 * jax.random.normal(jax.random.PRNGKey(1), last["W"].shape))
    split = prep.splits["train"]
    data = multistep.train_data(split)
    starts = multistep.sample_starts(data, jax.random.PRNGKey(2), 16, prep.num_lags, 30)
    return prep, params, data, starts, multistep.scales(split)


def _loss(setup, num_steps, state_weight):
    prep, params, data, starts, x_std = setup
    batch = multistep.cut_batch(data, starts, prep.num_lags, num_steps)
    return multistep.rollout_loss(deep.predict_window, params, *batch, 0.01, params["norm"]["f_std"], x_std,
                                  state_weight)


def test_k1_loss_equals_one_step_loss(setup):
    """K_r = 1: one prediction on the logged window, no predicted state read, so L = Eq. 2's loss (any λ)."""
    prep, params, data, starts, _ = setup
    win = features.window(data["xy"], starts, prep.num_lags)
    f = features.at_index(data["f"], starts)
    one = multistep.one_step_loss(deep.predict_window, params, win, f, params["norm"]["f_std"])
    assert float(one) > 1e-4  # a real, non-trivial loss
    for lam in (0.0, 3.0):
        np.testing.assert_allclose(float(_loss(setup, 1, lam)), float(one), rtol=1e-6)
    np.testing.assert_allclose(float(relu_deep.one_step_loss(params, win, f)), float(one), rtol=1e-6)


def test_k_step_loss_reads_its_own_states(setup):
    """K_r > 1 differs from the mean of one-step losses on logged windows, and λ adds a positive state term."""
    prep, params, data, starts, _ = setup
    n = 30
    p, t0 = starts[:, :1], starts[:, 1:]
    idx = jnp.stack([jnp.broadcast_to(p, (p.shape[0], n)), t0 + jnp.arange(n)], -1).reshape(-1, 2)
    win = features.window(data["xy"], idx, prep.num_lags)
    teacher = multistep.one_step_loss(deep.predict_window, params, win, features.at_index(data["f"], idx),
                                      params["norm"]["f_std"])
    free = _loss(setup, n, 0.0)
    assert abs(float(free) - float(teacher)) > 1e-3 * float(teacher)
    assert float(_loss(setup, n, 1.0)) > float(free)


def test_fine_tune_lowers_the_k_step_loss(setup):
    """A short fine-tune (select_best off) lowers the K-step loss on fixed training starts.

    This is also the gradient test: the loss can only fall if gradients flow
    through the lax.scan of Eq. 1, the shifting windows and the model.

    Scored on train: the toy's held-out K-step loss is dominated by its QL base
    (fitted on 8 smooth parts, it extrapolates badly), which block mode keeps.
    """
    prep, params, _, _, x_std = setup
    cfg = MultistepConfig(rollout_steps=20, steps=120, batch_size=32, learning_rate=1e-3, chunk_steps=60,
                          select_best=False)
    tuned, report = multistep.fine_tune(params, prep, cfg, jax.random.PRNGKey(3))
    on_train = dict(prep.splits, val=prep.splits["train"])
    scorer = multistep.Trainer(cfg, params, dataclasses.replace(prep, splits=on_train))
    before = scorer.val_score(deep.trainable(params, "block"))[0]
    after = scorer.val_score(deep.trainable(tuned, "block"))[0]
    assert [h["step"] for h in report.history if "train_loss" in h] == [60, 120] and np.isfinite(after)
    assert after < 0.9 * before, (before, after)
    np.testing.assert_array_equal(np.asarray(tuned["base"].coef), np.asarray(params["base"].coef))  # block mode
