"""Training the six heads: the golden step, a real tiny run, checkpoint/resume identity, the NaN guard."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import features, training
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import relu

RECIPE = training.Recipe.tiny()  # one recipe for the runs below, so the jitted chunk compiles once


def with_teacher(prepared, key, units=24):
    """Add a fixed random ReLU function of the window to every split's f (Quadratic Lag cannot fit it)."""
    tr = prepared.splits["train"]
    mean, inv_std = training.window_moments(tr)
    k1, k2, k3 = jax.random.split(key, 3)
    D = mean.shape[0]
    dirs = np.asarray(jax.random.normal(k1, (D, units))) * 3 / np.sqrt(D)
    off = np.asarray(jax.random.normal(k2, (units,)))
    amp = np.asarray(jax.random.normal(k3, (units, 6))) / np.sqrt(units)
    f_std = np.asarray(features.at_index(tr.f, tr.index)).std(0)
    splits = {}
    for name, s in prepared.splits.items():
        z = (np.asarray(features.flat_window(s.xy, s.index, s.num_lags)) - mean) * inv_std
        f = np.array(s.f)
        f[s.index[:, 0], s.index[:, 1]] += np.maximum(z @ dirs - off, 0) @ amp * f_std
        splits[name] = dataclasses.replace(s, f=jnp.asarray(f))
    return dataclasses.replace(prepared, splits=splits)


@pytest.fixture(scope="module")
def prepared(toy_parts):
    return with_teacher(pipeline.prepare(toy_parts, 50.0, 0.1, 0), jax.random.PRNGKey(1))


def _rms(params, split):
    f = np.asarray(features.at_index(split.f, split.index))
    return np.sqrt(np.mean((np.asarray(relu.predict(params, split)) - f) ** 2, axis=0))


def test_golden_one_step():
    """One step on hand-made data. May change only if the step's maths, the batch draw (fold_in/randint),
    exemplar init, optax's Adam or Recipe.tiny's defaults change — then re-derive and say why in the commit."""
    t = np.arange(2 * 12 * 15, dtype=np.float32).reshape(2, 12, 15)
    xy = jnp.asarray(np.sin(0.37 * t) + 0.1 * np.cos(1.3 * t))
    index = jnp.asarray([(p, t) for p in range(2) for t in range(2, 12)], jnp.int32)
    residual = jnp.asarray(np.cos(0.5 * np.arange(20 * 6, dtype=np.float32)).reshape(20, 6))
    D = 3 * 15
    data = training.TrainData(xy=xy, index=index, residual=residual, mean_D=jnp.zeros(D), inv_std_D=jnp.ones(D),
                              target_std_H=jnp.ones(6), num_lags=2)
    recipe = dataclasses.replace(RECIPE, hidden_units=8, batch_size=4, warmup_steps=0)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(xy, index, 2), 8, unit_gain=True)
    state = training.init_state(heads, recipe)
    step = jax.jit(training.train_step, static_argnames=("recipe", "mesh"))
    state, metrics = step(state, data, jax.random.PRNGKey(42), recipe)
    _, r_HxB = training.sample_batch(data, jax.random.PRNGKey(42), 4)
    np.testing.assert_allclose(np.asarray(metrics["mse"]), np.mean(np.asarray(r_HxB) ** 2, -1), rtol=1e-6)  # η = 0
    state, metrics = step(state, data, jax.random.PRNGKey(43), recipe)  # w ≠ 0 now: W moves too
    np.testing.assert_allclose(np.asarray(metrics["mse"]), GOLDEN_MSE, rtol=1e-5)
    np.testing.assert_allclose([float(jnp.sum(state.heads[k])) for k in ("W", "B", "w", "b")], GOLDEN_SUMS,
                               rtol=1e-5, atol=1e-6)
    assert int(state.step) == 2


GOLDEN_MSE = [0.327187716960907, 0.4858250916004181, 0.7784261703491211, 0.4466843605041504, 0.798129677772522,
              0.5934497714042664]
GOLDEN_SUMS = [-0.9641937017440796, -17.241954803466797, 0.005980437621474266, 0.001994460355490446]


def _random_problem(key, H=6, B=16, D=45, N=12):
    k = jax.random.split(key, 6)
    heads = {"W": jax.random.normal(k[0], (H, D, N)) / np.sqrt(D), "B": jax.random.normal(k[1], (H, N)) * 0.3,
             "w": jax.random.normal(k[2], (H, N)), "b": jax.random.normal(k[3], (H,))}
    return heads, jax.random.normal(k[4], (H, B, D)), jax.random.normal(k[5], (H, B))


