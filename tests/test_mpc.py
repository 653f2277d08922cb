"""MPC in the loop: the plant holds trim, references are what they say, the controller's gradient is right,
and `helijax mpc` on the tiny task really flies the simulator better than the zero-stick baseline."""

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import helijax
from helijax import configs, dynamics, mpc, rotations
from helijax.cli import main
from helijax.data import save_dataset
from helijax.fitted import Model
from helijax.models import relu
from helijax.mpc import closed_loop, controller, plant, tasks
from helijax.sim import PRESETS, simulate

from helpers import tree_digest

TINY = configs.tiny().mpc


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """linear-accel and quadratic-lag fitted (closed form, seconds) on the simulator's tiny preset."""
    root = tmp_path_factory.mktemp("mpc")
    data = root / "data"
    save_dataset(simulate(PRESETS["tiny"], seed=0, progress=False), data)
    out = {}
    for name in ("linear-accel", "quadratic-lag"):
        assert main(["fit", name, "--data", str(data), "--out", str(root / name), "--quiet"]) == 0
        out[name] = str(root / name)
    return out


@pytest.fixture(scope="module")
def flown(fitted, tmp_path_factory):
    """`helijax mpc` on the tiny config's task, written to a fresh directory."""
    out = tmp_path_factory.mktemp("flown") / "mpc"
    assert main(["mpc", *fitted.values(), "--config", "tiny", "--out", str(out), "--quiet"]) == 0
    return out


# ----------------------------------------------------------------------------- the plant adapter

REF_SAMPLES, REF_RATE, REF_WARMUP = 66, 50.0, 0.5  # the tiny task's reference shape: one compile for every test


def _zero_noise(intervals: int):
    return jax.tree.map(lambda a: jnp.zeros_like(a[0]), plant.draw_noise(jax.random.PRNGKey(0), 1, intervals))


def test_plant_at_trim_with_trim_sticks_stays_at_trim():
    """Calm air, no vibration: the exact hover trim is a fixed point of one second of control intervals."""
    vp = plant.quiet(plant.vehicle_params())
    pl, u_trim, roll = plant.hover_trim(vp)
    # the simulator's documented hover trim (data_specs/simulator.md)
    np.testing.assert_allclose(np.asarray(u_trim), [0.017, 0.0, 0.0, 0.236], atol=2e-3)
    assert abs(np.degrees(float(roll)) - 9.0) < 0.2
    tm = plant.timing(50.0)
    nz = _zero_noise(tm.intervals)
    fly = jax.jit(lambda p: jax.lax.fori_loop(0, 50, lambda _, x: plant.step(x, u_trim, nz, vp, tm), p))
    end = fly(pl)
    s0, s1 = np.asarray(plant.truth(pl)), np.asarray(plant.truth(end))
    r, q, v, w = dynamics.split_state(s1)
    assert np.linalg.norm(r - s0[:3]) < 0.01  # m after 1 s: ṙ = 0 at trim
    assert np.linalg.norm(v) < 0.01 and np.linalg.norm(w) < 0.01  # m/s, rad/s
    assert np.degrees(float(rotations.angle_between(jnp.asarray(q), jnp.asarray(s0[3:7])))) < 0.05
    # the onboard filter (white noise zero, the turn-on biases drawn and still settling) stays near the truth
    est = np.asarray(plant.observe(end))
    assert np.linalg.norm(est[:3] - s1[:3]) < 0.1 and np.linalg.norm(est[7:10] - s1[7:10]) < 0.3
    assert int(end.n) == 100  # log intervals flown: 50 control steps of two


def test_controller_sees_the_filter_estimate_not_the_truth():
    """In gusts with the sensors' noise, observe() is the EKF's estimate: close to, but not, the true state."""
    vp = plant.vehicle_params()
    pl, u_trim, _ = plant.hover_trim(vp)
    pl = plant.start(pl.y, jax.random.PRNGKey(2), vp, gust_scale=1.0)
    tm = plant.timing(50.0)
    noise = plant.draw_noise(jax.random.PRNGKey(3), 25, tm.intervals)
    end = jax.jit(lambda p: jax.lax.scan(lambda x, nz: (plant.step(x, u_trim, nz, vp, tm), None), p, noise)[0])(pl)
    est, true = np.asarray(plant.observe(end)), np.asarray(plant.truth(end))
    assert 1e-4 < np.linalg.norm(est[:3] - true[:3]) < 0.2  # m: vision-aided position
    assert np.degrees(float(rotations.angle_between(jnp.asarray(est[3:7]), jnp.asarray(true[3:7])))) < 2.0


