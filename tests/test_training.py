"""Training the six heads: the golden step, a real tiny run, checkpoint/resume identity, the NaN guard."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import configs, features, training
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import relu
from helijax.training import loop, optim, relu_data, relu_fit, relu_step
from helijax.training.checkpoints import Checkpoints

RECIPE = configs.tiny_recipe()  # one recipe for the runs below, so the jitted chunk compiles once


def loss_fn(heads, x_HxBxD, r_HxB):
    """Reference loss for the hand-written gradient: the sum over heads of each head's mean squared error."""
    mse_H = jnp.mean((relu.eta(heads, x_HxBxD) - r_HxB) ** 2, axis=-1)
    return jnp.sum(mse_H), mse_H


def train_step(state, data, key, recipe):
    """Reference step: draw the minibatch of ``key`` and take one step, all in one graph."""
    x_HxBxD, r_HxB = relu_step.sample_batch(data, key, recipe.batch_size)
    batch = relu_step.Batches(x=x_HxBxD, xT=jnp.swapaxes(x_HxBxD, 1, 2), r=r_HxB)
    return relu_step.step(state, batch, key, recipe)


def with_teacher(prepared, key, units=24):
    """Add a fixed random ReLU function of the window to every split's f (Quadratic Lag cannot fit it)."""
    tr = prepared.splits["train"]
    mean, inv_std = pipeline.window_moments(tr)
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
    return np.sqrt(np.mean((np.asarray(training.models.predict_split(relu.predict_window, params, split)) - f) ** 2,
                           axis=0))


def test_golden_one_step():
    """One step on hand-made data. May change only if the step's maths, the batch draw (fold_in/randint),
    exemplar init, optax's Adam or Recipe.tiny's defaults change — then re-derive and say why in the commit."""
    t = np.arange(2 * 12 * 15, dtype=np.float32).reshape(2, 12, 15)
    xy = jnp.asarray(np.sin(0.37 * t) + 0.1 * np.cos(1.3 * t))
    index = jnp.asarray([(p, t) for p in range(2) for t in range(2, 12)], jnp.int32)
    residual = jnp.asarray(np.cos(0.5 * np.arange(20 * 6, dtype=np.float32)).reshape(20, 6))
    D = 3 * 15
    data = relu_step.TrainData(xy=xy, index=index, residual=residual, mean_D=jnp.zeros(D), inv_std_D=jnp.ones(D),
                               target_std_H=jnp.ones(6), num_lags=2)
    recipe = dataclasses.replace(RECIPE, hidden_units=8, batch_size=4, warmup_steps=0)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(xy, index, 2), 8, unit_gain=True)
    state = relu_step.init_state(heads, recipe)
    step = jax.jit(train_step, static_argnames=("recipe",))
    state, metrics = step(state, data, jax.random.PRNGKey(42), recipe)
    _, r_HxB = relu_step.sample_batch(data, jax.random.PRNGKey(42), 4)
    np.testing.assert_allclose(np.asarray(metrics["loss"]), np.mean(np.asarray(r_HxB) ** 2, -1), rtol=1e-6)  # η = 0
    state, metrics = step(state, data, jax.random.PRNGKey(43), recipe)  # w ≠ 0 now: W moves too
    np.testing.assert_allclose(np.asarray(metrics["loss"]), GOLDEN_MSE, rtol=1e-5)
    np.testing.assert_allclose([float(jnp.sum(state.params[k])) for k in ("W", "B", "w", "b")], GOLDEN_SUMS,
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
    want, want_mse = jax.grad(loss_fn, has_aux=True)(heads, x, r)
    got, mse = relu_step.loss_grads(heads, heads["W"], x, jnp.swapaxes(x, 1, 2), r)
    np.testing.assert_allclose(np.asarray(mse), np.asarray(want_mse), rtol=1e-6)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-4, atol=1e-6, err_msg=k)
    # bf16 operands (fp32 accumulation): the same gradient to bf16's ~3 significant digits
    xb = x.astype(jnp.bfloat16)
    got, mse = relu_step.loss_grads(heads, heads["W"].astype(jnp.bfloat16), xb, jnp.swapaxes(xb, 1, 2), r)
    for k in want:
        rel = float(jnp.linalg.norm(got[k] - want[k]) / jnp.linalg.norm(want[k]))
        assert 0 < rel < 2e-2, (k, rel)  # > 0: the bf16 path really rounds


