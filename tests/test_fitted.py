"""A fitted run as a controller-ready model: load, predict, step, rollout, grad, jit/vmap, export, and the CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import helijax
from helijax import evaluation, features, rollout
from helijax.cli import main
from helijax.commands.common import prepare_data
from helijax.configs import Envelope, RolloutConfig
from helijax.data.dataset import save_dataset
from helijax.models import predict_split

from helpers import tree_digest


@pytest.fixture(scope="module")
def fitted(toy_parts, tmp_path_factory):
    root = tmp_path_factory.mktemp("fitted")
    data = root / "data"
    save_dataset(toy_parts, data)
    out = {}
    for name, extra in (("linear-lag", []), ("relu-net", ["--recipe", "tiny", "--hidden-units", "8", "--steps", "50",
                                                          "--quiet"])):
        assert main(["fit", name, "--data", str(data), "--out", str(root / name), *extra]) == 0
        out[name] = root / name
    return data, out


@pytest.fixture(scope="module")
def test_split(fitted):
    data, _ = fitted
    return prepare_data(data, 50.0, 0.5, 0).splits["test"]


@pytest.mark.parametrize("name", ["linear-lag", "relu-net"])
def test_predict_equals_the_evaluated_predictions(fitted, test_split, name, tmp_path):
    data, runs = fitted
    model = helijax.load_model(runs[name])
    assert (model.name, model.rate_hz, model.window_len) == (name, 50.0, 26)
    assert model.controls == ("aileron", "elevator", "rudder", "collective")
    assert main(["evaluate", str(runs[name]), "--data", str(data), "--out", str(tmp_path / "e")]) == 0
    evaluated = json.loads((tmp_path / "e" / "metrics.json").read_text())[name]["rms"]
    win = features.window(test_split.xy, test_split.index, test_split.num_lags)  # the whole split, one call
    f = np.asarray(features.at_index(test_split.f, test_split.index))
    rms = np.sqrt(np.mean((np.asarray(jax.jit(model.predict)(win)) - f) ** 2, axis=0))
    np.testing.assert_allclose(rms, [evaluated[c] for c in ("fv_x", "fv_y", "fv_z", "fw_x", "fw_y", "fw_z")],
                               rtol=1e-4, atol=1e-6)
    # one window at a time agrees with the batched call (float32 rounding of a different matmul blocking only)
    want = predict_split(model.predict_window, model.params, test_split)
    np.testing.assert_allclose(np.asarray(model.predict(win[3])), want[3], rtol=1e-4, atol=5e-4)


def test_step_and_rollout_equal_the_rollout_module(fitted, test_split):
    model = helijax.load_model(fitted[1]["relu-net"])
    starts = features.rollout_starts(test_split.parts.length, test_split.num_lags, 30, 50)[:5]
    s0, win0, y_next, _ = rollout.rollout_inputs(test_split, starts, 30)
    want, alive = rollout.run_rollouts(model.predict_window, model.params, s0, win0, y_next, model.dt,
                                       Envelope(60.0, 20.0))
    assert bool(np.all(alive))
    u = np.asarray(test_split.parts.u)[starts[:, :1], starts[:, 1:2] + 1 + np.arange(30)[None]]
    got = jax.vmap(model.rollout)(s0, win0, jnp.asarray(u))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want)[:, 1:], rtol=1e-5, atol=1e-5)
    s1, w1 = jax.jit(model.step)(s0[0], win0[0], jnp.asarray(u[0, 0]))
    np.testing.assert_allclose(np.asarray(s1), np.asarray(want)[0, 1], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(w1[-1, features.X_SIZE:]), np.asarray(y_next[0, 0]), rtol=1e-5, atol=1e-6)


def test_gradient_of_a_rollout_cost_through_controls_and_parameters(fitted, test_split):
    model = helijax.load_model(fitted[1]["relu-net"])
    s0, win0, _, _ = rollout.rollout_inputs(test_split, test_split.index[:1] * 0 + [[0, 25]], 20)
    u = jnp.zeros((20, model.num_controls))

    def cost(u_TxC, m):
        states = m.rollout(s0[0], win0[0], u_TxC)
        return jnp.sum(states[:, 7:10] ** 2) + jnp.sum(states[:, :3] ** 2)

    g_u = jax.grad(cost)(u, model)
    assert g_u.shape == u.shape and bool(jnp.all(jnp.isfinite(g_u))) and float(jnp.abs(g_u).max()) > 0
    g_m = jax.grad(cost, argnums=1)(u, model)
    assert isinstance(g_m, helijax.Model)
    leaves = jax.tree.leaves(g_m.params)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves) and max(float(jnp.abs(x).max()) for x in leaves) > 0


def test_window_from_logged_samples(fitted, test_split):
    model = helijax.load_model(fitted[1]["linear-lag"])
    parts = test_split.parts
    t = 60
    win = model.window(parts.v[0, t - 26 : t + 1], parts.w[0, t - 26 : t + 1], parts.u[0, t - 26 : t + 1])
    want = features.window(test_split.xy, np.array([[0, t]]), test_split.num_lags)[0]
    np.testing.assert_allclose(np.asarray(win), np.asarray(want), rtol=1e-6, atol=1e-6)
    with pytest.raises(helijax.errors.HelijaxError, match="needs 26 samples"):
        model.window(parts.v[0, :5], parts.w[0, :5], parts.u[0, :5])


def test_export_round_trip_equals_the_model(fitted, test_split, tmp_path):
    model = helijax.load_model(fitted[1]["relu-net"])
    path = helijax.export(model, tmp_path / "relu.hjx")
    exported = helijax.load_exported(path)
    assert exported.meta["window_len"] == 26 and exported.meta["controls"] == list(model.controls)
    for batch in (1, 7):
        win = features.window(test_split.xy, test_split.index[:batch], test_split.num_lags)
        np.testing.assert_allclose(np.asarray(exported.predict(win)), np.asarray(model.predict(win)), atol=1e-6)
        s0, win0, _, _ = rollout.rollout_inputs(test_split, np.asarray(test_split.index[:batch]), 1)
        u = jnp.asarray(test_split.parts.u[np.asarray(test_split.index[:batch, 0]), 30])
        s_e, w_e = exported.step(s0, win0, u)
        s_m, w_m = jax.vmap(model.step)(s0, win0, u)
        np.testing.assert_allclose(np.asarray(s_e), np.asarray(s_m), atol=1e-6)
        np.testing.assert_allclose(np.asarray(w_e), np.asarray(w_m), atol=1e-6)


def test_cli_export_and_rollout(fitted, tmp_path, capsys):
    data, runs = fitted
    out = tmp_path / "m.hjx"
    assert main(["export", str(runs["relu-net"]), "--out", str(out)]) == 0
    assert main(["export", str(runs["relu-net"]), "--out", str(out)]) == 2  # exists: needs --overwrite
    assert main(["export", str(runs["relu-net"]), "--out", str(out), "--overwrite"]) == 0
    foreign = tmp_path / "notes.txt"
    foreign.write_text("mine")
    assert main(["export", str(runs["relu-net"]), "--out", str(foreign), "--overwrite"]) == 2
    assert foreign.read_text() == "mine"
    capsys.readouterr()
    ro = tmp_path / "ro"
    assert main(["rollout", str(runs["linear-lag"]), str(runs["relu-net"]), "--data", str(data), "--out", str(ro),
                 "--seconds", "1"]) == 0
    table = capsys.readouterr().out
    assert "ReLU Network" in table and "Linear Lag" in table and "att @1s" in table
    result = json.loads((ro / "rollout.json").read_text())
    assert set(result["models"]) == {"linear-lag", "relu-net"} and (ro / "rollout.png").stat().st_size > 10_000
    block = result["models"]["linear-lag"]
    prepared = prepare_data(data, 50.0, 0.5, 0)
    want = evaluation.rollout_metrics(rollout.rollout_parts(helijax.load_model(runs["linear-lag"]).predict_window,
                                                            helijax.load_model(runs["linear-lag"]).params,
                                                            prepared.splits["test"], result_config(result)),
                                      prepared.maneuver_names, result_config(result))
    assert block["horizons"]["1"]["v"] == pytest.approx(want["horizons"]["1"]["v"], rel=1e-9)
    before = tree_digest(ro)
    assert main(["rollout", str(runs["linear-lag"]), "--data", str(data), "--out", str(ro)]) == 2
    assert tree_digest(ro) == before


def result_config(result, model="linear-lag"):
    """rollout.json's settings; the envelope is each run's own (recorded at its fit), beside its scores."""
    c = result["config"]
    return RolloutConfig(horizon_s=c["horizon_s"], start_stride_s=c["start_stride_s"],
                         report_horizons_s=tuple(c["report_horizons_s"]), curve_every_s=c["curve_every_s"],
                         envelope=Envelope(**result["models"][model]["divergence"]["envelope"]))


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"helijax {helijax.__version__}"
