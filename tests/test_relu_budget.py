"""The closed-form output layer (relu_ridge), the budget's plan (relu_budget), the loop's deadline, and the
CLI/model.json record of the choice: planted coefficients, nested blocks, over-fit → smaller net."""

import dataclasses
import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import configs, features
from helijax.cli import main
from helijax.data import pipeline
from helijax.data.dataset import save_dataset
from helijax.errors import HelijaxError
from helijax.models import relu
from helijax.training import loop, relu_budget, relu_data, relu_fit, relu_ridge, relu_step

RECIPE = configs.tiny_recipe(hidden_units=12)


@pytest.fixture(scope="module")
def prepared(toy_parts):
    return pipeline.prepare(toy_parts, 50.0, 0.1, 0)


@pytest.fixture(scope="module")
def data(prepared):
    _, train, val = relu_data.prepare_data(prepared, RECIPE)
    heads = relu_data.init_heads(train, RECIPE, jax.random.PRNGKey(0))
    return heads, train, val


def planted(heads, data, key, noise=0.0):
    """``data`` whose residual targets are exactly η of ``heads`` with a random output layer (plus noise)."""
    k1, k2, k3 = jax.random.split(key, 3)
    w = jax.random.normal(k1, heads["w"].shape)
    b = jax.random.normal(k2, heads["b"].shape)
    p = features.flat_window(data.xy, data.index, data.num_lags)
    eta = relu.eta_shared(dict(heads, w=w, b=b), (p - data.mean_D) * data.inv_std_D)
    eta = eta + noise * jax.random.normal(k3, eta.shape)
    return data.replace(residual=eta.astype(jnp.float32)), w, b


def test_ridge_recovers_a_planted_output_layer(data):
    heads, train, _ = data
    target, w, b = planted(heads, train, jax.random.PRNGKey(3))
    rows = np.arange(train.index.shape[0])
    fit = relu_ridge.fit_output_layer(heads, target, None, (1e-9,), rows, np.arange(0), dtype="float32")
    pred = relu.eta_shared(dict(heads, w=fit.w, b=fit.b),
                           (features.flat_window(train.xy, train.index, train.num_lags) - train.mean_D)
                           * train.inv_std_D)
    # the fit reproduces the planted function on the training windows (w itself is unidentified where units
    # are collinear, so the prediction is what is checked)
    assert float(jnp.max(jnp.abs(pred - target.residual))) < 1e-3 * float(jnp.max(jnp.abs(target.residual)))


def test_a_huge_ridge_shrinks_w_but_not_the_bias(data):
    heads, train, _ = data
    target, _, _ = planted(heads, train, jax.random.PRNGKey(4))
    rows = np.arange(train.index.shape[0])
    fit = relu_ridge.fit_output_layer(heads, target, None, (1e9,), rows, np.arange(0), dtype="float32")
    assert float(jnp.max(jnp.abs(fit.w))) < 1e-6
    np.testing.assert_allclose(np.asarray(fit.b), np.asarray(target.residual).mean(0), rtol=1e-4, atol=1e-5)