def test_plant_start_keeps_its_state_and_gusts_scale_linearly():
    vp = plant.vehicle_params()
    pl, _, _ = plant.hover_trim(vp)
    key = jax.random.PRNGKey(3)
    a = plant.start(pl.y, key, vp, gust_scale=1.0)
    b = plant.start(pl.y, key, vp, gust_scale=2.0)
    np.testing.assert_array_equal(np.asarray(plant.truth(a)), np.asarray(pl.y.s))
    np.testing.assert_allclose(np.asarray(b.wind), 2.0 * np.asarray(a.wind), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(plant.observe(a))[:10], np.asarray(pl.y.s)[:10], atol=1e-6)


# ----------------------------------------------------------------------------- references


def _tracks(task, seed=0, seeds=2):
    vp = plant.vehicle_params()
    return tasks.task_tracks([task], [jax.random.PRNGKey(seed)], seeds, REF_SAMPLES, REF_RATE, REF_WARMUP, vp)


def test_hold_reference_is_flown_so_its_parts_agree():
    """A flown reference is one trajectory: its velocity is its position's derivative, its rates its attitude's,
    and the flight starts on its first sample (hidden states included)."""
    tr, y0 = _tracks(configs.MpcTask("h", "hold"))
    assert tr.r.shape == (2, REF_SAMPLES, 3)
    dt = 1.0 / REF_RATE
    r, v, q, w = (np.asarray(a, np.float64) for a in (tr.r, tr.v, tr.q, tr.w))
    np.testing.assert_allclose((r[:, 2:] - r[:, :-2]) / (2 * dt), v[:, 1:-1], atol=0.05)  # m/s
    q_dot = (q[:, 2:] - q[:, :-2]) / (2 * dt)
    w_fd = 2.0 * np.asarray(rotations.multiply(rotations.conjugate(jnp.asarray(q[:, 1:-1])), jnp.asarray(q_dot)))
    np.testing.assert_allclose(w_fd[..., 1:], w[:, 1:-1], atol=0.05)  # rad/s
    np.testing.assert_allclose(np.asarray(y0.s[:, :3]), r[:, 0], atol=1e-5)
    assert np.all((-r[:, 0, 2] >= 30.0) & (-r[:, 0, 2] <= 45.0))  # the generator's start altitudes
    assert np.linalg.norm(r[:, -1] - r[:, 0], axis=-1).max() < 2.0  # m: a hold, not a maneuver


def test_flips_reference_turns_the_body_over():
    """A flown flip reference: pitch rate of several rad/s and the attitude far from upright at some sample."""
    task = dataclasses.replace(configs.MPC_FLIPS, prm_ranges=configs.MPC_FLIPS.prm_ranges + ((10, 0.0, 0.0),))
    tr, _ = _tracks(task, seed=1)
    w = np.asarray(tr.w[0])
    # the first flip of the draw starts at t = 0 (offset 0): 1.3 s hold most of a 1.8–2.2 s flip
    assert np.abs(w[:, 1]).max() > 3.0  # rad/s about the pitch axis
    tilt = np.degrees([float(rotations.angle_between(tr.q[0, k], tr.q[0, 0])) for k in range(REF_SAMPLES)])
    assert tilt.max() > 90.0


def test_unknown_reference_is_refused():
    with pytest.raises(helijax.errors.HelijaxError, match="unknown reference"):
        tasks.check_task(configs.MpcTask("x", "barrel_roll"))
    with pytest.raises(helijax.errors.HelijaxError, match="uniform range"):
        tasks.check_task(configs.MpcTask("x", "flips", prm_ranges=((40, 0.0, 1.0),)))


# ----------------------------------------------------------------------------- the controller


