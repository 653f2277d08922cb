"""A run is a function of its data, config and seed: the default relu-net plan reads no clock, a wall-clock plan
replays exactly, a killed default fit resumes bit-identical, and a blow-up backs off instead of failing."""

import dataclasses
import itertools
import json
import time
import warnings

import jax
import numpy as np
import pytest

from helijax import configs
from helijax.cli import main
from helijax.data import pipeline
from helijax.data.dataset import save_dataset
from helijax.training import loop, relu_fit, relu_step
from helijax.training.checkpoints import Checkpoints

UNITS = "40"  # the default recipe at a CI size: its plan chooses among N = 40, 16, 8


@pytest.fixture(scope="module")
def data_dir(toy_parts, tmp_path_factory):
    path = tmp_path_factory.mktemp("det") / "data"
    save_dataset(toy_parts, path)
    return path


def slow_clock(monkeypatch, seconds_per_call: float = 1000.0) -> None:
    """Every read of ``time.perf_counter`` advances this many seconds: any budget in seconds is spent at once."""
    ticks = itertools.count()
    monkeypatch.setattr(time, "perf_counter", lambda: seconds_per_call * next(ticks))


def fit(data_dir, out, *extra) -> dict:
    assert main(["fit", "relu-net", "--data", str(data_dir), "--out", str(out), "--hidden-units", UNITS, "--quiet",
                 *extra]) == 0
    return json.loads((out / "model.json").read_text())


def test_the_default_fit_is_the_same_with_a_slow_clock(data_dir, tmp_path, monkeypatch):
    normal = fit(data_dir, tmp_path / "a")
    slow_clock(monkeypatch)
    slow = fit(data_dir, tmp_path / "b")
    plan = normal["fit"]["choice"]["budget"]
    assert plan["budget"] == "work" and plan["step_ms"] == {} and plan["deadline_step"] is None
    assert normal["config"]["matmul_dtype"] == "float32"
    assert slow["fit"]["choice"]["budget"] == plan
    assert slow["params_sha256"] == normal["params_sha256"]


def test_a_wall_clock_plan_replays_exactly_on_a_fresh_fit(data_dir, tmp_path, monkeypatch):
    timed = fit(data_dir, tmp_path / "a", "--budget-s", "30")
    assert timed["fit"]["choice"]["budget"]["budget"] == "time"
    slow_clock(monkeypatch)  # the replay reads no clock: a slow one changes nothing
    replayed = fit(data_dir, tmp_path / "b", "--budget-s", "30", "--plan", str(tmp_path / "a"))
    plan = replayed["fit"]["choice"]["budget"]
    assert plan["replayed"] is True
    assert {k: plan[k] for k in ("hidden_units", "steps", "lam", "matmul_dtype", "deadline_step")} == {
        k: timed["fit"]["choice"]["budget"][k] for k in ("hidden_units", "steps", "lam", "matmul_dtype",
                                                          "deadline_step")}
    assert replayed["params_sha256"] == timed["params_sha256"]