def test_hand_written_gradient_equals_autodiff():
    heads, x, r = _random_problem(jax.random.PRNGKey(5))
    want, want_mse = jax.grad(training.loss_fn, has_aux=True)(heads, x, r)
    got, mse = training.loss_grads(heads, heads["W"], x, jnp.swapaxes(x, 1, 2), r)
    np.testing.assert_allclose(np.asarray(mse), np.asarray(want_mse), rtol=1e-6)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-4, atol=1e-6, err_msg=k)
    # bf16 operands (fp32 accumulation): the same gradient to bf16's ~3 significant digits
    xb = x.astype(jnp.bfloat16)
    got, mse = training.loss_grads(heads, heads["W"].astype(jnp.bfloat16), xb, jnp.swapaxes(xb, 1, 2), r)
    for k in want:
        rel = float(jnp.linalg.norm(got[k] - want[k]) / jnp.linalg.norm(want[k]))
        assert 0 < rel < 2e-2, (k, rel)  # > 0: the bf16 path really rounds


def _toy_data(num_parts=3, length=40, num_lags=4, seed=0):
    rng = np.random.default_rng(seed)
    xy = jnp.asarray(rng.standard_normal((num_parts, length, 15)), jnp.float32)
    index = jnp.asarray([(p, t) for p in range(num_parts) for t in range(num_lags, length)], jnp.int32)
    residual = jnp.asarray(rng.standard_normal((index.shape[0], 6)), jnp.float32)
    D = (num_lags + 1) * 15
    return training.TrainData(xy=xy, index=index, residual=residual, mean_D=jnp.zeros(D), inv_std_D=jnp.ones(D),
                              target_std_H=jnp.ones(6), num_lags=num_lags)


