"""Free-run scores for any vehicle (the envelope from the data) and relu-net's base chosen for the free run."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from helijax import configs, evaluation, features, models, rollout, training
from helijax.cli import main
from helijax.data import pipeline
from helijax.data.dataset import save_dataset
from helijax.data.toy import make_toy_parts
from helijax.models import base_choice, linear, relu


@pytest.fixture(scope="module")
def prep(toy_parts):
    return pipeline.prepare(toy_parts, 50.0, 0.2, 0)


@pytest.fixture(scope="module")
def fast_parts():
    """A toy vehicle cruising at 65–81 m/s: faster than the old fixed envelope's 60 m/s everywhere."""
    return make_toy_parts(seed=3, num_parts=12, part_s=4.0, rate_hz=100.0, cruise_m_s=80.0)


def _train_maxima(split):
    vw = np.asarray(split.xy)[np.asarray(split.parts.valid_mask())][:, :6]
    return np.linalg.norm(vw[:, :3], axis=1).max(), np.linalg.norm(vw[:, 3:], axis=1).max()


def test_data_envelope_is_a_multiple_of_the_training_maxima_with_a_margin(prep):
    top_v, top_w = _train_maxima(prep.splits["train"])
    env = rollout.data_envelope(prep.splits["train"])
    assert env.max_speed == pytest.approx(max(2 * top_v, top_v + 5.0), rel=1e-4)
    assert env.max_rate == pytest.approx(max(2 * top_w, top_w + 2.0), rel=1e-4)
    wide = rollout.data_envelope(prep.splits["train"], multiple=10.0, margin=(0.0, 0.0))
    assert wide.max_speed == pytest.approx(10 * top_v, rel=1e-4)
    assert wide.max_rate == pytest.approx(10 * top_w, rel=1e-4)
    fixed = configs.Envelope(1.0, 2.0)
    assert rollout.with_envelope(configs.RolloutConfig(envelope=fixed), prep.splits["train"]).envelope == fixed


def test_an_unresolved_envelope_is_a_named_error(prep):
    with pytest.raises(Exception, match="resolve the config with helijax.rollout.with_envelope"):
        rollout.rollout_parts(linear.predict_window, training.fit("linear-accel", prep)[0], prep.splits["test"],
                              configs.RolloutConfig(horizon_s=1.0))
    with pytest.raises(Exception, match=r"config: envelope_multiple = 0.5: must be a number in \[1, inf\)"):
        rollout.with_envelope(configs.RolloutConfig(envelope_multiple=0.5), prep.splits["train"])


def test_a_vehicle_faster_than_60_m_s_gets_free_run_scores(fast_parts, tmp_path, capsys):
    data = tmp_path / "fast"
    save_dataset(fast_parts, data)
    run = tmp_path / "ll"
    assert main(["fit", "linear-lag", "--data", str(data), "--out", str(run), "--horizon", "0.2", "--quiet"]) == 0
    meta = json.loads((run / "model.json").read_text())
    env = meta["prepare"]["rollout_envelope"]
    assert env["max_speed"] > 120.0 and env["max_rate"] > 4.0  # 2 × the training split's 65–81 m/s, ~2.8 rad/s
    out = tmp_path / "eval"
    assert main(["evaluate", str(run), "--data", str(data), "--out", str(out), "--rollout-seconds", "1"]) == 0
    roll = json.loads((out / "metrics.json").read_text())["linear-lag"]["rollout"]
    assert roll["divergence"]["count"] == 0 and roll["horizons"]["1"]["n"] == roll["num_rollouts"] > 0
    assert roll["divergence"]["envelope"] == env
    assert roll["horizons"]["1"]["v"] < 10.0  # scored, and a lag model on its own data is far from blown up
    # the old fixed envelope stops every one of these rollouts at its first step
    prepared = pipeline.prepare(fast_parts, 50.0, 0.2, 0)
    params = training.fit("linear-lag", prepared)[0]
    old = configs.RolloutConfig(horizon_s=1.0, report_horizons_s=(0.5, 1.0), envelope=configs.Envelope(60.0, 20.0))
    ro = rollout.rollout_parts(linear.predict_window, params, prepared.splits["test"], old)
    assert not ro.alive[:, 1].any()


def _noisy_windows(split, key, sigma_6, replicas):
    """Monte Carlo: the split's windows with i.i.d. N(0, σ²) on every v, ω entry, ``replicas`` draws each."""
    win = np.asarray(features.window(split.xy, split.index, split.num_lags))
    out = []
    for k in jax.random.split(key, replicas):
        noisy = win.copy()
        noisy[..., :6] += np.asarray(jax.random.normal(k, win[..., :6].shape)) * sigma_6
        out.append(noisy)
    return out


