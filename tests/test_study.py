"""End to end: `helijax reproduce` and the sweep scripts on a tiny data set, really run on the CPU."""

import dataclasses
import json
import os

import numpy as np
import pytest

from helijax import configs, report, runs, study, sweeps
from helijax.cli import main
from helijax.data import dataset

CI = configs.tiny()


@pytest.fixture(scope="module")
def toy_dir(tmp_path_factory, toy_parts):
    path = tmp_path_factory.mktemp("data") / "toy"
    dataset.save_dataset(toy_parts, path)
    return str(path)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, toy_dir):
    out = tmp_path_factory.mktemp("reports")
    return study.run_study(CI, seed=0, recipe="fast", data_dir=toy_dir, out_root=str(out), progress=False)


def test_helijax_reproduce_writes_byte_identical_metrics(run_dir, tmp_path, toy_dir):
    """A second run of the same study, from the command line: the same metrics.json, byte for byte."""
    assert main(["reproduce", "--config", "tiny", "--recipe", "fast", "--data", toy_dir, "--out", str(tmp_path),
                 "--quiet"]) == 0
    again = study.report_dir(CI, 0, "fast", os.path.basename(toy_dir), str(tmp_path))
    first = open(os.path.join(run_dir, "metrics.json"), "rb").read()
    assert open(os.path.join(again, "metrics.json"), "rb").read() == first


def test_reproduce_writes_report_metrics_and_figures(run_dir):
    metrics = json.load(open(os.path.join(run_dir, "metrics.json")))
    expected = {"linear-accel", "linear-lag", "quadratic-lag", "linear-lag-states", "relu-net", "relu-net-ms",
                "relu-deep", "relu-deep-multistep", "mlp"}
    assert set(metrics) == expected
    for name, entry in metrics.items():
        assert entry["split"] == "test" and entry["n_examples"] > 0
        assert np.isfinite(entry["rms"]["overall"]) and entry["rms"]["overall"] > 0, name
        assert set(entry["rollout"]["horizons"]) == {"0.5", "1"}, name
    assert metrics["linear-accel"]["improvement_pct"]["overall"] == 0.0
    # The toy's f is a lagged control plus asymmetric quadratic drag: inside Quadratic Lag's span,
    # far outside Linear Acceleration's; and the control lag shows in the angular components.
    assert metrics["quadratic-lag"]["rms"]["overall"] < 0.1 * metrics["linear-accel"]["rms"]["overall"]
    assert metrics["linear-lag"]["rms"]["fw_x"] < 0.1 * metrics["linear-accel"]["rms"]["fw_x"]
    summary = json.load(open(os.path.join(run_dir, "study.json")))
    for fig in summary["figures"].values():
        assert os.path.getsize(fig) > 10_000, fig
    assert {"fig3", "fig4", "fig5", "fig5_components", "fig6", "fig7"} <= set(summary["figures"])
    report = open(os.path.join(run_dir, "report.md")).read()
    la = metrics["linear-accel"]["rms"]["fv_z"]
    assert f"| Linear Acceleration, up-down (fv_z) test RMS [m/s²] | {la:.2f} | 6.62 |" in report
    assert "## Wall time per stage" in report and "multi-step rollouts" in report
    # the headline's side-by-side table: every model, one step (all six and f_v alone) and free run
    assert "vs Linear Accel, f_v | @0.5 s: pos [m] / v [m/s] / att [°] | @1 s: pos" in report
    assert all(f"| {study.report.title(m)} |" in report for m in expected)
    mean = metrics["relu-net"]["mean_improvement_pct"]
    assert mean["all_six"] == pytest.approx(np.mean([metrics["relu-net"]["improvement_pct"][c] for c in
                                                     ("fv_x", "fv_y", "fv_z", "fw_x", "fw_y", "fw_z")]))
    assert "relu-net-ms" in summary["stage_seconds"]
    assert {r["name"]: r["label"] for r in summary["stages"]}["relu-net-ms"] == "relu-net K-step fine-tune (K = 5)"
    # the fine-tune never saves a model worse on validation rollouts than its one-step start
    ms = summary["extensions"]["relu-net-ms"]
    assert ms["best_val_score"][0] <= 1.0 and ms["kept"]
    spec, tuned, _ = runs.load_run(os.path.join(run_dir, "runs", "relu-net-ms"))
    _, start, _ = runs.load_run(os.path.join(run_dir, "runs", "relu-net"))
    assert spec.name == "relu-net-ms" and tuned["base"].model == start["base"].model
    # the joint fine-tune moves the base only inside the blocks each component reads
    reads = np.asarray(start["base"].coef) != 0
    np.testing.assert_array_equal(np.asarray(tuned["base"].coef)[~reads & ~np.any(reads, axis=0)], 0.0)
    # every model is a loadable run that predicts what the report scored
    assert set(summary["runs"]) == expected
    spec, params, meta = runs.load_run(os.path.join(run_dir, "runs", "relu-net"))
    assert spec.name == "relu-net" and meta["window_len"] == 26
    assert summary["provenance"]["versions"]["jax"] and "git_commit" in summary["provenance"]
    assert set(summary["relu_base"]["components"]) == {"fv_x", "fv_y", "fv_z", "fw_x", "fw_y", "fw_z"}
    assert "frozen base (Eq. 6), chosen per component" in report
    choice = summary["relu_base"]["choice"]
    assert choice["score"] <= 0.0 and len(choice["components"]) == len(choice["one_step_choice"]["components"]) == 6
    assert "| fw_x |" in report and "the one-step choice" in report  # both scores that chose each component
    env = metrics["relu-net"]["rollout"]["divergence"]["envelope"]
    assert "A rollout has left the envelope" in report and f"{env['max_speed']:.1f} m/s" in report
    # exemplar units straddle the data by construction: none starts always on or always off
    assert summary["ablation"]["exemplar"]["useless_units_pct"] == 0.0
    assert [(a["init"], a["rate"]) for a in summary["ablation"]["arms"]] == [
        ("exemplar", "own"), ("exemplar", "shared"), ("gaussian", "own"), ("gaussian", "shared")]
    assert set(summary["history_ablation"]["arms"]) == {"A: full window", "B: H = 0, current x, y",
                                                        "C: H window base, net on current x, y"}
    assert "No-history ablation" in report and "OLS of ω̇ on the last 6 ω samples" in report


