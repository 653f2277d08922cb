"""Closed-form baselines (Eq. 3–5, Section V-E): design layout, planted recovery, lag alignment, ordering."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import configs, features, models, training
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import linear, relu
from helijax.sweeps import keep_training_parts

K = 4  # lags in the synthetic tests (window of 5 samples)


def _prepared(xy_PTF, f_PT6, num_lags=K, rate_hz=50.0):
    """A Prepared whose train split is exactly these arrays (every part full length)."""
    P, T, _ = xy_PTF.shape
    split = pipeline.Split(
        xy=jnp.asarray(xy_PTF, jnp.float32), f=jnp.asarray(f_PT6, jnp.float32),
        index=features.example_index(np.full(P, T), num_lags), num_lags=num_lags, parts=None,
    )
    return pipeline.Prepared(splits={"train": split}, rate_hz=rate_hz, horizon_s=num_lags / rate_hz,
                             num_lags=num_lags, maneuver_names=("m",), dropped_parts=0)


def _random_xy(seed, P=6, T=200):
    """Independent random per-sample features (full-rank designs), constant 1 at index 6."""
    xy = np.random.default_rng(seed).normal(size=(P, T, features.row_size(4))).astype(np.float32)
    xy[..., linear.ONE] = 1.0
    return xy


def _windows(xy, num_lags=K):
    index = features.example_index(np.full(xy.shape[0], xy.shape[1]), num_lags)
    return index, features.window(jnp.asarray(xy), index, num_lags)


# ---------------------------------------------------------------- β and design layout


def test_beta_hand_computed():
    got = np.asarray(features.beta(jnp.array([[-2.0, 0.0, 3.0]])))
    np.testing.assert_array_equal(got, [[-2.0, 0.0, 3.0, 0.0, 0.0, 9.0, 4.0, 0.0, 0.0]])


def _coded_window():
    """One window whose entry (row r, feature c) is 100 r + c, so every column names its source."""
    r = np.arange(K + 1)[:, None] * 100.0
    c = np.arange(features.row_size(4))[None, :]
    return jnp.asarray((r + c)[None], jnp.float32)


@pytest.mark.parametrize("model", linear.DESIGNS)
def test_design_width_matches_blocks(model):
    width = sum(w for _, w in linear.blocks(model, K))
    assert linear.DESIGNS[model](_coded_window()).shape == (1, width)


def test_lag_blocks_read_the_past_newest_first():
    d = np.asarray(linear.design_linear_lag_states(_coded_window()))[0]
    assert list(d[:7]) == [400 + c for c in range(7)]  # x_t is the last row (t = row K)
    for i in range(K + 1):  # Q_i multiplies y_{t-i}: row K - i
        assert list(d[7 + 8 * i : 15 + 8 * i]) == [100 * (K - i) + c for c in range(7, 15)]
    start = 7 + 8 * (K + 1)
    for j in range(1, K + 1):  # R_j multiplies [v ω]_{t-j}
        assert list(d[start + 6 * (j - 1) : start + 6 * j]) == [100 * (K - j) + c for c in range(6)]


def test_quadratic_design_keeps_one_constant():
    win = _coded_window().at[0, -1, 0].set(-3.0)  # v_x at t negative
    d = np.asarray(linear.design_quadratic_lag(win))[0]
    assert d[0] == 406.0  # the constant column is x's own entry, once (β(1) would repeat it)
    np.testing.assert_array_equal(d[1:7], [-3.0, 401, 402, 403, 404, 405])  # z block of β([v ω])
    np.testing.assert_array_equal(d[7:13], [0.0, 401**2, 402**2, 403**2, 404**2, 405**2])  # max(0,z)²
    np.testing.assert_array_equal(d[13:19], [9.0, 0, 0, 0, 0, 0])  # min(0,z)²
    np.testing.assert_array_equal(d[19:27], [400 + c for c in range(7, 15)])  # β(y_t) z block
    assert (np.asarray(d) == 406.0).sum() == 1


# ---------------------------------------------------------------- solver


def test_solver_float64_recovers_badly_scaled_columns():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(3000, 40)) * np.logspace(-3, 3, 40)  # column norms span 1e6
    C = rng.normal(size=(40, 6))
    Y = X @ C
    got, info = linear.solve_normal_equations(X.T @ X, X.T @ Y, X.shape[0])
    # Raw XᵀX has cond ≈ 1e12 (past max_cond): only the column scaling keeps it on the Cholesky path.
    assert info["solver"] == "cholesky" and info["cond"] < 10
    np.testing.assert_allclose(got, C, rtol=1e-7, atol=0)


def test_solver_falls_back_to_min_norm_lstsq_on_duplicate_columns():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(500, 5))
    X = np.concatenate([X, X[:, :1]], axis=1)  # column 5 duplicates column 0
    Y = X[:, :1] * 2.0 + X[:, 1:2]
    C, info = linear.solve_normal_equations(X.T @ X, X.T @ Y, 500)
    assert info["solver"] == "lstsq" and info["rank"] == 5
    np.testing.assert_allclose(C[[0, 5], 0], [1.0, 1.0], rtol=1e-8)  # the minimum-norm split of 2.0
    np.testing.assert_allclose(X @ C, Y, atol=1e-9)


def test_ridge_shrinks_scaled_coefficients():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(400, 8))
    Y = X @ rng.normal(size=(8, 6)) + 0.1 * rng.normal(size=(400, 6))
    G, B = X.T @ X, X.T @ Y
    c0, _ = linear.solve_normal_equations(G, B, 400)
    c1, _ = linear.solve_normal_equations(G, B, 400, ridge=0.5)
    assert np.linalg.norm(c1) < 0.8 * np.linalg.norm(c0)


# ---------------------------------------------------------------- planted coefficients


@pytest.mark.parametrize("model", linear.DESIGNS)
def test_planted_coefficients_recovered(model):
    xy = _random_xy(seed=3)
    index, win = _windows(xy)
    width = sum(w for _, w in linear.blocks(model, K))
    C = np.random.default_rng(4).normal(size=(width, 6))
    f = np.zeros(xy.shape[:2] + (6,))
    f[index[:, 0], index[:, 1]] = np.asarray(linear.DESIGNS[model](win), np.float64) @ C
    params = training.fit(model, _prepared(xy, f))[0]
    assert params.info_dict()["solver"] == "cholesky"
    rel = np.max(np.abs(params.coef - C)) / np.max(np.abs(C))
    assert rel < 1e-5, f"{model}: max relative coefficient error {rel:.2e}"


def _lagged_targets(xy):
    """f_x = 2 u₂(t−3) − 1.5 u̇₁(t−1) + 0.7 max(0, u₁(t−2))², built from raw arrays (not from a design)."""
    f = np.zeros(xy.shape[:2] + (6,))
    t = np.arange(K, xy.shape[1])
    f[:, t, 0] = 2.0 * xy[:, t - 3, 8] - 1.5 * xy[:, t - 1, 11] + 0.7 * np.maximum(xy[:, t - 2, 7], 0.0) ** 2
    return f


def test_lag_alignment_quadratic_lag():
    xy = _random_xy(seed=5)
    params = training.fit("quadratic-lag", _prepared(xy, _lagged_targets(xy)))[0]
    q = linear.coefficient_blocks(params)
    want = {("Q_3", 1): 2.0, ("Q_1", 4): -1.5, ("Q_2", 8): 0.7}  # β(y) = [z (8), z₊² (8), z₋² (8)]
    for (name, col), value in want.items():
        mirror = f"Q_{K - int(name[2:])}"
        assert q[name][0, col] == pytest.approx(value, rel=1e-5), f"{name}[{col}] (reversed lags put it at {mirror})"
    rest = np.concatenate([np.delete(q[n][0], [c for (m, c) in want if m == n]) for n in q])
    assert np.max(np.abs(rest)) < 1e-5


def test_lag_alignment_linear_lag_predicts_through_windows():
    xy = _random_xy(seed=6)
    f = np.zeros(xy.shape[:2] + (6,))
    f[:, K:, 2] = 3.0 * xy[:, : -K, 7]  # fv_z = 3 u₁(t − K): only the oldest row knows it
    prep = _prepared(xy, f)
    params = training.fit("linear-lag", prep)[0]
    assert linear.coefficient_blocks(params)[f"Q_{K}"][2, 0] == pytest.approx(3.0, rel=1e-5)
    assert abs(linear.coefficient_blocks(params)["Q_0"][2, 0]) < 1e-5
    pred = models.predict_split(linear.predict_window, params, prep.splits["train"])
    target = np.asarray(features.at_index(prep.splits["train"].f, prep.splits["train"].index))
    np.testing.assert_allclose(pred, target, atol=1e-4)


def test_consistent_control_rates_make_lag_design_rank_deficient():
    """With u̇ the backward difference of u, u̇_{t−i} (i < K) is redundant: min-norm lstsq, exact predictions."""
    rng = np.random.default_rng(7)
    P, T, dt = 6, 200, 0.02
    v, w, u = (jnp.asarray(rng.normal(size=(P, T, n)), jnp.float32) for n in (3, 3, 4))
    xy = np.asarray(features.sample_features(v, w, u, dt))
    f = np.zeros((P, T, 6))
    t = np.arange(K, T)
    f[:, t, 1] = 0.5 * xy[:, t - 2, 7] + 0.05 * xy[:, t, 11]  # lagged u and a control rate
    prep = _prepared(xy, f)
    params = training.fit("linear-lag", prep)[0]
    info = params.info_dict()
    assert info["solver"] == "lstsq"
    assert info["rank"] == info["columns"] - 4 * K
    assert max(info["train_rms"]) < 1e-4


# ---------------------------------------------------------------- predict_window contract


@pytest.fixture(scope="module")
def fitted_lag():
    xy = _random_xy(seed=8)
    prep = _prepared(xy, _lagged_targets(xy))
    return prep, training.fit("quadratic-lag", prep)[0]


def test_predict_window_jit_matches_eager_and_uses_trailing_rows(fitted_lag):
    prep, params = fitted_lag
    split = prep.splits["train"]
    win = features.window(split.xy, split.index[:16], K)
    eager = linear.predict_window(params, win)
    np.testing.assert_allclose(jax.jit(linear.predict_window)(params, win), eager, rtol=1e-6)
    longer = jnp.concatenate([jnp.zeros_like(win[:, :3]), win], axis=1)  # older rows it must ignore
    np.testing.assert_allclose(linear.predict_window(params, longer), eager, rtol=1e-6)
    with pytest.raises(ValueError, match="needs windows of 5"):
        linear.predict_window(params, win[:, 1:])


def test_train_rms_from_sums_matches_predictions(fitted_lag):
    prep, params = fitted_lag
    split = prep.splits["train"]
    pred = models.predict_split(linear.predict_window, params, split)
    target = np.asarray(features.at_index(split.f, split.index))
    rms = np.sqrt(np.mean((pred - target) ** 2, axis=0))
    np.testing.assert_allclose(params.info_dict()["train_rms"], rms, atol=2e-5)


def test_arrays_round_trip(fitted_lag):
    _, params = fitted_lag
    arrays, description = linear.to_arrays(params)
    back = linear.from_arrays(arrays, description)
    np.testing.assert_array_equal(back.coef, params.coef)
    meta = lambda p: (p.model, p.num_lags, p.rate_hz, p.info, p.num_controls)  # noqa: E731
    assert meta(back) == meta(params)
    with pytest.raises(HelijaxError, match="does the horizon match"):
        linear.from_arrays({"coef": params.coef[:-1]}, description)
    with pytest.raises(HelijaxError, match="lack arrays"):
        linear.from_arrays({}, description)


def test_lag_horizon_override_and_errors():
    xy = _random_xy(seed=9)
    prep = _prepared(xy, _lagged_targets(xy))
    params = training.fit("linear-lag", prep, configs.LinearConfig(horizon_s=0.04))[0]  # 2 lags at 50 Hz
    assert params.num_lags == 2 and params.coef.shape == (7 + 8 * 3, 6)
    with pytest.raises(HelijaxError, match="exceeds"):
        training.fit("linear-lag", prep, configs.LinearConfig(horizon_s=1.0))
    with pytest.raises(HelijaxError, match="unknown model 'nope'"):
        models.get("nope")


# ---------------------------------------------------------------- ordering on a vehicle with lag and drag


@pytest.fixture(scope="module")
def ordering_parts():
    """Data for the Eq. 3 ≥ Eq. 4 ≥ Eq. 5 ordering; point this at the simulator (``simulate(PRESETS[...], 0)``).

    The toy (hidden control lag, asymmetric quadratic drag) with 40 parts of 6 s.
    Its Linear Lag vs Linear Accel margin on fv_z is small (≈ 6 % here, 2–6 %
    typical) and at this size flips for some split seeds, since u − τ u̇ already
    approximates the lagged control; Quadratic Lag wins by ~100×. Seeds are
    fixed, so this is deterministic. On the simulator (issue 3): the tiny preset
    (38 parts) reverses the order (Linear Accel best; too few training parts,
    test maneuvers unseen in training); 8 parts per maneuver (152) gives it.
    """
    from helijax.data.toy import make_toy_parts

    return make_toy_parts(seed=1, num_parts=40, part_s=6.0, rate_hz=100.0)


def _assert_ordering(parts):
    """Linear Accel ≥ Linear Lag ≥ Quadratic Lag in test RMS of fv_z (Fig. 5, bottom); says by how much."""
    prep = pipeline.prepare(parts, rate_hz=50.0, horizon_s=0.5, seed=0)
    test = prep.splits["test"]
    target = np.asarray(features.at_index(test.f, test.index))[:, 2]
    rms = {}
    for name in ("linear-accel", "linear-lag", "quadratic-lag"):
        spec = models.get(name)
        pred = models.predict_split(spec.predict_window, training.fit(name, prep)[0], test)[:, 2]
        rms[name] = float(np.sqrt(np.mean((pred - target) ** 2)))
    accel, lag, quad = rms["linear-accel"], rms["linear-lag"], rms["quadratic-lag"]
    assert accel >= lag, f"Linear Lag worse than Linear Accel on fv_z by {lag - accel:.4g} m/s² ({rms})"
    assert lag >= quad, f"Quadratic Lag worse than Linear Lag on fv_z by {quad - lag:.4g} m/s² ({rms})"


def test_baseline_ordering_in_test_rms_fv_z(ordering_parts):
    _assert_ordering(ordering_parts)


def test_spec_metadata_is_static_for_jit(fitted_lag):
    _, params = fitted_lag
    leaves, treedef = jax.tree_util.tree_flatten(params)
    assert len(leaves) == 1 and leaves[0].shape == params.coef.shape
    rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
    assert dataclasses.replace(rebuilt, coef=None) == dataclasses.replace(params, coef=None)


def test_ridge_is_chosen_per_component_on_validation():
    """Noise-only components want a large ridge, clean ones none; the choice can only lower validation RMS."""
    rng = np.random.default_rng(3)
    splits = {}
    for name, seed in (("train", 11), ("val", 12)):
        xy = _random_xy(seed=seed, P=3, T=120)
        noise = rng.normal(size=xy.shape[:2] + (6,)).astype(np.float32) * np.float32([0, 0, 0, 0, 0, 50.0])
        splits[name] = _prepared(xy, _lagged_targets(xy) + noise).splits["train"]
    prep = dataclasses.replace(_prepared(xy, _lagged_targets(xy)), splits=splits)
    chosen, _ = training.fit("quadratic-lag", prep)
    plain, _ = training.fit("quadratic-lag", prep, configs.LinearConfig(ridge=0.0))
    ridge = chosen.info_dict()["ridge"]
    assert ridge[0] == 0.0 and ridge[5] > 0.0, ridge
    by_ridge = np.asarray(chosen.info_dict()["val_rms_by_ridge"])
    assert by_ridge.shape == (len(configs.LinearConfig().ridge_grid), 6)
    val = prep.splits["val"]
    target = np.asarray(features.at_index(val.f, val.index))
    rms = lambda p: np.sqrt(np.mean((models.predict_split(linear.predict_window, p, val) - target) ** 2, 0))  # noqa
    assert np.all(rms(chosen) <= rms(plain) * (1 + 1e-5))
    assert rms(chosen)[5] < 0.99 * rms(plain)[5]
    np.testing.assert_array_equal(chosen.coef[:, 0], plain.coef[:, 0])  # ridge 0 chosen: exactly the plain fit


def test_mixed_base_takes_each_component_from_its_best_candidate(toy_parts):
    prep = pipeline.prepare(toy_parts, 50.0, 0.1, 0)
    candidates = configs.BASE_CANDIDATES
    mixed = linear.fit_mixed(prep, candidates)
    val, test = prep.splits["val"], prep.splits["test"]
    singles = {m: training.fit(m, prep)[0] for m in candidates}
    target = np.asarray(features.at_index(val.f, val.index))
    rms = {m: np.sqrt(np.mean((models.predict_split(linear.predict_window, p, val) - target) ** 2, 0))
           for m, p in singles.items()}
    best = [candidates[i] for i in np.argmin(np.stack([rms[m] for m in candidates]), 0)]
    if mixed.model.startswith(linear.MIXED):
        assert list(mixed.info_dict()["components"]) == best
    else:
        assert set(best) == {mixed.model}
    pred = models.predict_split(linear.predict_window, mixed, test)
    for f, m in enumerate(best):
        np.testing.assert_allclose(pred[:, f], models.predict_split(linear.predict_window, singles[m], test)[:, f],
                                   rtol=1e-4, atol=1e-4)
    back = linear.from_arrays(*linear.to_arrays(mixed))
    np.testing.assert_array_equal(back.coef, mixed.coef)
    assert back.model == mixed.model


def test_each_closed_form_fit_runs_once_per_data_set(toy_parts, monkeypatch):
    """The base of relu-net and relu-deep and the baseline rows share one fit per (data, model, config)."""
    prep = pipeline.prepare(toy_parts, 50.0, 0.1, 0)
    fitted = []  # the model of every normal-equations build on a training split
    real = linear.normal_equations
    monkeypatch.setattr(linear, "normal_equations", lambda model, K, split, *a: (
        fitted.append(model) if split is prep.splits["train"] else None) or real(model, K, split, *a))
    ql = training.fit("quadratic-lag", prep)[0]
    assert relu.base_fit(prep).coef.shape == ql.coef.shape  # relu-net's paper base: the baseline row's fit
    relu.base_fit(prep, base="auto-one-step")
    relu.base_fit(prep, base="auto")  # its options, plain and noisy, reuse the same sums
    assert linear.fit(prep, model="quadratic-lag") is ql
    assert fitted == ["quadratic-lag", "linear-lag", "linear-lag-states"]
    ridged = linear.fit(prep, dataclasses.replace(configs.LinearConfig(), ridge=1.0), model="quadratic-lag")
    assert ridged is not ql and not np.allclose(ridged.coef, ql.coef)  # another config is another solve,
    assert len(fitted) == 3  # of the same normal equations
    half = keep_training_parts(prep, 0.5, 0)
    assert half.fits == {} and linear.fit(half, model="quadratic-lag") is not ql  # other data: fitted anew