def test_gradient_of_a_20_step_cost_through_the_rollout_is_finite_and_right(fitted):
    model = helijax.load_model(fitted["quadratic-lag"])
    dyn = controller.LearnedDynamics(model)
    vp = plant.vehicle_params()
    _, u_trim, _ = plant.hover_trim(vp)
    # a flip reference (the flips test's shape: one compiled reference), the first 21 samples used
    task = dataclasses.replace(configs.MPC_FLIPS, prm_ranges=configs.MPC_FLIPS.prm_ranges + ((10, 0.0, 0.0),))
    tracks_, y0 = _tracks(task, seed=1)
    tr = jax.tree.map(lambda a: a[0, :21], tracks_)
    s0 = y0.s[0]
    ctx = dyn.init_context(s0, u_trim, None)
    ref = jax.tree.map(lambda a: a[1:], tr)
    u = jnp.tile(u_trim, (20, 1)) + 0.05 * jax.random.normal(jax.random.PRNGKey(4), (20, 4))

    def cost(u_TxC):
        return controller.plan_cost(dyn, ctx, s0, u_TxC, u_trim, u_trim, ref, model.dt, TINY.cost)

    g = np.asarray(jax.jit(jax.grad(cost))(u))
    assert g.shape == (20, 4) and np.all(np.isfinite(g)) and np.abs(g).max() > 0
    # a central difference along a random direction (Richardson-extrapolated: its O(h²) term cancels)
    # agrees with the gradient
    d = jax.random.normal(jax.random.PRNGKey(5), u.shape)
    j = jax.jit(cost)
    central = lambda h: (float(j(u + h * d)) - float(j(u - h * d))) / (2 * h)  # noqa: E731
    fd = (4.0 * central(5e-4) - central(1e-3)) / 3.0
    assert fd == pytest.approx(float(np.sum(g * np.asarray(d))), rel=0.02)
    # causal timing: the plan's control k moves the predicted states from sample k + 1 on, never before
    jac = np.asarray(jax.jit(jax.jacfwd(lambda uu: dyn.rollout(ctx, s0, uu)))(u))  # [T, 13, T, C]
    reach = np.abs(jac).max(axis=(1, 3))  # [state sample, control]
    assert np.all(np.triu(reach, k=1) == 0.0)
    assert np.all(np.diag(reach) > 0.0)


def test_controller_relu_net_in_bf16_matches_the_model_and_its_gradient(fitted):
    """The controller's relu-net (bf16 operands, stored Wᵀ, custom reverse pass) is relu-net's f and ∂f/∂window."""
    base = helijax.load_model(fitted["quadratic-lag"]).params
    base = dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32))
    k = jax.random.split(jax.random.PRNGKey(7), 4)
    win_ExWxF = jax.random.normal(k[0], (8, 26, 15))
    heads = relu.init_exemplar(k[1], win_ExWxF.reshape(8, -1), 16, unit_gain=True)
    heads = dict(heads, w=jax.random.normal(k[2], heads["w"].shape), b=jax.random.normal(k[3], heads["b"].shape))
    model = Model(params={"base": base, "heads": heads}, name="relu-net", rate_hz=50.0, window_len=26,
                  controls=("a", "e", "r", "c"), predict_window=relu.predict_window)
    fast = controller.controller_model(model, "bfloat16")
    assert controller.controller_model(model, "float32") is model
    want, got = np.asarray(model.predict(win_ExWxF)), np.asarray(fast.predict(win_ExWxF))
    np.testing.assert_allclose(got, want, rtol=0.02, atol=0.02 * np.abs(want).max())
    loss = lambda m: lambda w: jnp.sum(jnp.sin(m.predict(w)))  # noqa: E731
    g_want, g_got = np.asarray(jax.grad(loss(model))(win_ExWxF)), np.asarray(jax.grad(loss(fast))(win_ExWxF))
    np.testing.assert_allclose(g_got, g_want, rtol=0.05, atol=0.05 * np.abs(g_want).max())


def test_envelope_catches_lost_flights():
    vp = plant.vehicle_params()
    pl, _, _ = plant.hover_trim(vp)
    env = configs.MpcEnvelope()
    r0, q0 = pl.y.s[:3], pl.y.s[3:7]
    assert bool(closed_loop.inside(pl, r0, q0, env, vp))
    assert not bool(closed_loop.inside(pl, r0 + jnp.array([0.0, 10.5, 0.0]), q0, env, vp))
    flipped = rotations.multiply(q0, rotations.from_axis_angle(jnp.array([1.0, 0.0, 0.0]), jnp.pi * 0.6))
    assert not bool(closed_loop.inside(pl, r0, flipped, env, vp))
    nan = pl.replace(y=pl.y.replace(s=pl.y.s.at[8].set(jnp.nan)))
    assert not bool(closed_loop.inside(nan, r0, q0, env, vp))


