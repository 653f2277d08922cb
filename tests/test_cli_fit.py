"""`helijax fit` + `helijax evaluate` round trip on a tiny toy data set, and their one-line errors."""

import json

import numpy as np
import pytest

from helijax import evaluation, models, training
from helijax import runs as run_files
from helijax.cli import main
from helijax.commands.common import prepare_data
from helijax.data.dataset import save_dataset


@pytest.fixture(scope="module")
def data_dir(toy_parts, tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "data"
    save_dataset(toy_parts, path)
    return path


@pytest.fixture(scope="module")
def runs(data_dir):
    out = {}
    for model in ("linear-accel", "linear-lag"):
        run = data_dir.parent / model
        assert main(["fit", model, "--data", str(data_dir), "--out", str(run)]) == 0
        out[model] = run
    return out


def test_fit_writes_run_and_params_load(runs, data_dir):
    meta = json.loads((runs["linear-lag"] / "model.json").read_text())
    assert meta["model"] == "linear-lag" and len(meta["data"]["sha256"]) == 64
    assert {k: meta["prepare"][k] for k in ("rate_hz", "horizon_s", "seed")} == {"rate_hz": 50.0, "horizon_s": 0.5,
                                                                                 "seed": 0}
    assert meta["config"]["ridge"] is None and len(meta["description"]["info"]["ridge"]) == 6
    assert meta["window_len"] == 26 and meta["controls"][0] == "aileron"
    _, loaded, _ = run_files.load_run(runs["linear-lag"])
    prepared = prepare_data(data_dir, 50.0, 0.5, 0)
    fresh, _ = training.fit("linear-lag", prepared)
    np.testing.assert_allclose(loaded.coef, fresh.coef, rtol=1e-12)
    assert meta["fit"]["n_train_examples"] == prepared.splits["train"].num_examples


def test_evaluate_writes_metrics_matching_the_library(runs, data_dir, tmp_path, capsys):
    rc = main(["evaluate", str(runs["linear-accel"]), str(runs["linear-lag"]), "--data", str(data_dir),
               "--out", str(tmp_path)])
    assert rc == 0
    one = json.loads((runs["linear-lag"] / "metrics.json").read_text())
    assert list(one) == ["linear-lag"]
    entry = one["linear-lag"]
    assert entry["split"] == "test" and set(entry["rms"]) >= {"fv_z", "overall"}
    assert entry["n_examples"] > 0 and all("overall" in v for v in entry["per_maneuver"].values())
    spec = models.get("linear-lag")
    want = evaluation.evaluate_model(spec, run_files.load_run(runs["linear-lag"])[1],
                                     prepare_data(data_dir, 50.0, 0.5, 0))
    assert entry["rms"]["fv_z"] == pytest.approx(want["rms"]["fv_z"], rel=1e-6)
    both = json.loads((tmp_path / "metrics.json").read_text())
    assert set(both) == {"linear-accel", "linear-lag"}
    assert both["linear-accel"]["improvement_pct"]["overall"] == 0.0
    assert both["linear-lag"]["improvement_pct"]["fv_z"] == pytest.approx(
        100 * (1 - both["linear-lag"]["rms"]["fv_z"] / both["linear-accel"]["rms"]["fv_z"]))
    assert "| **all** |" in (tmp_path / "metrics.md").read_text()
    assert (runs["linear-lag"] / "metrics.md").is_file()
    assert "rollout" not in entry  # the toy's 4 s parts hold no 5 s free run: said, and scored one step only
    assert "no rollouts" in capsys.readouterr().err


def test_evaluate_scores_free_runs_beside_one_step(runs, data_dir, tmp_path, capsys):
    """With rollouts that fit the toy's parts, every entry gets its free-run block, the same as the library's,
    and metrics.md shows one step (all six, f_v alone) and free run side by side."""
    rc = main(["evaluate", str(runs["linear-accel"]), str(runs["linear-lag"]), "--data", str(data_dir),
               "--out", str(tmp_path), "--rollout-seconds", "1"])
    assert rc == 0
    both = json.loads((tmp_path / "metrics.json").read_text())
    ro = both["linear-lag"]["rollout"]
    assert set(ro["horizons"]) == {"0.5", "1"} and ro["num_rollouts"] > 0
    spec, params, _ = run_files.load_run(runs["linear-lag"])
    want = evaluation.evaluate_model_rollouts(spec, params, prepare_data(data_dir, 50.0, 0.5, 0), "test",
                                              evaluation.rollout_config(1.0))
    assert ro["horizons"]["1"]["attitude"] == pytest.approx(want["horizons"]["1"]["attitude"], rel=1e-6)
    assert both["linear-accel"]["mean_improvement_pct"] == {"all_six": 0.0, "f_v": 0.0}
    md = (tmp_path / "metrics.md").read_text()
    assert "vs Linear Accel, f_v | @0.5 s: pos [m] / v [m/s] / att [°] | @1 s:" in md
    assert "free run pos / v / att at 0.5 s" in capsys.readouterr().out


def _error(argv, capsys):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    return err


def test_unknown_model_is_one_line_error(data_dir, tmp_path, capsys):
    err = _error(["fit", "linear-nope", "--data", str(data_dir), "--out", str(tmp_path / "r")], capsys)
    assert "unknown model 'linear-nope'" in err and "quadratic-lag" in err


def test_evaluate_no_rollouts_scores_one_step_only_and_the_same(runs, data_dir, tmp_path):
    with_rollouts, without = tmp_path / "with", tmp_path / "without"
    argv = ["evaluate", str(runs["linear-lag"]), "--data", str(data_dir), "--rollout-seconds", "1", "--out"]
    assert main([*argv, str(with_rollouts)]) == 0 and main([*argv, str(without), "--no-rollouts"]) == 0
    a = json.loads((with_rollouts / "metrics.json").read_text())["linear-lag"]
    b = json.loads((without / "metrics.json").read_text())["linear-lag"]
    assert a["rollout"]["num_rollouts"] > 0 and b.get("rollout") is None
    assert b["rms"] == a["rms"]  # the one-step scores do not depend on the free runs
    assert "@0.5 s" not in (without / "metrics.md").read_text()


def test_fit_relu_net_ms_heads_only_keeps_its_base_and_never_ends_worse(data_dir, tmp_path):
    tiny = ["--data", str(data_dir), "--recipe", "tiny", "--hidden-units", "8", "--steps", "100", "--quiet"]
    assert main(["fit", "relu-net-ms", "--out", str(tmp_path / "ms"), *tiny, "--ms-curriculum", "5", "--ms-steps",
                 "10", "--ms-batch-size", "4", "--set", "multistep.training=block"]) == 0
    assert main(["fit", "relu-net", "--out", str(tmp_path / "one"), *tiny]) == 0
    meta = json.loads((tmp_path / "ms" / "model.json").read_text())
    assert meta["model"] == "relu-net-ms" and meta["config"]["multistep"]["curriculum"] == [5]
    # the fine-tune's validation score is relative to its one-step start (1), which is kept unless beaten
    assert meta["fit"]["best_val"][0] <= 1.0
    _, tuned, _ = run_files.load_run(tmp_path / "ms")
    _, plain, _ = run_files.load_run(tmp_path / "one")
    np.testing.assert_array_equal(np.asarray(tuned["base"].coef), np.asarray(plain["base"].coef))  # only η moves


def test_missing_run_is_one_line_error(data_dir, tmp_path, capsys):
    assert "no such run directory" in _error(["evaluate", str(tmp_path / "none"), "--data", str(data_dir)], capsys)
    (tmp_path / "empty").mkdir()
    assert "model.json: missing" in _error(["evaluate", str(tmp_path / "empty"), "--data", str(data_dir)], capsys)


def test_mismatched_data_is_refused_unless_allowed(runs, toy_parts, tmp_path, capsys):
    other = tmp_path / "other"
    save_dataset(toy_parts.select(np.arange(10)), other)  # different data, same format
    err = _error(["evaluate", str(runs["linear-accel"]), "--data", str(other)], capsys)
    assert "is not the data" in err and "--allow-other-data" in err
    assert main(["evaluate", str(runs["linear-accel"]), "--data", str(other), "--allow-other-data"]) == 0