def test_chunked_draws_replay_the_same_steps(monkeypatch):
    """Pre-drawn blocks of any size give the steps of fold_in(key, step), as one-graph train_step does."""
    data = _toy_data()
    recipe = dataclasses.replace(RECIPE, hidden_units=8, batch_size=8, warmup_steps=0)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(data.xy, data.index, 4), 8, unit_gain=True)
    key = jax.random.PRNGKey(3)
    whole, m_whole = training.train_chunk(training.init_state(heads, recipe), data, key, recipe, 7)
    monkeypatch.setattr(training, "DRAW_STEPS", 3)
    blocks, m_blocks = training.train_chunk(training.init_state(heads, recipe), data, key, recipe, 7)
    assert m_blocks["mse"].shape == (7, 6)
    np.testing.assert_array_equal(np.asarray(m_blocks["mse"]), np.asarray(m_whole["mse"]))
    for a, b in zip(jax.tree.leaves(whole.heads), jax.tree.leaves(blocks.heads), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state = training.init_state(heads, recipe)
    step = jax.jit(training.train_step, static_argnames=("recipe", "mesh"))
    for s in range(7):
        state, m = step(state, data, jax.random.fold_in(key, s), recipe)
        np.testing.assert_allclose(np.asarray(m["mse"]), np.asarray(m_whole["mse"][s]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(state.heads["W"]), np.asarray(whole.heads["W"]), rtol=1e-5, atol=1e-6)


def test_bf16_matmuls_track_fp32_and_keep_fp32_parameters():
    data = _toy_data(length=60)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(data.xy, data.index, 4), 16, unit_gain=True)
    runs = {}
    for dtype in ("float32", "bfloat16"):
        recipe = dataclasses.replace(RECIPE, hidden_units=16, batch_size=8, warmup_steps=0, matmul_dtype=dtype)
        runs[dtype] = training.train_chunk(training.init_state(heads, recipe), data, jax.random.PRNGKey(1), recipe, 30)
    (_, m32), (s16, m16) = runs["float32"], runs["bfloat16"]
    assert all(a.dtype in (jnp.float32, jnp.int32) for a in jax.tree.leaves((s16.heads, s16.opt_state)))  # fp32 master
    np.testing.assert_allclose(np.asarray(m16["mse"]), np.asarray(m32["mse"]), rtol=3e-2)
    assert not np.array_equal(np.asarray(m16["mse"]), np.asarray(m32["mse"]))  # the bf16 path really ran


def test_a_backend_without_bf16_matmuls_falls_back_to_fp32(monkeypatch):
    data = _toy_data()
    recipe = dataclasses.replace(RECIPE, hidden_units=8, batch_size=8, matmul_dtype="bfloat16")
    state = training.init_state(relu.init_gaussian(jax.random.PRNGKey(0), 75, 8, 0.1), recipe)
    assert training.runnable_recipe(recipe, state, data, jax.random.PRNGKey(0)) is recipe  # this CPU runs bf16

    def unsupported(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("UNIMPLEMENTED: Unsupported element type for DotThunk::Execute")

    monkeypatch.setattr(training, "scan_steps", unsupported)
    with pytest.warns(UserWarning, match="float32 matmuls instead"):
        got = training.runnable_recipe(recipe, state, data, jax.random.PRNGKey(0))
    assert got.matmul_dtype == "float32" and dataclasses.replace(got, matmul_dtype="bfloat16") == recipe


def test_tiny_run_trains_and_beats_quadratic_lag(prepared, tmp_path):
    params, report = training.fit(prepared, RECIPE, jax.random.PRNGKey(0), ckpt_dir=tmp_path / "ckpt",
                                  progress=True)
    tr = prepared.splits["train"]
    ql = {"base": params["base"], "heads": jax.tree.map(jnp.zeros_like, params["heads"])}
    ratio = _rms(params, tr) / _rms(ql, tr)
    assert ratio.max() < 1.0 and ratio.mean() < 0.95, ratio
    assert [h["step"] for h in report.history] == list(range(50, 301, 50))
    assert all(np.isfinite(report.best_val_rms)) and set(report.best_step) <= {100, 200, 300}
    assert sorted(int(d) for d in os.listdir(tmp_path / "ckpt") if d.isdigit()) == [200, 300]  # max_to_keep = 2
    with pytest.raises(HelijaxError, match="--resume"):
        training.fit(prepared, RECIPE, jax.random.PRNGKey(0), ckpt_dir=tmp_path / "ckpt", progress=False)


@pytest.fixture(scope="module")
def data(prepared):
    _, train_data, val_data = training.prepare_data(prepared, RECIPE)
    return train_data, val_data


def _start(train_data, recipe, seed):
    return training.init_state(training.init_heads(train_data, recipe, jax.random.PRNGKey(seed)), recipe)


def test_resume_after_a_kill_is_bit_identical(data, tmp_path):
    train_data, val_data = data
    key = jax.random.PRNGKey(7)
    whole = training.train(_start(train_data, RECIPE, 7), train_data, val_data, key, RECIPE, ckpt_dir=tmp_path / "a",
                           progress=False)

    def kill(step):
        if step == 250:  # between the checkpoints at 200 and 300
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        training.train(_start(train_data, RECIPE, 7), train_data, val_data, key, RECIPE, ckpt_dir=tmp_path / "b",
                       progress=False, on_chunk=kill)
    resumed = training.train(_start(train_data, RECIPE, 7), train_data, val_data, key, RECIPE,
                             ckpt_dir=tmp_path / "b", resume=True, progress=False)
    assert resumed.resumed_from == 200 and int(resumed.state.step) == 300
    for tree_a, tree_b in ((whole.state.heads, resumed.state.heads), (whole.best_heads, resumed.best_heads),
                           (whole.state.opt_state, resumed.state.opt_state)):
        for a, b in zip(jax.tree.leaves(tree_a), jax.tree.leaves(tree_b), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(whole.best_val_rms, resumed.best_val_rms)
    assert [h["step"] for h in resumed.history] == [h["step"] for h in whole.history]
    with pytest.raises(HelijaxError, match="different recipe"):
        recipe = dataclasses.replace(RECIPE, steps=400)
        training.train(_start(train_data, recipe, 7), train_data, val_data, key, recipe, ckpt_dir=tmp_path / "b",
                       resume=True, progress=False)


def test_nan_guard_stops_and_keeps_the_last_finite_state(data, tmp_path):
    train_data, val_data = data
    recipe = dataclasses.replace(RECIPE, optimizer="momentum", schedule="halve", learning_rate=1e8)
    with pytest.raises(training.TrainingDiverged, match="diverged") as err:
        training.train(_start(train_data, recipe, 0), train_data, val_data, jax.random.PRNGKey(0), recipe,
                       ckpt_dir=tmp_path / "c", progress=False)
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(err.value.state.heads))
    assert int(err.value.state.step) % recipe.chunk == 0
    assert str(int(err.value.state.step)) in os.listdir(tmp_path / "c")


def test_recipes_hold_the_paper_values_and_reject_bad_ones():
    p = training.Recipe.paper()
    assert (p.momentum, p.batch_size, p.steps, p.decay_step, p.hidden_units, p.optimizer, p.standardise) == (
        0.95, 100, 200_000, 100_000, 2500, "momentum", False)
    f = training.Recipe.fast()
    assert f.steps * 10 <= p.steps
    lr = training.optimizer(p)  # the schedule halves at 100 000
    assert lr is not None
    sched = training.optax.piecewise_constant_schedule(p.learning_rate, {p.decay_step: 0.5})
    assert float(sched(99_999)) == pytest.approx(p.learning_rate) and float(sched(100_000)) == pytest.approx(
        p.learning_rate / 2)
    assert (p.matmul_dtype, f.matmul_dtype, training.Recipe.tiny().matmul_dtype) == ("bfloat16", "bfloat16",
                                                                                      "float32")
    for bad in (dict(optimizer="rmsprop"), dict(init="zeros"), dict(steps=0), dict(learning_rate=-1.0),
                dict(eval_every=75), dict(matmul_dtype="float16")):
        with pytest.raises(HelijaxError):
            dataclasses.replace(p, **bad).validate()
    with pytest.raises(HelijaxError, match="unknown recipe"):
        training.Recipe.named("slow")
