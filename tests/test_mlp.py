"""The generic MLP (helijax.models.mlp, helijax.training.mlp): the row every helijax model has to beat."""

import json

import jax
import numpy as np
import pytest

from helijax import configs, features, models, runs, training
from helijax.cli import main
from helijax.data import pipeline
from helijax.data.dataset import save_dataset
from helijax.errors import HelijaxError
from helijax.models import mlp
from helijax.training import mlp as training_mlp


@pytest.fixture(scope="module")
def prep(toy_parts):
    return pipeline.prepare(toy_parts, 50.0, 0.1, 0)


def _rms(params, split):
    return models.one_step_rms(mlp.predict_window, params, split)


def test_untrained_mlp_predicts_the_training_mean(prep):
    params = mlp.init_params(prep, configs.tiny_mlp(), jax.random.PRNGKey(0))
    tr = prep.splits["train"]
    win = features.window(tr.xy, tr.index[:30], tr.num_lags)
    f = np.asarray(features.at_index(tr.f, tr.index))
    np.testing.assert_allclose(np.asarray(mlp.predict_window(params, win)), np.broadcast_to(f.mean(0), (30, 6)),
                               rtol=1e-5, atol=1e-5)


def test_fit_learns_stops_early_and_keeps_the_best(prep):
    cfg = configs.tiny_mlp(steps=2000, chunk_steps=100, patience=2, learning_rate=3e-3)
    params, report = training.fit("mlp", prep, cfg, jax.random.PRNGKey(1))
    untrained = mlp.init_params(prep, cfg, jax.random.PRNGKey(1))
    val = prep.splits["val"]
    assert np.all(_rms(params, val) < 0.8 * _rms(untrained, val))
    steps = [h["step"] for h in report.history]
    assert steps[0] == 0 and report.history[-1].get("stopped_early") and steps[-1] < cfg.steps
    best = int(report.best_step[0])
    assert best == steps[-1] - 2 * cfg.chunk_steps  # patience 2: two validations without a new best
    assert report.best_val[0] == pytest.approx(float(np.sqrt(np.mean(_rms(params, val) ** 2))), rel=1e-5)


def test_state_noise_is_a_fraction_of_each_state_channel_std(prep):
    train = prep.splits["train"]
    std = training_mlp.state_noise_std(train, 0.03)
    vw = np.asarray(train.xy)[np.asarray(train.parts.valid_mask())][:, :6]
    np.testing.assert_allclose(std[:6], 0.03 * vw.std(0), rtol=1e-5)
    assert std.shape == (train.xy.shape[-1],) and np.all(std[6:] == 0)  # the sticks and the constant stay exact


def test_state_noise_changes_the_fit_and_zero_is_off(prep):
    cfg = configs.tiny_mlp(steps=100, chunk_steps=100)
    plain, _ = training.fit("mlp", prep, cfg, jax.random.PRNGKey(3))
    again, _ = training.fit("mlp", prep, configs.tiny_mlp(steps=100, chunk_steps=100, state_noise=0.0),
                            jax.random.PRNGKey(3))
    noisy, _ = training.fit("mlp", prep, configs.tiny_mlp(steps=100, chunk_steps=100, state_noise=0.1),
                            jax.random.PRNGKey(3))
    val = prep.splits["val"]
    np.testing.assert_array_equal(_rms(again, val), _rms(plain, val))
    assert np.max(np.abs(_rms(noisy, val) - _rms(plain, val))) > 1e-4
    with pytest.raises(HelijaxError, match="config: state_noise = -0.1: must be a finite number ≥ 0"):
        configs.tiny_mlp(state_noise=-0.1).validate()


def test_round_trip_and_cli(prep, toy_parts, tmp_path):
    params, _ = training.fit("mlp", prep, configs.tiny_mlp(steps=100), jax.random.PRNGKey(2))
    runs.save_run(tmp_path / "m", "mlp", params, prep)
    spec, back, meta = runs.load_run(tmp_path / "m")
    assert spec.name == "mlp" and meta["window_len"] == 6
    np.testing.assert_array_equal(_rms(back, prep.splits["test"]), _rms(params, prep.splits["test"]))
    save_dataset(toy_parts, tmp_path / "data")
    assert main(["fit", "mlp", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "cli"), "--mlp-hidden",
                 "16,8", "--mlp-steps", "200", "--mlp-patience", "1", "--mlp-state-noise", "0.05", "--quiet"]) == 0
    saved = json.loads((tmp_path / "cli" / "model.json").read_text())
    assert saved["config"]["state_noise"] == 0.05
    assert saved["config"]["hidden"] == [16, 8] and saved["description"]["num_layers"] == 3