# ----------------------------------------------------------------------------- end to end


def test_mpc_beats_zero_stick_hover_on_the_tiny_task(flown):
    body = json.loads((flown / "mpc.json").read_text())
    rows = body["results"]["rows"]
    assert list(rows) == ["zero-stick", "trim-stick", "linear-accel", "quadratic-lag"]
    zero = rows["zero-stick"]["tasks"]["hover"]
    for name in ("linear-accel", "quadratic-lag"):
        s = rows[name]["tasks"]["hover"]
        assert s["flights"] == TINY.seeds and s["left_envelope"] == 0, name
        # zero collective drops ~2 m in the second; the controller holds its point to a fraction of that
        assert s["position_rms_m"][0] < 0.3 * zero["position_rms_m"][0], (name, s, zero)
        assert s["position_rms_m"][0] < 0.5, (name, s)
        # the interval is the Student-t interval of the flights' own costs (which differ between the seeds)
        per_flight = np.asarray(s["cost_per_flight"])
        assert len(per_flight) == TINY.seeds and np.ptp(per_flight) > 0
        assert s["cost"] == pytest.approx(mpc.evaluate.interval(per_flight, body["results"]["confidence"]))
        assert s["cost"][0] == pytest.approx(per_flight.mean()) and s["cost"][2] > s["cost"][0]
    assert rows["trim-stick"]["tasks"]["hover"]["effort_rms"] == pytest.approx(0.0, abs=1e-6)
    assert rows["trim-stick"]["solve_ms"] is None
    table = (flown / "mpc.md").read_text()
    assert "| quadratic-lag |" in table and "hover: pos RMS [m]" in table and "solve [ms]" in table
    assert os.path.getsize(flown / "mpc.png") > 10_000
    assert body["config"]["seeds"] == TINY.seeds and body["runs"]


def test_mpc_is_deterministic_from_its_seed(fitted):
    models = {"quadratic-lag": helijax.load_model(fitted["quadratic-lag"])}
    config = dataclasses.replace(TINY, baselines=())
    a, fa = mpc.evaluate_models(models, config, seed=0)
    b, fb = mpc.evaluate_models(models, config, seed=0)
    c, fc = mpc.evaluate_models(models, config, seed=1)
    np.testing.assert_array_equal(fa["quadratic-lag"].states, fb["quadratic-lag"].states)
    np.testing.assert_array_equal(fa["quadratic-lag"].sticks, fb["quadratic-lag"].sticks)
    assert not np.array_equal(fa["quadratic-lag"].states, fc["quadratic-lag"].states)
    assert a["rows"]["quadratic-lag"]["tasks"] == b["rows"]["quadratic-lag"]["tasks"]


def test_ideal_controller_is_a_ceiling_on_the_tiny_task(fitted):
    """The simulator as the controller's model (oracle hidden states) is at least as good as every model on every
    tracking metric of the tiny task (cost, position and attitude RMS, flights lost)."""
    models = {n: helijax.load_model(p) for n, p in fitted.items()}
    block, _ = mpc.evaluate_models(models, dataclasses.replace(TINY, baselines=()), seed=0, ideal=True)
    ideal = block["rows"][mpc.IDEAL]["tasks"]["hover"]
    for name in models:
        s = block["rows"][name]["tasks"]["hover"]
        for metric in ("cost", "position_rms_m", "attitude_rms_deg"):
            assert ideal[metric][0] <= s[metric][0], (name, metric, ideal[metric], s[metric])
        assert ideal["left_envelope"] <= s["left_envelope"]
    assert block["ranking"]["ideal_is_ceiling"]


def test_interval_is_the_student_t_interval_and_shift_moves_the_plan():
    m, lo, hi = mpc.evaluate.interval(np.array([1.0, 2.0, 3.0]), 0.95)
    # mean 2, s = 1, t(0.975, 2) = 4.303: half-width 4.303 / sqrt(3)
    assert m == 2.0 and hi - m == pytest.approx(4.3027 / np.sqrt(3.0), rel=1e-4) and m - lo == pytest.approx(hi - m)
    a = jnp.arange(12.0).reshape(6, 2)
    np.testing.assert_array_equal(np.asarray(controller.shift(a, 4)), [[8, 9], [10, 11], [10, 11], [10, 11],
                                                                       [10, 11], [10, 11]])