def test_reproduce_cli_rejects_unknown_config(capsys):
    from helijax import cli

    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--config", "nope"])
    assert "invalid choice" in capsys.readouterr().err


def test_sweep_scripts_run_on_tiny(tmp_path, toy_dir):
    from experiments import sweep_hidden_units

    out = str(tmp_path)
    # the script parses and calls; the other two are called as the library functions they wrap
    assert sweep_hidden_units.main(["--config", "tiny", "--data", toy_dir, "--out", out, "--quiet"]) == 0
    hu = json.load(open(os.path.join(out, "sweep_hidden_units-tiny-seed0", "sweep.json")))
    assert [r["hidden_units"] for r in hu["rows"]] == [16] and hu["rows"][0]["val_rms"] > 0
    # a second run of the same experiment is refused unless told to replace it
    assert sweep_hidden_units.main(["--config", "tiny", "--data", toy_dir, "--out", out, "--quiet"]) == 2
    hz = sweeps.run_horizon(CI, data_dir=toy_dir, out_dir=out, progress=False)
    assert hz["rows"][0]["num_lags"] == 10  # 0.2 s at 50 Hz
    for name in ("sweep_hidden_units", "sweep_horizon"):
        result = json.load(open(os.path.join(out, f"{name}-tiny-seed0", "sweep.json")))
        assert result["config"] == "tiny" and result["experiment"] == name
        for png in result["figures"].values():
            assert os.path.getsize(png) > 10_000


def test_generality_table_on_tiny(tmp_path, toy_dir):
    result = sweeps.run_generality(CI, data_dir=toy_dir, out_dir=str(tmp_path), progress=False)
    lines = result["lines"]
    assert list(lines) == ["n9, all", "n9, half"]
    assert lines["n9, half"]["train_parts"] < lines["n9, all"]["train_parts"]
    for line in lines.values():
        assert set(line["mean_improvement_pct"]) == set(sweeps.GENERALITY_MODELS)
        assert set(line["rollout"]) == set(sweeps.GENERALITY_MODELS)
        assert set(line["rollout"]["relu-net-ms"]["horizons"]) == {"0.5", "1"}
        assert line["mean_improvement_fv_pct"]["linear-accel"] == 0.0
        assert line["mean_improvement_pct"]["linear-accel"] == 0.0
        assert line["relu_not_worse_than_base_on_val"]  # step 0 competes: never worse than its own base
        quick = line["best_within_mlp_time"]
        assert quick != "mlp" and line["fit_s"][quick] <= line["fit_s"]["mlp"]
    assert "best helijax beats MLP" in result["table"] and "| n9, all | relu-net-ms | " in result["table"]
    assert os.path.isfile(os.path.join(tmp_path, "generality-tiny-seed0", "generality.md"))


def test_init_ablation_arm_backs_off_until_stable():
    """An own-rate arm that blows up is retried at backoff × its rate; one that never settles is reported."""
    tried = []

    def train(recipe):  # blows up above 2e-3
        tried.append(recipe.learning_rate)
        if recipe.learning_rate > 2e-3:
            raise sweeps.TrainingDiverged("relu-net: training blew up: ...", None)
        return {"val_rms": 0.5, "val_rms_fv_z": 0.7, "seconds": 1.0}

    recipe = configs.paper_recipe(hidden_units=4)
    arm = sweeps.stable_arm(train, dataclasses.replace(recipe, learning_rate=0.1), retries=3, backoff=0.1)
    assert np.allclose(tried, [0.1, 0.01, 0.001]) and arm["val_rms"] == 0.5
    assert np.allclose(arm["blown_up_at"], [0.1, 0.01]) and np.isclose(arm["learning_rate"], 1e-3)
    tried.clear()
    arm = sweeps.stable_arm(train, dataclasses.replace(recipe, learning_rate=10.0), retries=1, backoff=0.1)
    assert np.allclose(tried, [10.0, 1.0]) and arm["val_rms"] is None and "blew up" in arm["diverged"]


