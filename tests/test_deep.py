"""Tests of ``relu-deep`` (helijax.models.deep, helijax.training.relu_deep)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import evaluation, features, models, runs
from helijax.configs import DeepConfig, tiny_deep
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import deep, linear, relu
from helijax.training import relu_deep


@pytest.fixture(scope="module")
def prep(toy_parts):
    """The toy at 100 Hz with H = 0.1 s (K = 10), plus a term Quadratic Lag cannot express.

    f_z and f_ωz get 2 sin(12 u₁) cos(12 u₂): a product of periodic functions of two
    sticks, outside QL's per-channel piecewise quadratics, so only η can learn it.
    """
    p = pipeline.prepare(toy_parts, rate_hz=100.0, horizon_s=0.1, seed=0)

    def with_extra(split):
        u = split.xy[..., features.X_SIZE : features.X_SIZE + 4]
        extra = 2.0 * jnp.sin(12.0 * u[..., 0]) * jnp.cos(12.0 * u[..., 1])
        return dataclasses.replace(split, f=split.f.at[..., 2].add(extra).at[..., 5].add(extra))

    return dataclasses.replace(p, splits={k: with_extra(s) for k, s in p.splits.items()})


@pytest.fixture(scope="module")
def base(prep):
    return linear.fit(prep, model="quadratic-lag")


@pytest.fixture(scope="module")
def init(prep, base):
    """Standardisation and σ computed once; tests swap in the η they need."""
    return deep.init_params(prep, tiny_deep(), jax.random.PRNGKey(0), base)


def _with(init, cfg, seed=0):
    return dict(init, net=deep.init_net(jax.random.PRNGKey(seed), init["norm"]["mean"].shape[0], cfg))


def _windows(split, n=64):
    return features.window(split.xy, split.index[:n], split.num_lags)


def test_untrained_model_is_quadratic_lag(prep, base, init):
    """The zero output layer makes η = 0: any depth predicts exactly QL (Eq. 5) before training."""
    win = _windows(prep.splits["test"])
    ql = linear.predict_window(base, win)
    for cfg in (tiny_deep(), tiny_deep(heads="six", depth=3)):
        params = _with(init, cfg)
        np.testing.assert_allclose(deep.predict_window(params, win), ql, rtol=1e-5, atol=1e-5)


def test_zero_hidden_layers_is_quadratic_lag_plus_linear_head(prep, base, init):
    """depth = 0: f = QL(p) + σ ⊙ (((p − m) ⊙ s) A + c), checked against the explicit formula."""
    params = _with(init, tiny_deep(depth=0))
    assert len(params["net"]) == 1
    D = params["norm"]["mean"].shape[0]
    assert D == (prep.num_lags + 1) * features.row_size(4)
    A = jax.random.normal(jax.random.PRNGKey(1), (1, D, 6))
    c = jax.random.normal(jax.random.PRNGKey(2), (1, 6))
    params["net"] = [{"W": A, "b": c}]
    win = _windows(prep.splits["test"])
    z = (win.reshape(win.shape[0], -1) - params["norm"]["mean"]) * params["norm"]["inv_std"]
    want = linear.predict_window(base, win) + (z @ A[0] + c[0]) * params["norm"]["f_std"]
    np.testing.assert_allclose(deep.predict_window(params, win), want, rtol=1e-4, atol=1e-4)


def test_six_heads_are_independent(prep, init):
    """With six vmapped heads, changing head j's weights moves only component j of f."""
    params = _with(init, tiny_deep(heads="six", depth=2, width=8))
    keys = jax.random.split(jax.random.PRNGKey(3), len(params["net"]))
    params["net"] = [{"W": jax.random.normal(k, l["W"].shape) * 0.3, "b": l["b"]}
                     for k, l in zip(keys, params["net"], strict=True)]
    assert params["net"][0]["W"].shape[0] == 6 and params["net"][-1]["W"].shape[-1] == 1
    win = _windows(prep.splits["test"])
    f0 = deep.predict_window(params, win)
    bumped = dict(params, net=[dict(l, W=l["W"].at[4].add(0.5)) for l in params["net"]])
    delta = np.abs(np.asarray(deep.predict_window(bumped, win) - f0)).max(axis=0)
    assert delta[4] > 1e-3 and np.all(np.delete(delta, 4) == 0.0)


