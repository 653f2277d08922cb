"""Tests of relu-net's K-step fine-tune (helijax.training.multistep, the relu-net section)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import features
from helijax.configs import MultistepConfig
from helijax.data import pipeline
from helijax.models import linear, relu
from helijax.training import multistep


@pytest.fixture(scope="module")
def setup(toy_parts):
    """Toy at 100 Hz, K = 10, a relu-net (N = 16: Quadratic Lag + exemplar heads with a random, non-zero output
    layer, no training needed) and its fine-tune's fixed parts."""
    prep = pipeline.prepare(toy_parts, rate_hz=100.0, horizon_s=0.1, seed=0)
    split = prep.splits["train"]
    windows = features.flat_window(split.xy, split.index[:: max(1, split.num_examples // 2000)], split.num_lags)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), windows, 16, unit_gain=True)
    heads = dict(heads, w=0.05 * jax.random.normal(jax.random.PRNGKey(1), heads["w"].shape))
    params = {"base": linear.fit(prep, model="quadratic-lag"), "heads": heads}
    norm = multistep.relu_norm(params, prep)
    data = multistep.train_data(split)
    starts = multistep.sample_starts(data, jax.random.PRNGKey(2), 8, prep.num_lags, 20)
    fixed = {"base": params["base"], "norm": norm}
    return prep, params, norm, fixed, data, starts, multistep.scales(split)


def test_unit_heads_round_trip(setup):
    """Trainable heads (inputs (p − m)·s, outputs in σ) fold back to the same raw-p heads."""
    _, params, norm, *_ = setup
    back = multistep.from_unit_heads(multistep.to_unit_heads(params["heads"], norm), norm)
    for k in relu.HEAD_KEYS:
        np.testing.assert_allclose(np.asarray(back[k]), np.asarray(params["heads"][k]), rtol=1e-4, atol=1e-5)


def _batch(setup, num_steps):
    prep, _, _, _, data, starts, _ = setup
    return multistep.cut_batch(data, starts, prep.num_lags, num_steps)


def test_k1_loss_equals_one_step_loss(setup):
    """K_r = 1: relu-net's K-step loss is Eq. 2's σ-scaled one-step loss on the logged windows (any λ)."""
    prep, params, norm, fixed, data, starts, x_std = setup
    tp = multistep.to_unit_heads(params["heads"], norm)
    win = features.window(data["xy"], starts, prep.num_lags)
    f = features.at_index(data["f"], starts)
    one = multistep.one_step_loss(relu.predict_window, params, win, f, norm["f_std"])
    assert float(one) > 1e-3  # a real, non-trivial loss
    for lam in (0.0, 3.0):
        k1 = multistep.relu_rollout_loss(tp, fixed, _batch(setup, 1), 0.01, x_std, lam)
        np.testing.assert_allclose(float(k1), float(one), rtol=1e-5)


def test_gradient_matches_autodiff_of_the_plain_model(setup):
    """The hand-routed gradient (W's as one matmul after the scan, ε trick) equals jax.grad of relu-net's own
    predict_window rolled out by the relu-deep rollout loss, in fp32."""
    prep, params, norm, fixed, data, starts, x_std = setup
    batch = _batch(setup, 12)
    tp = multistep.to_unit_heads(params["heads"], norm)
    loss, g = multistep.relu_loss_grads(tp, fixed, batch, 0.01, x_std, 0.5)

    def plain(tp):
        full = dict(params, heads=multistep.from_unit_heads(tp, norm))
        return multistep.rollout_loss(relu.predict_window, full, *batch, 0.01, norm["f_std"], x_std, 0.5)

    want_loss, want = jax.value_and_grad(plain)(tp)
    np.testing.assert_allclose(float(loss), float(want_loss), rtol=1e-5)
    for k in tp:
        scale = float(jnp.max(jnp.abs(want[k])))
        assert scale > 0, k
        np.testing.assert_allclose(np.asarray(g[k]), np.asarray(want[k]), atol=2e-4 * scale, err_msg=k)


def _validation(setup, cfg):
    prep, params, norm, fixed, *_ = setup
    return multistep.ReluValidation(prep.splits["val"], fixed, cfg, multistep.to_unit_heads(params["heads"], norm))


CFG = MultistepConfig(curriculum=(3, 6), steps=40, batch_size=8, learning_rate=1e-3, chunk_steps=20,
                      val_horizons_s=(0.2, 0.5))


def test_fine_tune_never_saves_worse_than_its_start_on_validation_rollouts(setup):
    """A learning rate that wrecks the heads: every stage's candidates score worse than the start, so the saved
    model is the one-step start itself (its validation rollout score is 1, the start's)."""
    prep, params, norm, *_ = setup
    wreck = dataclasses.replace(CFG, curriculum=(3,), learning_rate=3.0, clip_norm=1e9)
    tuned, report = multistep.fine_tune_relu(params, prep, wreck, jax.random.PRNGKey(4))
    val = _validation(setup, wreck)
    roll, _ = val.parts(multistep.to_unit_heads(tuned["heads"], norm))
    assert roll <= 1.0 + 1e-9, report.history
    trained = [h for h in report.history if "train_loss" in h]
    assert trained or any("diverged" in h for h in report.history)  # it did train (or blew up trying)


def test_validation_score_is_one_at_the_start_and_worse_for_a_perturbed_model(setup):
    """The selection score is normalised by the start (1.0) and rises for heads pushed off their fit."""
    prep, params, norm, *_ = setup
    val = _validation(setup, CFG)
    tp = multistep.to_unit_heads(params["heads"], norm)
    np.testing.assert_allclose(val.score(tp), 1.0, rtol=1e-9)
    bad = dict(tp, b_H=tp["b_H"] + 3.0)  # a 3 σ offset on every component
    roll, one = val.parts(bad)
    assert roll > 1.0 and one > 1.0


def test_fine_tune_runs_the_curriculum_and_keeps_the_base(setup):
    """Two stages (K_r = 3, then 6) train; the base of Eq. 6 is untouched and the model stays finite."""
    prep, params, *_ = setup
    tuned, report = multistep.fine_tune_relu(params, prep, CFG, jax.random.PRNGKey(5))
    stages = sorted({h["rollout_steps"] for h in report.history if "train_loss" in h})
    assert stages == [3, 6]
    np.testing.assert_array_equal(np.asarray(tuned["base"].coef), np.asarray(params["base"].coef))
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in tuned["heads"].values())


def test_registry_entry_and_cli_flags():
    """``relu-net-ms`` is relu-net's model under its own name and config; its fine-tune flags reach the config and
    are refused for relu-net."""
    from helijax import cli, configs, models
    from helijax.commands import fit
    from helijax.errors import HelijaxError

    spec = models.get("relu-net-ms")
    assert spec.predict_window is relu.predict_window and spec.config_class is configs.ReluMultistepRecipe
    args = cli.build_parser().parse_args(["fit", "relu-net-ms", "--data", "d", "--out", "run", "--hidden-units",
                                          "64", "--ms-curriculum", "5,10", "--ms-steps", "30"])
    cfg = fit.config_from_args("relu-net-ms", args)
    assert (cfg.recipe.name, cfg.recipe.hidden_units) == ("fast", 64)
    assert (cfg.multistep.curriculum, cfg.multistep.steps, cfg.multistep.matmul_dtype) == ((5, 10), 30, "float32")
    args = cli.build_parser().parse_args(["fit", "relu-net", "--data", "d", "--out", "run", "--ms-steps", "30"])
    with pytest.raises(HelijaxError, match="--ms-steps does not apply to relu-net"):
        fit.config_from_args("relu-net", args)


def test_joint_fine_tune_trains_the_base_inside_its_blocks(setup):
    """training="joint": the base's coefficients get a gradient and move, only where a component reads its design."""
    prep, params, norm, fixed, *_ = setup
    mixed = linear.fit_mixed(prep, ("quadratic-lag", "linear-lag"))
    params = dict(params, base=dataclasses.replace(mixed, coef=jnp.asarray(mixed.coef, jnp.float32)))
    scale = multistep.base_scale(params["base"], prep, norm["f_std"])
    read = np.asarray(params["base"].coef) != 0
    assert np.all(np.asarray(scale)[~np.any(read, axis=0, keepdims=True) & ~read] == 0)
    joint = dataclasses.replace(CFG, training="joint")
    tuned, report = multistep.fine_tune_relu(params, prep, joint, jax.random.PRNGKey(5))
    moved = np.asarray(tuned["base"].coef) - np.asarray(params["base"].coef)
    if report.history[-1]["kept"] == "fine-tuned":
        assert np.abs(moved).max() > 0
    assert np.all(moved[np.asarray(scale) == 0] == 0)
    tp = dict(multistep.to_unit_heads(params["heads"], norm), dbase_DxH=jnp.zeros(np.shape(scale)))
    fixed = {"base": params["base"], "norm": dict(norm, base_scale=scale)}
    _, g = multistep.relu_loss_grads(tp, fixed, _batch(setup, 4), 0.01, setup[6], 1.0)
    assert float(jnp.abs(g["dbase_DxH"]).max()) > 0 and np.all(np.asarray(g["dbase_DxH"])[np.asarray(scale) == 0] == 0)
