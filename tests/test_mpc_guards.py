"""The MPC guards (helijax.mpc.guards): the plan's feasible set from the data, and the clamped model copy."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import helijax
from experiments import mpc_diagnosis
from helijax import configs, features, mpc
from helijax.cli import main
from helijax.commands.common import prepare_data
from helijax.configs import MpcGuard
from helijax.data import pipeline, save_dataset
from helijax.errors import HelijaxError
from helijax.fitted import Model
from helijax.models import linear
from helijax.mpc import closed_loop, controller, diagnosis, guards
from helijax.sim import PRESETS, simulate

DT = 0.02


def test_projection_keeps_the_box_and_the_rate_from_the_last_control():
    u = jax.random.uniform(jax.random.PRNGKey(0), (30, 4), minval=-2.0, maxval=2.0)
    bounds = controller.StickBounds(lo=jnp.array([-1.0, -0.5, -1.0, 0.0]), hi=jnp.array([1.0, 0.5, 0.2, 1.0]),
                                    rate=jnp.array([5.0, 1.0, 20.0, 2.0]))
    u_last = jnp.array([0.0, 0.4, -1.0, 0.5])
    p = np.asarray(controller.project(u, u_last, bounds, DT))
    assert np.all(p >= np.asarray(bounds.lo) - 1e-7) and np.all(p <= np.asarray(bounds.hi) + 1e-7)
    du = np.abs(np.diff(np.concatenate([np.asarray(u_last)[None], p]), axis=0))
    assert np.all(du <= np.asarray(bounds.rate) * DT + 1e-6)
    assert np.max(du[:, 1]) == pytest.approx(1.0 * DT, rel=1e-5)  # the slow channel is held at its rate
    np.testing.assert_array_equal(np.asarray(controller.project(jnp.asarray(p), u_last, bounds, DT)), p)  # feasible


def test_the_plain_stick_box_is_the_old_clip():
    u = jax.random.normal(jax.random.PRNGKey(1), (12, 4)) * 2.0
    got = controller.project(u, jnp.zeros(4), controller.stick_box(4), DT)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jnp.clip(u, -1.0, 1.0)))


@pytest.fixture(scope="module")
def prep(toy_parts):
    return pipeline.prepare(toy_parts, 50.0, 0.1, 0)


def test_data_range_is_the_training_split_and_its_rate_quantile(prep):
    train = prep.splits["train"]
    rows = np.asarray(train.xy)[np.asarray(train.parts.valid_mask())]
    C, X = features.num_controls_of(rows.shape[-1]), features.X_SIZE
    rng = guards.data_range(train)
    np.testing.assert_array_equal(rng.lo_F, rows.min(0))
    np.testing.assert_array_equal(rng.hi_F, rows.max(0))
    np.testing.assert_allclose(rng.rate_C, np.abs(rows[:, X + C : X + 2 * C]).max(0))
    half = guards.data_range(train, MpcGuard(rate_quantile=0.5))
    assert np.all(half.rate_C < rng.rate_C)
    bounds = guards.stick_bounds(rng, MpcGuard(sticks="data"))
    np.testing.assert_allclose(bounds.lo, np.maximum(-1.0, rows[:, X : X + C].min(0)), rtol=1e-6)
    assert bounds.rate is None and guards.stick_bounds(rng, MpcGuard()) is None


def _model(prep):
    base = linear.fit(prep, model="quadratic-lag")
    return Model(params=base, name="quadratic-lag", rate_hz=prep.rate_hz, window_len=prep.num_lags + 1,
                 controls=tuple(prep.control_names), predict_window=linear.predict_window)


def test_clamped_model_is_the_model_inside_the_data_and_saturates_outside(prep):
    model = _model(prep)
    train = prep.splits["train"]
    rng = guards.data_range(train)
    guarded = guards.clamped(model, rng)
    win = features.window(train.xy, train.index[:200], train.num_lags)
    np.testing.assert_array_equal(np.asarray(guarded.predict(win)), np.asarray(model.predict(win)))
    far = win.at[:, -1, features.X_SIZE + len(prep.control_names)].add(1e3)  # a stick rate far beyond the data
    clipped = jnp.clip(far, rng.lo_F, rng.hi_F)
    np.testing.assert_array_equal(np.asarray(guarded.predict(far)), np.asarray(model.predict(clipped)))
    assert not np.allclose(np.asarray(model.predict(far)), np.asarray(model.predict(clipped)))


def test_a_guard_without_the_models_data_is_a_named_error(prep):
    with pytest.raises(HelijaxError, match="an MPC guard needs the model's training data"):
        guards.guarded(_model(prep), None, MpcGuard(stick_rate=True))
    model = _model(prep)
    assert guards.guarded(model, None, MpcGuard()) == (model, None)
    with pytest.raises(HelijaxError, match='^config: sticks = "wide": must be one of box, data$'):
        MpcGuard(sticks="wide").validate()


def test_a_rate_guarded_controller_flies_within_the_data_rate(tmp_path):
    data = tmp_path / "data"
    save_dataset(simulate(PRESETS["tiny"], seed=0, progress=False), data)
    assert main(["fit", "quadratic-lag", "--data", str(data), "--out", str(tmp_path / "ql"), "--quiet"]) == 0
    model = helijax.load_model(tmp_path / "ql")
    prepared = prepare_data(data, 50.0, 0.5, 0)
    guard = MpcGuard(stick_rate=True, rate_quantile=0.5)
    rng = guards.data_range(prepared.splits["train"], guard)
    config = dataclasses.replace(configs.tiny().mpc, guard=guard, baselines=())
    block, flights = mpc.evaluate_models({"ql": model}, config, ranges={"ql": rng})
    fl = flights["ql"]
    u_prev = np.concatenate([np.broadcast_to(block["u_trim"], (fl.sticks.shape[0], 1, 4)), fl.sticks[:, :-1]], 1)
    assert np.all(np.abs(fl.sticks - u_prev) <= rng.rate_C * fl.dt + 1e-5)
    assert block["rows"]["ql"]["outside_data"]["rate_outside_share"] == [0.0] * fl.sticks.shape[0]
    plain, free = mpc.evaluate_models({"ql": model}, dataclasses.replace(config, guard=MpcGuard()))
    u_prev = np.concatenate([np.broadcast_to(plain["u_trim"], (fl.sticks.shape[0], 1, 4)),
                             free["ql"].sticks[:, :-1]], 1)
    assert np.max(np.abs(free["ql"].sticks - u_prev) / (rng.rate_C * fl.dt)) > 1.5  # unguarded, it goes past it


def test_stick_rates_difference_from_the_trim_sticks_and_count_steps_outside_the_data(prep):
    rng = guards.data_range(prep.splits["train"])
    top = diagnosis.data_rate(rng)
    C = rng.num_controls
    trim = np.zeros(C)
    sticks = np.zeros((1, 10, C))
    sticks[0, 5:, 0] = 2.0 * top[0] * DT  # one jump at step 5 of twice the data's largest rate
    np.testing.assert_allclose(diagnosis.stick_rates(sticks, trim, DT)[0, :, 0],
                               [0, 0, 0, 0, 0, 2 * top[0], 0, 0, 0, 0], rtol=1e-9, atol=1e-9)
    alive = np.ones((1, 11), bool)
    fl = closed_loop.Flights(states=np.zeros((1, 11, 13)), sticks=sticks, alive=alive, plan_cost=np.zeros((1, 2)),
                             track=None, dt=DT, wall_s=0.0)
    out = diagnosis.outside_data(fl, trim, rng)
    assert out["rate_outside_share"] == [pytest.approx(0.1)] and out["max_abs_rate"][0][0] == pytest.approx(2 * top[0])
    alive[0, 4:] = False  # lost before the jump: only the steps flown inside count
    assert diagnosis.outside_data(fl, trim, rng)["rate_outside_share"] == [0.0]


def test_f_along_a_flight_reads_the_windows_the_model_would(prep):
    model = _model(prep)
    part = prep.splits["test"]
    xy = np.asarray(part.xy[0])
    v, w, u = xy[:60, 0:3], xy[:60, 3:6], xy[:60, features.X_SIZE : features.X_SIZE + 4]
    q = np.tile([1.0, 0.0, 0.0, 0.0], (60, 1))
    states = np.concatenate([np.zeros((60, 3)), q, v, w], axis=1)
    t, f_hat, f_true = diagnosis.f_along(model, states, u[:59], DT)
    W = model.window_len
    assert t.shape == (59 - W + 1,) and t[0] == pytest.approx((W - 1) * DT)
    i = 30
    direct = model.predict(model.window(v[i - W : i + 1], w[i - W : i + 1], u[i - W : i + 1]))
    np.testing.assert_allclose(f_hat[i - W + 1], np.asarray(direct), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(f_true[i - W + 1, 3:], (w[i + 1] - w[i - 1]) / (2 * DT), rtol=1e-4, atol=1e-4)


def test_the_diagnosis_experiment_writes_its_figure_and_figures(tmp_path):
    data = tmp_path / "data"
    save_dataset(simulate(PRESETS["tiny"], seed=0, progress=False), data)
    assert main(["fit", "quadratic-lag", "--data", str(data), "--out", str(tmp_path / "ql"), "--quiet"]) == 0
    out = tmp_path / "diag"
    assert mpc_diagnosis.main([str(tmp_path / "ql"), "--config", "tiny", "--out", str(out), "--quiet"]) == 0
    got = json.loads((out / "diagnosis.json").read_text())
    row = got["rows"]["ql"]
    assert len(row["f_rms"]) == 6 and 0.0 <= np.mean(row["outside_data"]["rate_outside_share"]) <= 1.0
    assert (out / "mpc_diagnosis.png").stat().st_size > 10_000
    assert mpc_diagnosis.main([str(tmp_path / "ql"), "--config", "tiny", "--out", str(out), "--quiet"]) == 2


def test_a_guard_for_a_run_whose_data_is_gone_says_how_to_fly_without_it(tmp_path, capsys):
    data = tmp_path / "data"
    save_dataset(simulate(PRESETS["tiny"], seed=0, progress=False), data)
    assert main(["fit", "linear-accel", "--data", str(data), "--out", str(tmp_path / "la"), "--quiet"]) == 0
    shutil.rmtree(data)
    capsys.readouterr()
    assert main(["mpc", str(tmp_path / "la"), "--config", "tiny", "--guard", "rate", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the MPC guard needs the data the run was fitted on" in err[0]
    assert err[0].endswith("pass --guard none to fly without it")
    assert main(["mpc", str(tmp_path / "la"), "--config", "tiny", "--guard", "none", "rate", "--quiet"]) == 2
    assert "--guard none cannot be combined with rate" in capsys.readouterr().err


def test_a_faster_replan_keeps_the_adam_steps_per_second():
    solver = configs.MpcSolver()  # 10 steps per solve at 10 Hz
    fast = solver.at_rate(50.0)
    assert (fast.replan_hz, fast.iterations, fast.first_iterations) == (50.0, 2, solver.first_iterations)
    assert solver.at_rate(25.0).iterations == 4
    assert solver.at_rate(1000.0).iterations == 1  # never below one step
    assert solver.at_rate(50.0, iterations=3).iterations == 3
    assert solver.at_rate(10.0) == solver
    with pytest.raises(HelijaxError, match="replanning rate"):
        solver.at_rate(0.0)


def _mpc_args(*extra):
    from helijax.cli import build_parser

    return build_parser().parse_args(["mpc", "run", *extra])


def test_the_mpc_command_scales_iterations_and_keeps_the_configs_rate_quantile():
    from helijax.commands import mpc as mpc_command

    default = configs.get("paper").mpc_full
    fast = mpc_command.mpc_config(_mpc_args("--replan-hz", "50"))
    assert (fast.solver.replan_hz, fast.solver.iterations) == (50.0, 2)
    assert mpc_command.mpc_config(_mpc_args("--replan-hz", "50", "--iterations", "1")).solver.iterations == 1
    rate = mpc_command.mpc_config(_mpc_args("--guard", "rate")).guard
    assert rate.stick_rate and rate.rate_quantile == default.guard.rate_quantile == 0.99
    largest = mpc_command.mpc_config(_mpc_args("--guard", "rate", "--rate-quantile", "1")).guard
    assert largest.rate_quantile == 1.0
    with pytest.raises(HelijaxError, match=r"^config: guard.rate_quantile = 1.5: must be a number in \(0, 1\]$"):
        mpc_command.mpc_config(_mpc_args("--rate-quantile", "1.5"))