def test_fit_resume_on_the_command_line_ends_as_the_uninterrupted_fit(data_dir, tmp_path, monkeypatch):
    args = ("--recipe", "tiny", "--steps", "200", "--checkpoint-every", "50")
    whole = fit(data_dir, tmp_path / "whole", *args)
    real, calls = relu_step.advance, itertools.count()

    def dies_in_the_fourth_chunk(*a, **kw):
        if next(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(relu_step, "advance", dies_in_the_fourth_chunk)
    argv = ["fit", "relu-net", "--data", str(data_dir), "--out", str(tmp_path / "r"), "--hidden-units", UNITS,
            "--quiet", *args]
    assert main(argv) == 130 and not (tmp_path / "r" / "model.json").exists()
    monkeypatch.undo()
    assert main([*argv, "--resume"]) == 0
    resumed = json.loads((tmp_path / "r" / "model.json").read_text())
    assert resumed["fit"]["resumed_from"] == 150 and resumed["params_sha256"] == whole["params_sha256"]


def test_a_default_fit_that_fails_before_its_first_checkpoint_leaves_nothing(data_dir, tmp_path, capsys):
    """Its plan is written beside the checkpoints before the first step; the failed run is still removed whole."""
    out = tmp_path / "r"
    rc = main(["fit", "relu-net", "--data", str(data_dir), "--out", str(out), "--hidden-units", UNITS, "--quiet",
               "--learning-rate", "1e6", "--set", "retries=0"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2 and ("blew up" in err or "diverged" in err) and "--recipe fast" not in err, err
    assert not out.exists()


def test_plan_refuses_a_run_without_one(data_dir, tmp_path, capsys):
    fit(data_dir, tmp_path / "fixed", "--steps", "100")  # steps given: no plan recorded
    capsys.readouterr()
    rc = main(["fit", "relu-net", "--data", str(data_dir), "--out", str(tmp_path / "b"), "--quiet",
               "--plan", str(tmp_path / "fixed")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "records no relu-net plan" in err, err
    assert not (tmp_path / "b").exists()


@pytest.fixture(scope="module")
def prepared(toy_parts):
    return pipeline.prepare(toy_parts, 50.0, 0.5, 0)


# the default recipe with chunks small enough to kill a toy run between two checkpoints
RESUMABLE = configs.fast_recipe(hidden_units=40, batch_size=64, chunk=20, eval_every=40, checkpoint_every=40,
                                warmup_steps=20)


def _fit(prepared, directory, on_chunk=None, recipe=RESUMABLE):
    ckpt = Checkpoints(directory, {"config": dataclasses.asdict(recipe)}, max_to_keep=2, resume=True)
    try:
        return relu_fit.fit(prepared, recipe, jax.random.PRNGKey(3), checkpoints=ckpt, progress=False,
                            on_chunk=on_chunk)
    finally:
        ckpt.close()


def _kill_at(step):
    def kill(at):
        if at == step:
            raise KeyboardInterrupt
    return kill


def test_a_killed_default_fit_resumes_bit_identical(prepared, tmp_path):
    whole, whole_report = _fit(prepared, tmp_path / "a")
    steps = whole_report.config.steps
    assert whole_report.choice["budget"]["budget"] == "work" and steps >= 120

    with pytest.raises(KeyboardInterrupt):
        _fit(prepared, tmp_path / "b", on_chunk=_kill_at(100))  # between the checkpoints at 80 and 120
    resumed, report = _fit(prepared, tmp_path / "b")
    assert report.resumed_from == 80 and report.choice["budget"] == whole_report.choice["budget"]
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_resumed_wall_clock_fit_replays_its_plan_and_keeps_its_deadline(prepared, tmp_path, monkeypatch):
    timed = dataclasses.replace(RESUMABLE, budget_s=600.0)
    with pytest.raises(KeyboardInterrupt):
        _fit(prepared, tmp_path / "t", on_chunk=_kill_at(60), recipe=timed)
    saved = json.loads((tmp_path / "t" / "budget-plan.json").read_text())
    assert saved["budget"] == "time" and saved["deadline_s"] > 0
    # the resumed run reads its plan (no trial is timed) and its training clock continues from the history: with a
    # clock that now runs 1000 s a read, the deadline counted from the original start stops it after one chunk
    slow_clock(monkeypatch)
    _, report = _fit(prepared, tmp_path / "t", recipe=timed)
    plan = report.choice["budget"]
    assert {k: plan[k] for k in saved} == saved
    resumed = [h for h in report.history if h["step"] > 40]
    assert resumed[0]["step"] == 60 and resumed[0]["elapsed_s"] >= saved["deadline_s"]
    assert resumed[0].get("stopped_at_deadline") and plan["deadline_step"] == 60 < plan["steps"]


def test_a_blow_up_backs_off_from_the_last_good_state_and_records_it(prepared):
    """Adam at a rate of 10 blows the toy's validation up; a hundredth of it, then another, learns."""
    recipe = configs.tiny_recipe(learning_rate=10.0, backoff=0.01, retries=2, steps=200, eval_every=50,
                                 checkpoint_every=50)
    params, report = relu_fit.fit(prepared, recipe, jax.random.PRNGKey(0), progress=False)
    backoffs = [h for h in report.history if "backoff" in h]
    assert 1 <= len(backoffs) <= 2
    assert backoffs[0]["backoff"]["learning_rate"] == pytest.approx(0.1)
    assert "blew up" in backoffs[0]["backoff"]["reason"] or "diverged" in backoffs[0]["backoff"]["reason"]
    start = np.asarray(report.history[0]["val"])
    assert report.history[-1]["step"] == 200 and np.all(np.isfinite(report.best_val))
    assert np.mean(report.best_val) < np.mean(start)  # it learned after backing off
    # without retries the same run fails, and its error advises no recipe the user is running
    with pytest.raises(loop.TrainingDiverged) as err:
        relu_fit.fit(prepared, dataclasses.replace(recipe, retries=0, name="fast"), jax.random.PRNGKey(0),
                     progress=False)
    assert "--learning-rate" in str(err.value) and "--recipe fast" not in str(err.value)


def quadrotor_like(parts):
    """The toy's flights with a quadrotor's command scales: thrust as a 1000-2000 µs PWM channel, three body-rate
    commands in deg/s (orders of magnitude from the simulator's unit sticks)."""
    u = np.array(parts.u, np.float64)
    u[..., :3] *= 400.0  # deg/s
    u[..., 3] = 1500.0 + 500.0 * u[..., 3]  # µs
    return dataclasses.replace(parts, u=u.astype(np.float32),
                               control_names=("roll_rate", "pitch_rate", "yaw_rate", "thrust"))


def test_the_default_recipe_fits_a_vehicle_of_other_scales(toy_parts, tmp_path):
    save_dataset(quadrotor_like(toy_parts), tmp_path / "quad")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run = fit(tmp_path / "quad", tmp_path / "run")
    curve = run["fit"]["val_curve"]
    start, best = np.asarray(curve[0]["val"]), np.asarray(run["fit"]["best_val"])
    assert curve[0]["step"] == 0 and np.all(np.isfinite(best))
    assert np.mean(best) < np.mean(start)  # the fit ends below its untrained start
    assert isinstance(run["fit"]["backoffs"], list)