def _toy_data(num_parts=3, length=40, num_lags=4, seed=0):
    rng = np.random.default_rng(seed)
    xy = jnp.asarray(rng.standard_normal((num_parts, length, 15)), jnp.float32)
    index = jnp.asarray([(p, t) for p in range(num_parts) for t in range(num_lags, length)], jnp.int32)
    residual = jnp.asarray(rng.standard_normal((index.shape[0], 6)), jnp.float32)
    D = (num_lags + 1) * 15
    return relu_step.TrainData(xy=xy, index=index, residual=residual, mean_D=jnp.zeros(D), inv_std_D=jnp.ones(D),
                               target_std_H=jnp.ones(6), num_lags=num_lags)


def test_chunked_draws_replay_the_same_steps(monkeypatch):
    """Pre-drawn blocks of any size give the steps of fold_in(key, step), as one-graph train_step does."""
    data = _toy_data()
    recipe = dataclasses.replace(RECIPE, hidden_units=8, batch_size=8, warmup_steps=0)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(data.xy, data.index, 4), 8, unit_gain=True)
    key = jax.random.PRNGKey(3)
    whole, m_whole = relu_step.advance(relu_step.init_state(heads, recipe), data, key, recipe, 7)
    monkeypatch.setattr(relu_step, "DRAW_STEPS", 3)
    blocks, m_blocks = relu_step.advance(relu_step.init_state(heads, recipe), data, key, recipe, 7)
    assert m_blocks["loss"].shape == (7, 6)
    np.testing.assert_array_equal(np.asarray(m_blocks["loss"]), np.asarray(m_whole["loss"]))
    for a, b in zip(jax.tree.leaves(whole.params), jax.tree.leaves(blocks.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state = relu_step.init_state(heads, recipe)
    step = jax.jit(train_step, static_argnames=("recipe",))
    for s in range(7):
        state, m = step(state, data, jax.random.fold_in(key, s), recipe)
        np.testing.assert_allclose(np.asarray(m["loss"]), np.asarray(m_whole["loss"][s]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(state.params["W"]), np.asarray(whole.params["W"]), rtol=1e-5, atol=1e-6)


def test_bf16_matmuls_track_fp32_and_keep_fp32_parameters():
    data = _toy_data(length=60)
    heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(data.xy, data.index, 4), 16, unit_gain=True)
    runs = {}
    for dtype in ("float32", "bfloat16"):
        recipe = dataclasses.replace(RECIPE, hidden_units=16, batch_size=8, warmup_steps=0, matmul_dtype=dtype)
        runs[dtype] = relu_step.advance(relu_step.init_state(heads, recipe), data, jax.random.PRNGKey(1), recipe, 30)
    (_, m32), (s16, m16) = runs["float32"], runs["bfloat16"]
    assert all(a.dtype in (jnp.float32, jnp.int32) for a in jax.tree.leaves((s16.params, s16.opt_state)))  # fp32
    np.testing.assert_allclose(np.asarray(m16["loss"]), np.asarray(m32["loss"]), rtol=3e-2)
    assert not np.array_equal(np.asarray(m16["loss"]), np.asarray(m32["loss"]))  # the bf16 path really ran


def test_a_backend_without_bf16_matmuls_falls_back_to_fp32(monkeypatch):
    data = _toy_data()
    recipe = dataclasses.replace(RECIPE, hidden_units=8, batch_size=8, matmul_dtype="bfloat16")
    state = relu_step.init_state(relu.init_gaussian(jax.random.PRNGKey(0), 75, 8, 0.1), recipe)
    assert relu_step.runnable_recipe(recipe, state, data, jax.random.PRNGKey(0)) is recipe  # this CPU runs bf16

    def unsupported(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("UNIMPLEMENTED: Unsupported element type for DotThunk::Execute")

    monkeypatch.setattr(relu_step, "scan_steps", unsupported)
    with pytest.warns(UserWarning, match="float32 matmuls instead"):
        got = relu_step.runnable_recipe(recipe, state, data, jax.random.PRNGKey(0))
    assert got.matmul_dtype == "float32" and dataclasses.replace(got, matmul_dtype="bfloat16") == recipe


def test_tiny_run_trains_and_beats_quadratic_lag(prepared, tmp_path):
    params, report = training.fit("relu-net", prepared, RECIPE, jax.random.PRNGKey(0),
                                  checkpoint_dir=tmp_path / "ckpt", progress=True)
    tr = prepared.splits["train"]
    ql = {"base": params["base"], "heads": jax.tree.map(jnp.zeros_like, params["heads"])}
    ratio = _rms(params, tr) / _rms(ql, tr)
    at_start = np.asarray(report.best_step) == 0  # heads whose validation never beat the closed-form start
    np.testing.assert_allclose(ratio[at_start], 1.0, rtol=1e-6)
    assert ratio.max() < 1.0 + 1e-6 and ratio.mean() < 0.95 and not at_start.all(), ratio
    assert [h["step"] for h in report.history] == list(range(0, 301, 50))  # step 0: the closed-form start
    assert all(np.isfinite(report.best_val)) and set(report.best_step) <= {0, 100, 200, 300}
    assert sorted(int(d) for d in os.listdir(tmp_path / "ckpt") if d.isdigit()) == [200, 300]  # max_to_keep = 2
    with pytest.raises(HelijaxError, match="--resume"):
        training.fit("relu-net", prepared, RECIPE, jax.random.PRNGKey(0), checkpoint_dir=tmp_path / "ckpt")


@pytest.fixture(scope="module")
def data(prepared):
    _, train_data, val_data = relu_data.prepare_data(prepared, RECIPE)
    return train_data, val_data


def _start(train_data, recipe, seed):
    return relu_step.init_state(relu_data.init_heads(train_data, recipe, jax.random.PRNGKey(seed)), recipe)


def _train(data, recipe, key, directory, resume=False, on_chunk=None, identity=None):
    train_data, val_data = data
    ckpt = Checkpoints(directory, identity or {"config": dataclasses.asdict(recipe)}, max_to_keep=recipe.max_to_keep,
                       resume=resume)
    return loop.train(relu_fit.Trainer(recipe, train_data, val_data), _start(train_data, recipe, 7), key,
                      checkpoints=ckpt, progress=False, on_chunk=on_chunk)


def test_resume_after_a_kill_is_bit_identical(data, tmp_path):
    key = jax.random.PRNGKey(7)
    whole = _train(data, RECIPE, key, tmp_path / "a")

    def kill(step):
        if step == 250:  # between the checkpoints at 200 and 300
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _train(data, RECIPE, key, tmp_path / "b", on_chunk=kill)
    resumed = _train(data, RECIPE, key, tmp_path / "b", resume=True)
    assert resumed.resumed_from == 200 and int(resumed.state.step) == 300
    for tree_a, tree_b in ((whole.state.params, resumed.state.params), (whole.best_params, resumed.best_params),
                           (whole.state.opt_state, resumed.state.opt_state)):
        for a, b in zip(jax.tree.leaves(tree_a), jax.tree.leaves(tree_b), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(whole.best_score, resumed.best_score)
    assert [h["step"] for h in resumed.history] == [h["step"] for h in whole.history]
    with pytest.raises(HelijaxError, match="differs in config.steps"):
        _train(data, dataclasses.replace(RECIPE, steps=400), key, tmp_path / "b", resume=True)


def test_nan_guard_stops_and_keeps_the_last_finite_state(data, tmp_path):
    train_data, val_data = data
    recipe = dataclasses.replace(RECIPE, optimizer="momentum", schedule="halve", learning_rate=1e8)
    with pytest.raises(loop.TrainingDiverged, match="diverged") as err:
        loop.train(relu_fit.Trainer(recipe, train_data, val_data), _start(train_data, recipe, 0),
                   jax.random.PRNGKey(0), checkpoints=Checkpoints(tmp_path / "c", {}, max_to_keep=2, resume=False),
                   progress=False)
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(err.value.state.params))
    step = int(err.value.state.step)
    assert step % recipe.chunk == 0
    # a later finite state is checkpointed; the untrained start (step 0) is not worth one
    assert (str(step) in os.listdir(tmp_path / "c")) == (step > 0)


def test_recipes_hold_the_paper_values_and_reject_bad_ones():
    p = configs.paper_recipe()
    assert (p.momentum, p.batch_size, p.steps, p.decay_step, p.hidden_units, p.optimizer, p.standardise) == (
        0.95, 100, 200_000, 100_000, 2500, "momentum", False)
    f = configs.fast_recipe()
    assert f.steps * 10 <= p.steps
    sched = optim.schedule(p.optimizer_config())  # the schedule halves at 100 000
    assert float(sched(99_999)) == pytest.approx(p.learning_rate) and float(sched(100_000)) == pytest.approx(
        p.learning_rate / 2)
    # paper: bf16 as before; fast: fp32, the same arithmetic on every CPU (bf16 is slower without bf16 units)
    assert (p.matmul_dtype, f.matmul_dtype, configs.tiny_recipe().matmul_dtype) == ("bfloat16", "float32",
                                                                                     "float32")
    for bad in (dict(optimizer="rmsprop"), dict(init="zeros"), dict(steps=0), dict(learning_rate=-1.0),
                dict(eval_every=75), dict(matmul_dtype="float16")):
        with pytest.raises(HelijaxError):
            dataclasses.replace(p, **bad).validate()
    with pytest.raises(HelijaxError, match="unknown recipe"):
        configs.relu_recipe("slow")