@pytest.mark.parametrize("model", base_choice.NOISY_DESIGNS)
def test_state_noise_closed_form_is_the_monte_carlo_mean(prep, model):
    """G + n diag(σ²) on the state columns is the expected XᵀX of windows with noisy v, ω (XᵀY unchanged)."""
    train = prep.splits["train"]
    K, C = prep.num_lags, 4
    G, B, _, n = linear.normal_equations(model, K, train)
    sigma = 0.3 * base_choice.state_std(train)
    closed = base_choice.with_state_noise(G, n, model, K, C, sigma)
    draws = _noisy_windows(train, jax.random.PRNGKey(0), sigma, 40)
    X = [np.asarray(linear.DESIGNS[model](w), np.float64) for w in draws]
    mc = np.mean([x.T @ x for x in X], axis=0)
    scale = np.sqrt(np.outer(np.diag(closed), np.diag(closed)))
    assert np.max(np.abs(mc - closed) / scale) < 0.02
    cols, _ = base_choice.state_columns(model, K, C)
    assert np.all(np.diag(closed)[cols] > np.diag(G)[cols] * 1.01)  # the noise is there, and only there:
    others = np.setdiff1d(np.arange(G.shape[0]), cols)
    np.testing.assert_array_equal(closed[np.ix_(others, others)], G[np.ix_(others, others)])
    with pytest.raises(Exception, match="not linear in the state"):
        base_choice.state_columns("quadratic-lag", K, C)


@pytest.fixture(scope="module")
def chosen(prep):
    return base_choice.fit_free_run(prep)


def test_free_run_base_never_scores_worse_than_the_one_step_choice(prep, chosen):
    info = chosen.info_dict()
    assert info["score"] <= 0.0
    mixed = linear.fit_mixed(prep, configs.BASE_CANDIDATES)
    one_step = mixed.info_dict().get("components") or (mixed.model,) * 6
    assert tuple(dict(info["one_step_choice"])["components"]) == tuple(one_step)
    assert set(info["components"]) <= set(configs.BASE_CANDIDATES)
    for design, alpha in zip(info["components"], info["state_noise"], strict=True):
        assert alpha == 0 or (design in base_choice.NOISY_DESIGNS and alpha in configs.BaseChoice().state_noise)
    summary = base_choice.summary(chosen)
    assert set(summary["val_free_run"]) == set(base_choice.ERRORS)
    assert list(summary["val_free_run"]["attitude"]) == ["0.5", "1"]
    back = linear.from_arrays(*linear.to_arrays(chosen))
    np.testing.assert_array_equal(back.coef, chosen.coef)
    assert base_choice.summary(back) == summary
    through_json = linear.from_arrays(linear.to_arrays(chosen)[0], json.loads(json.dumps(linear.describe(chosen))))
    assert base_choice.summary(through_json) == summary  # as model.json stores it


def test_free_run_base_predicts_what_each_chosen_option_predicts(prep, chosen):
    """Each component takes its option's coefficients: the base's prediction there is that option's fit."""
    info = chosen.info_dict()
    opts = base_choice.options(prep, configs.LinearConfig(), configs.BaseChoice())
    test = prep.splits["test"]
    win = features.window(test.xy, test.index, test.num_lags)
    got = np.asarray(linear.predict_window(chosen, win))
    for c, (design, alpha) in enumerate(zip(info["components"], info["state_noise"], strict=True)):
        o = next(o for o in opts if o.design == design and o.noise == alpha)
        want = np.asarray(linear.DESIGNS[design](win), np.float64) @ o.coef[:, c]
        np.testing.assert_allclose(got[:, c], want, rtol=1e-4, atol=1e-4)  # float32 predictions


def test_all_weight_on_one_step_keeps_the_one_step_choice(prep):
    base = base_choice.fit_free_run(prep, choice=configs.BaseChoice(one_step_weight=1.0))
    info = base.info_dict()
    assert info["score"] == 0.0 and all(a == 0 for a in info["state_noise"])
    assert tuple(info["components"]) == tuple(dict(info["one_step_choice"])["components"])