def test_replanning_at_10_hz_solves_every_fifth_step(fitted):
    models = {"quadratic-lag": helijax.load_model(fitted["quadratic-lag"])}
    config = dataclasses.replace(TINY, baselines=(), solver=dataclasses.replace(TINY.solver, replan_hz=10.0))
    block, fl = mpc.evaluate_models(models, config, seed=0)
    f = fl["quadratic-lag"]
    assert f.plan_cost.shape == (TINY.seeds, 10) and f.sticks.shape == (TINY.seeds, 50, 4)  # 1 s: 10 solves
    assert block["rows"]["quadratic-lag"]["tasks"]["hover"]["position_rms_m"][0] < 0.5
    with pytest.raises(helijax.errors.HelijaxError, match="must divide"):
        mpc.evaluate_models(models, dataclasses.replace(config, solver=dataclasses.replace(config.solver,
                                                                                           replan_hz=15.0)))


def test_out_refuses_foreign_directories_and_needs_overwrite(fitted, flown, tmp_path, capsys):
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "mine.txt").write_text("keep me")
    before = tree_digest(foreign)
    assert main(["mpc", fitted["quadratic-lag"], "--config", "tiny", "--out", str(foreign), "--quiet"]) == 2
    assert "not a helijax output" in capsys.readouterr().err and tree_digest(foreign) == before
    flown = shutil.copytree(flown, tmp_path / "flown")  # a copy: the module's fixture stays as the others read it
    before = tree_digest(flown)
    assert main(["mpc", fitted["quadratic-lag"], "--config", "tiny", "--out", str(flown), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err and tree_digest(flown) == before
    assert main(["mpc", fitted["quadratic-lag"], "--config", "tiny", "--out", str(flown), "--overwrite",
                 "--quiet"]) == 0
    assert list(json.loads((flown / "mpc.json").read_text())["results"]["rows"])[-1] == "quadratic-lag"


def test_mpc_flies_an_mlp_and_an_uncompressed_relu_net_with_the_seeds_asked(fitted, tmp_path):
    data = os.path.join(os.path.dirname(fitted["linear-accel"]), "data")
    mlp, relu_run = tmp_path / "mlp", tmp_path / "relu"
    assert main(["fit", "mlp", "--data", data, "--out", str(mlp), "--mlp-hidden", "16,16", "--mlp-steps", "200",
                 "--quiet"]) == 0
    assert main(["fit", "relu-net", "--data", data, "--out", str(relu_run), "--recipe", "tiny", "--hidden-units",
                 "8", "--steps", "100", "--quiet"]) == 0
    out = tmp_path / "mpc"
    assert main(["mpc", str(mlp), str(relu_run), "--config", "tiny", "--seeds", "3", "--relu-uncompressed",
                 "--no-ideal", "--out", str(out), "--quiet"]) == 0
    body = json.loads((out / "mpc.json").read_text())
    rows = body["results"]["rows"]
    # rows are named by run directory, and say which model flew
    assert {"mlp", "relu"} <= set(rows) and mpc.IDEAL not in rows and body["config"]["seeds"] == 3 != TINY.seeds
    assert rows["relu"]["model"] == "relu-net" and rows["mlp"]["model"] == "mlp"
    for name in ("mlp", "relu"):
        hover = rows[name]["tasks"]["hover"]
        assert hover["flights"] == 3 and len(hover["cost_per_flight"]) == 3 and np.isfinite(hover["cost"][0]), name
    assert body["config"]["relu_compressed"] is False


def test_rows_are_named_by_run_and_two_runs_of_one_name_by_their_parents():
    from helijax.commands.mpc import row_names
    assert row_names(["a/relu-deep", "b/mlp"]) == ["relu-deep", "mlp"]
    assert row_names(["x/a/relu-deep", "x/b/relu-deep/", "mlp"]) == ["a/relu-deep", "b/relu-deep", "mlp"]


def test_unknown_task_is_one_line_error(fitted, capsys):
    assert main(["mpc", fitted["linear-accel"], "--config", "tiny", "--task", "barrel-roll"]) == 2
    assert "unknown MPC task 'barrel-roll'" in capsys.readouterr().err