def test_nested_blocks_equal_a_fit_of_the_truncated_layer(data):
    heads, train, val = data
    target, _, _ = planted(heads, train, jax.random.PRNGKey(5), noise=0.1)
    rows, val_rows = np.arange(train.index.shape[0]), np.arange(val.index.shape[0])
    table = relu_ridge.nested_fit(heads, target, val, (12, 5), (1e-3,), rows, val_rows, "float32")
    small = relu_budget.truncate(heads, 5)
    direct = relu_ridge.fit_output_layer(small, target, val, (1e-3,), rows, val_rows, "float32")
    wb = np.asarray(table["wb"][1, 0])  # n = 5: units 5.. are zero, the bias is last
    np.testing.assert_allclose(wb[:, :5], np.asarray(direct.w), rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(wb[:, -1], np.asarray(direct.b), rtol=2e-3, atol=2e-4)
    assert np.all(wb[:, 5:-1] == 0.0)
    assert table["val_rms"].shape == (2, 1, 6) and table["power"].shape == (6, 12)


def test_a_net_that_overfits_noise_is_cut_down_and_regularised(data):
    """Pure-noise targets on a few rows: every extra unit fits noise, so validation picks the fewest units."""
    heads, train, val = data
    noise = lambda d, k: d.replace(residual=jax.random.normal(k, d.residual.shape))  # noqa: E731
    train_n, val_n = noise(train, jax.random.PRNGKey(6)), noise(val, jax.random.PRNGKey(7))
    recipe = dataclasses.replace(RECIPE, ridge_rows=16, ridge_lambdas=(1e-6, 10.0))
    k, pick_H, table = relu_budget.choose_capacity(heads, train_n, val_n, recipe, jax.random.PRNGKey(8),
                                                   np.ones(6))
    assert table["counts"] == (12, 5, 2)
    assert table["counts"][k] < 12
    assert np.all(table["pick"][0] == 1)  # and at the full width every head takes the strong ridge
    assert np.isfinite(table["overall"][k]) and table["overall"][k] <= np.min(table["overall"])


def test_unit_grid_and_steps_within():
    assert relu_budget.unit_grid(2500) == (2500, 1000, 500)
    assert relu_budget.unit_grid(2) == (2, 1)
    r = configs.fast_recipe()
    assert relu_budget.steps_within(3.05, 1e-3, r) == 3_000  # whole chunks of 100
    assert relu_budget.steps_within(1e6, 1e-3, r) == r.steps  # never more than the recipe's
    assert relu_budget.steps_within(0.0, 1e-3, r) == r.chunk  # at least one chunk
    planned = relu_budget.planned_recipe(r, 1000, 4000)
    assert (planned.hidden_units, planned.steps, planned.budget_s, planned.work_budget, planned.eval_every) == (
        1000, 4000, None, None, 500)
    planned.validate()


def test_the_work_budget_buys_steps_and_units_from_the_data_size_alone():
    r = configs.fast_recipe()
    steps_at = lambda recipe: lambda n: relu_budget.steps_for_work(recipe.work_budget, n, recipe)  # noqa: E731
    assert [steps_at(r)(n) for n in (500, 1000, 2500)] == [5_000, 2_500, 1_000]
    assert relu_budget.steps_for_work(1.0, 500, r) == r.chunk  # at least one chunk
    # the paper's data size: the whole schedule at N = 500 only
    assert relu_budget.affordable((2500, 1000, 500), steps_at(r), r) == (500,)
    # a data set small enough for the 15-pass cap (300 steps) affords every N of the grid
    small = dataclasses.replace(r, steps=relu_budget.step_cap(r, 9_000))
    assert small.steps == 300 and relu_budget.affordable((2500, 1000, 500), steps_at(small), small) == (
        2500, 1000, 500)
    # the clock never enters: a timer that says every n is unaffordable changes nothing here
    assert relu_budget.affordable((2500, 1000, 500), lambda n: 0, r) == (500,)


def test_a_wall_clock_fit_records_its_plan_and_keeps_the_recipes_dtype(prepared):
    recipe = configs.tiny_recipe(hidden_units=12, budget_s=30.0, val_rows=64, patience=2, steps=400,
                                 budget_min_fraction=0.25, output_init="ridge", matmul_dtype="bfloat16")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        params, report = relu_fit.fit(prepared, recipe, jax.random.PRNGKey(0), progress=False)
    plan = report.choice["budget"]
    assert plan["budget"] == "time" and plan["deadline_s"] is not None and plan["step_ms"]
    # the dtype is the recipe's setting, never a timing (float32 only where the backend has no bf16 at all)
    no_bf16 = any("cannot run the bfloat16 step" in str(w.message) for w in caught)
    assert report.config.matmul_dtype == plan["matmul_dtype"] == ("float32" if no_bf16 else "bfloat16")
    assert plan["hidden_units"] in relu_budget.unit_grid(12) == tuple(plan["unit_counts"])
    assert report.config.hidden_units == plan["hidden_units"] == params["heads"]["W"].shape[-1]
    assert plan["steps"] <= 400 and plan["steps"] % recipe.chunk == 0
    assert plan["work"] == plan["steps"] * recipe.batch_size * plan["hidden_units"]
    assert np.asarray(plan["ridge_val_rms"]).shape == (len(plan["ridge_counts"]), len(recipe.ridge_lambdas), 6)
    assert len(plan["lam"]) == 6 and all(v in recipe.ridge_lambdas for v in plan["lam"])
    assert report.config.budget_s is None and report.config.work_budget is None  # what ran is the plan
    assert np.all(np.isfinite(report.best_val))


def test_the_deadline_stops_a_run_and_validates_its_last_chunk(prepared):
    recipe = dataclasses.replace(RECIPE, steps=300, val_rows=0)
    _, train, val = relu_data.prepare_data(prepared, recipe)
    heads = relu_data.init_heads(train, recipe, jax.random.PRNGKey(0))
    trainer = relu_fit.Trainer(recipe, train, val, deadline_s=0.0)
    result = loop.train(trainer, relu_step.init_state(heads, recipe), jax.random.PRNGKey(1), progress=False)
    last = result.history[-1]
    assert last["step"] == recipe.chunk and last.get("stopped_at_deadline") and "val" in last
    # a replayed deadline stops at its step, whatever the clock says
    replay = relu_fit.Trainer(recipe, train, val, stop_step=2 * recipe.chunk)
    result = loop.train(replay, relu_step.init_state(heads, recipe), jax.random.PRNGKey(1), progress=False)
    assert result.history[-1]["step"] == 2 * recipe.chunk and result.history[-1].get("stopped_at_deadline")


def test_fast_plans_by_work_and_steps_given_turn_the_plan_off():
    fast = configs.fast_recipe()
    assert fast.budget_s is None and fast.work_budget == configs.FAST_WORK_BUDGET and fast.planned
    assert fast.matmul_dtype == "float32"  # the same arithmetic on every CPU
    assert not configs.with_steps(fast, 4000).planned
    assert not configs.paper_recipe().planned and configs.paper_recipe().output_init == "zero"
    assert configs.paper_recipe().retries == 0  # the paper's recipe fails on a blow-up, as before
    assert not configs.tiny_recipe().planned
    for bad in (dict(budget_s=-1.0), dict(work_budget=0.0), dict(val_rows=-1), dict(output_init="ones"),
                dict(ridge_lambdas=()), dict(backoff=1.0), dict(retries=-1)):
        with pytest.raises(HelijaxError):
            dataclasses.replace(fast, **bad).validate()


def test_validation_subset_is_fixed_and_sized(data):
    _, _, val = data
    recipe = dataclasses.replace(RECIPE, val_rows=10)
    a = relu_data.validation_subset(val, recipe, jax.random.PRNGKey(2))
    b = relu_data.validation_subset(val, recipe, jax.random.PRNGKey(2))
    assert a.index.shape[0] == 10 and np.array_equal(np.asarray(a.index), np.asarray(b.index))
    assert relu_data.validation_subset(val, dataclasses.replace(recipe, val_rows=0), None) is val


def test_fit_budget_s_writes_the_choice_and_the_curve_to_model_json(toy_parts, tmp_path):
    save_dataset(toy_parts, tmp_path / "data")
    run = tmp_path / "run"
    argv = ["fit", "relu-net", "--data", str(tmp_path / "data"), "--out", str(run), "--recipe", "tiny",
            "--hidden-units", "8", "--budget-s", "20", "--quiet"]
    assert main(argv) == 0
    fit = json.loads((run / "model.json").read_text())["fit"]
    assert fit["choice"]["budget"]["hidden_units"] in relu_budget.unit_grid(8)
    assert fit["val_curve"] and fit["val_curve"][0]["step"] == 0 and len(fit["val_curve"][0]["val"]) == 6


def test_the_schedule_follows_the_data_size():
    r = configs.fast_recipe()
    assert relu_budget.step_cap(r, 148_506) == r.steps  # the paper's data: the whole schedule
    assert relu_budget.step_cap(r, 9_000) == 300  # 15 passes over 9 000 windows of 400, whole chunks of 100
    assert relu_budget.step_cap(r, 10) == r.chunk
    assert relu_budget.step_cap(configs.paper_recipe(), 10) == configs.paper_recipe().steps  # no cap