def test_relu_bases_by_name(prep):
    one_step = relu.base_fit(prep, base="auto-one-step")
    np.testing.assert_array_equal(np.asarray(one_step.coef), np.asarray(linear.fit_mixed(prep, configs.BASE_CANDIDATES)
                                                                        .coef, np.float32))
    auto = relu.base_fit(prep, base="auto")
    assert "one_step_choice" in auto.info_dict() and auto.coef.dtype == np.float32
    with pytest.raises(Exception, match='config: base = "free-run": must be one of quadratic-lag, auto, auto-one-step'):
        configs.tiny_recipe(base="free-run").validate()
    with pytest.raises(Exception, match=r"config: base_choice.one_step_weight = 2.0: must be a number in \[0, 1\]"):
        configs.tiny_recipe(base_choice=configs.BaseChoice(one_step_weight=2.0)).validate()


def test_free_run_choice_is_deterministic(toy_parts, chosen):
    again = base_choice.fit_free_run(pipeline.prepare(toy_parts, 50.0, 0.2, 0))  # a fresh Prepared: nothing memoised
    np.testing.assert_array_equal(again.coef, chosen.coef)
    assert again.info == chosen.info


def test_rollout_scores_record_their_envelope(prep):
    params = training.fit("linear-lag", prep)[0]
    cfg = configs.RolloutConfig(horizon_s=1.0, report_horizons_s=(0.5, 1.0))
    block = evaluation.evaluate_model_rollouts(models.get("linear-lag"), params, prep, "test", cfg)
    env = rollout.data_envelope(prep.splits["train"])
    assert block["divergence"]["envelope"] == dataclasses.asdict(env)


@pytest.mark.parametrize("model", ["linear-lag-states", "mixed:quadratic-lag+linear-lag-states"])
def test_head_noise_map_is_the_base_change_under_that_noise(prep, model):
    """base(p + e) = base(p) + map · e for the noisy components; the map is zero for the others."""
    members = linear.mixed_members(model)
    fits = {m: linear.fit(prep, model=m) for m in members}
    if len(members) == 1:
        coef, alpha = fits[model].coef, (0.1,) * 6
    else:  # f_v from Quadratic Lag (no noise), f_ω from the noisy-capable design
        ql, lls = (fits[m].coef for m in members)
        coef = np.concatenate([np.concatenate([ql[:, :3], np.zeros((ql.shape[0], 3))], 1),
                               np.concatenate([np.zeros((lls.shape[0], 3)), lls[:, 3:]], 1)])
        alpha = (0.0, 0.0, 0.0, 0.1, 0.05, 0.1)
    base = dataclasses.replace(fits[members[-1]], coef=coef, model=model, info=(("state_noise", alpha),))
    test = prep.splits["test"]
    sigma, emap = base_choice.head_noise(base, prep.splits["train"])
    win = np.asarray(features.window(test.xy, test.index, test.num_lags))
    e = np.zeros_like(win)
    e[..., :6] = np.asarray(jax.random.normal(jax.random.PRNGKey(1), win[..., :6].shape))
    got = np.asarray(linear.predict_window(base, win + e) - linear.predict_window(base, win))
    want = e.reshape(e.shape[0], -1) @ emap.T.astype(np.float64)
    noisy = np.asarray(alpha) > 0  # a head whose α is 0 trains on clean windows: its map is zero
    np.testing.assert_allclose(got[:, noisy], want[:, noisy], rtol=1e-3, atol=1e-3)
    assert np.all(emap[~noisy] == 0)
    flat = sigma.reshape(6, *win.shape[1:])
    std = base_choice.state_std(prep.splits["train"])
    np.testing.assert_allclose(flat[3, :, :6], np.broadcast_to(0.1 * std, flat[3, :, :6].shape), rtol=1e-6)
    assert np.all(flat[..., 6:] == 0)  # controls are never noised
    assert base_choice.head_noise(dataclasses.replace(base, info=()), test) is None


def test_parts_too_short_for_a_free_run_fall_back_to_the_one_step_rule(toy_parts):
    """1.5 s parts cannot hold H = 0.2 s and a 1 s validation rollout at the choice's stride: the one-step rule,
    and the base says why."""
    short = make_toy_parts(seed=0, num_parts=12, part_s=1.1, rate_hz=100.0)
    prep = pipeline.prepare(short, 50.0, 0.2, 0)
    base = base_choice.fit_free_run(prep)
    info = base.info_dict()
    assert info["rule"].startswith("one step only (no validation part is long enough for a 1 s rollout")
    np.testing.assert_array_equal(base.coef, linear.fit_mixed(prep, configs.BASE_CANDIDATES).coef)
    assert base_choice.summary(base) == {}