def test_block_training_moves_only_eta(init):
    """Block-coordinate (the paper's recipe): the optimiser sees η only; joint adds QL's coefficients."""
    assert set(deep.trainable(init, "block")) == {"net"}
    joint = deep.trainable(init, "joint")
    assert set(joint) == {"net", "coef"} and joint["coef"] is init["base"].coef
    moved = deep.merge(init, dict(joint, coef=joint["coef"] + 1.0))
    np.testing.assert_allclose(moved["base"].coef, init["base"].coef + 1.0)


@pytest.mark.parametrize("heads,training", [("six", "block"), ("six", "joint")])
def test_fit_learns_what_quadratic_lag_cannot(prep, base, init, heads, training):
    """A short Adam run fits the non-QL term; block keeps P, Q frozen, joint moves them.

    Scored on the training split: the toy's 8 training parts are too few smooth
    sinusoids for QL's 283 columns to generalise (its own test RMS is 10x its
    train RMS), so held-out numbers here would measure the base, not η.
    """
    cfg = tiny_deep(heads=heads, training=training, steps=400, width=64, learning_rate=3e-3,
                               select_best=False)
    params, report = relu_deep.fit(prep, cfg, jax.random.PRNGKey(0), base=base)
    log = [h for h in report.history if "train_loss" in h]
    train = prep.splits["train"]
    ql_rms = evaluation.one_step_rms(deep.predict_window, base_only := _with(init, cfg), train)
    np.testing.assert_allclose(base_only["base"].coef, np.asarray(base.coef, np.float32))
    rms = evaluation.one_step_rms(deep.predict_window, params, train)
    assert np.all(np.isfinite(rms)) and len(log) == 4
    assert rms[2] < 0.5 * ql_rms[2] and rms[5] < 0.5 * ql_rms[5], (rms, ql_rms)
    assert log[-1]["train_loss"] < 0.5 * log[0]["train_loss"]
    moved = float(jnp.max(jnp.abs(params["base"].coef - jnp.asarray(base.coef, jnp.float32))))
    assert (moved == 0.0) if training == "block" else (moved > 1e-6)


def test_registry_save_load_round_trip(prep, init, tmp_path):
    spec = models.get("relu-deep")
    assert "relu-deep" in models.MODEL_NAMES and spec.predict_window is deep.predict_window
    params = _with(init, tiny_deep(depth=1, width=8))
    params["net"][-1]["W"] = params["net"][-1]["W"] + 0.1
    runs.save_run(tmp_path / "m", "relu-deep", params, prep)
    spec, again, _ = runs.load_run(tmp_path / "m")
    win = _windows(prep.splits["test"])
    np.testing.assert_array_equal(spec.predict_window(again, win), deep.predict_window(params, win))
    assert models.predict_split(spec.predict_window, again, prep.splits["test"]).shape == (
        prep.splits["test"].num_examples, 6)


def test_the_base_is_the_configured_closed_form_fit(prep, base, tmp_path):
    """Default: the paper's Quadratic Lag; ``base="auto"``: relu-net's free-run base, which the untrained model is."""
    default = deep.init_params(prep, tiny_deep(), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(default["base"].coef, jnp.asarray(base.coef, jnp.float32))
    params = deep.init_params(prep, tiny_deep(base="auto"), jax.random.PRNGKey(0))
    chosen = relu.base_fit(prep, base="auto")
    assert params["base"].model == chosen.model and params["base"].model != base.model
    win = _windows(prep.splits["test"])
    np.testing.assert_allclose(deep.predict_window(params, win), linear.predict_window(chosen, win), rtol=1e-5,
                               atol=1e-5)
    runs.save_run(tmp_path / "auto", "relu-deep", params, prep)
    spec, again, _ = runs.load_run(tmp_path / "auto")
    np.testing.assert_array_equal(spec.predict_window(again, win), deep.predict_window(params, win))


def test_config_validation():
    with pytest.raises(HelijaxError, match='config: base = "linear-accel": must be one of quadratic-lag, auto'):
        DeepConfig(base="linear-accel").validate()
    with pytest.raises(HelijaxError, match='config: heads = "seven": must be one of shared, six$'):
        DeepConfig(heads="seven").validate()