def test_budgeted_relu_stage_and_report_name_what_chose_n():
    fixed = configs.paper().recipe("paper")
    assert study.relu_stage_label(fixed) == "N = 2500, paper"
    planned = configs.paper().recipe("fast")
    assert study.relu_stage_label(planned) == "fast: N ≤ 2500 and steps chosen within 1e+09 example-unit gradients"
    timed = configs.paper().recipe("fast", budget_s=90.0)
    assert study.relu_stage_label(timed) == "fast: N ≤ 2500 and steps chosen within 90 s of wall clock"
    assert report._budget_words(None) == "" and report._budget_words({"lambdas": [1.0]}) == ""
    words = report._budget_words({"budget": {"budget": "work", "ridge_counts": [1000, 500], "lam": [0.1, 1.0, 0.1]}})
    assert "work budget" in words and "[1000, 500]" in words and "λ 0.1, 1" in words and "matmuls" not in words
    words = report._budget_words({"budget": {"budget": "time", "ridge_counts": [500], "lam": [0.1],
                                             "matmul_dtype": "float32"}})
    assert "wall-clock budget" in words and "float32 matmuls (the recipe's setting)" in words


def test_report_says_how_the_mlp_and_relu_deep_were_trained_for_the_free_run():
    assert report.free_run_training_lines({"mlp": {"state_noise": 0.0}, "deep": {"base": "quadratic-lag"}}) == []
    lines = report.free_run_training_lines({"mlp": {"state_noise": 0.03}, "deep": {"base": "auto"}})
    assert len(lines) == 2 and "noise of 0.03 × that channel's std" in lines[0] and "`auto` base" in lines[1]


def test_report_says_which_mpc_guard_flew():
    assert "none (the stick box [−1, 1] only)" in report.guard_lines({"sticks": "box"})[0]
    words = report.guard_lines({"stick_rate": True, "rate_quantile": 1.0, "clamp_inputs": True})[0]
    assert "|u̇| at most its largest there; the model reading every window feature clipped" in words


def test_the_headline_says_which_model_to_fly_in_the_order_of_mpc_cost():
    rms = {"fv_x": 3.0, "fv_y": 0.0, "fv_z": 0.0, "fw_x": 1.0, "fw_y": 1.0, "fw_z": 1.0, "overall": 1.5}
    roll = {"rollout": {"horizons": {"2": {"position": 1.0, "v": 2.0, "attitude": 9.5}}}}
    metrics = {"linear-accel": {"rms": rms, **roll}, "mlp": {"rms": dict(rms, overall=0.9)}}
    task = {"left_envelope": 1, "flights": 4}
    block = {"tasks": ["flips", "funnel"], "seeds": 4, "rows": {
        "zero-stick": {"kind": "baseline", "all": [99.0], "tasks": {}},
        "linear-accel": {"kind": "model", "all": [6.4], "tasks": {"flips": task, "funnel": task}},
        "mlp": {"kind": "model", "all": [0.43], "tasks": {"flips": dict(task, left_envelope=0),
                                                         "funnel": dict(task, left_envelope=0)}}}}
    lines = report.which_to_fly(metrics, block)
    rows = [line for line in lines if line.startswith("| ") and "---" not in line][1:]
    assert len(rows) == 2 and rows[0].startswith(f"| {report.title('mlp')} | 0.900 |")
    assert rows[1] == f"| {report.title('linear-accel')} | 1.500 | 1.732 | 1.00 / 2.00 / 9.5 | 6.40 | 2 / 8 |"
    assert "–" in rows[0] and report.which_to_fly(metrics, None) == []


def test_spearman_of_mpc_cost_and_free_run_attitude_needs_three_models():
    def entry(att):
        return {"rms": {}, "rollout": {"horizons": {"2": {"attitude": att}}}}

    block = {"rows": {m: {"kind": "model", "all": [c]} for m, c in (("a", 1.0), ("b", 2.0), ("c", 3.0))}}
    assert report.cost_free_run_spearman({"a": entry(5.0), "b": entry(6.0), "c": entry(9.0)}, block) == 1.0
    assert report.cost_free_run_spearman({"a": entry(9.0), "b": entry(6.0), "c": entry(5.0)}, block) == -1.0
    assert report.cost_free_run_spearman({"a": entry(5.0), "b": entry(6.0)}, block) is None
