"""The study through the stage store, on the tiny config: a warm run reuses every stage and writes the same
metrics.json byte for byte; a changed setting reruns only the stages that read it."""

import dataclasses
import json
import os
import shutil

import pytest

from helijax import configs, runs, stage_results, stage_runner, store, study, study_stages
from helijax.data import dataset
from helijax.overrides import apply as apply_overrides


class Killed(BaseException):
    """A kill mid-write (a BaseException, like KeyboardInterrupt: no ``except Exception`` catches it)."""


CI = configs.tiny()
ROLLOUT_CHANGE = ("rollout.curve_every_s=0.2",)  # the error curve at half the resolution: rollouts, not fits


@pytest.fixture(scope="module")
def toy_dir(tmp_path_factory, toy_parts):
    path = tmp_path_factory.mktemp("data") / "toy"
    dataset.save_dataset(toy_parts, path)
    return str(path)


def _run(config, toy_dir, out, store_root, overrides=(), **kw):
    run_dir = study.run_study(config, seed=0, recipe="fast", data_dir=toy_dir, out_root=str(out), progress=False,
                              store_root=str(store_root), overrides=overrides, **kw)
    summary = json.load(open(os.path.join(run_dir, "study.json")))
    return {"dir": run_dir, "metrics_bytes": open(os.path.join(run_dir, "metrics.json"), "rb").read(),
            "metrics": json.load(open(os.path.join(run_dir, "metrics.json"))), "summary": summary,
            "status": {r["name"]: r["status"] for r in summary["stages"]},
            "keys": {r["name"]: r["key"] for r in summary["stages"] if r["key"]},
            "report": open(os.path.join(run_dir, "report.md")).read(),
            "relu_params": runs.file_hash(os.path.join(run_dir, "runs", "relu-net", "params.npz"))}


@pytest.fixture(scope="module")
def three_runs(tmp_path_factory, toy_dir):
    """Cold (empty store), warm (nothing changed) and one with a rollout setting changed, in that order."""
    root = tmp_path_factory.mktemp("store-study")
    cold = _run(CI, toy_dir, root / "reports", root / "store")
    warm = _run(CI, toy_dir, root / "reports", root / "store", overwrite=True)
    changed = _run(apply_overrides(CI, ROLLOUT_CHANGE), toy_dir, root / "reports", root / "store", ROLLOUT_CHANGE)
    return cold, warm, changed, root / "store"


def test_warm_study_reuses_every_stage_and_writes_identical_metrics(three_runs, toy_dir):
    cold, warm, _, store_root = three_runs
    stored = [s for s in study_stages.STORED if s != "mpc"]  # --data: the plant is not the data's vehicle
    assert [n for n, s in cold["status"].items() if s != "not stored"] == stored
    assert set(cold["status"][n] for n in stored) == {"ran"}
    assert set(warm["status"][n] for n in stored) == {"reused"}
    assert warm["metrics_bytes"] == cold["metrics_bytes"]
    assert warm["relu_params"] == cold["relu_params"]  # the saved run is the stored fit, bit for bit
    # the keys the run looked up are the ones the plan computes without running anything
    plan = study_stages.plan_keys(CI, "fast", 0, runs.data_hash(toy_dir), fly_mpc=False)
    assert warm["keys"] == cold["keys"] == plan
    assert {e.key for e in store.Store(str(store_root)).entries()} >= set(plan.values())
    assert "| relu-net-ms | relu-net K-step fine-tune (K = 5) | reused |" in warm["report"]
    assert "| relu-net-ms | relu-net K-step fine-tune (K = 5) | ran |" in cold["report"]
    # the stored facts of a fit are reported as computed then
    assert warm["summary"]["relu_seconds"] == cold["summary"]["relu_seconds"] > 0
    assert warm["summary"]["extensions"] == cold["summary"]["extensions"]


def test_a_changed_rollout_setting_reruns_only_the_rollouts(three_runs):
    cold, _, changed, _ = three_runs
    ran = [n for n, s in changed["status"].items() if s == "ran"]
    assert ran == ["rollout"]
    for name, entry in changed["metrics"].items():
        before = cold["metrics"][name]
        assert {k: v for k, v in entry.items() if k != "rollout"} == {k: v for k, v in before.items()
                                                                     if k != "rollout"}, name
        # the same rollouts scored: the horizons agree, the error curve has every other point
        assert entry["rollout"]["horizons"] == before["rollout"]["horizons"], name
        assert entry["rollout"]["curve"]["v"] == before["rollout"]["curve"]["v"][::2], name


def _keys(config, **kw):
    return study_stages.plan_keys(config, "fast", 0, "d" * 64, **kw)


@pytest.mark.parametrize("overrides, expected", [
    (("mpc.seeds=3",), {"mpc"}),
    (("mpc.solver.iterations=3",), {"mpc"}),
    (("rollout.horizon_s=0.5", "rollout.report_horizons_s=[0.5]"), {"rollout"}),
    (("relu_multistep.steps=30",), {"relu-net-ms", "rollout"}),  # the tiny MPC flies quadratic-lag only
    (("mpc.models=[\"relu-net-ms\"]",), {"mpc"}),
    (("linear.ridge=0.001",), {"baselines", "history-ablation", "rollout", "mpc"}),
    (("multistep.steps=50",), {"relu-deep-multistep", "rollout"}),
    (("fig6_steps=50",), {"hidden-unit-sweep"}),
    (("init_ablation_retries=1",), {"init-ablation"}),
])
def test_a_changed_setting_changes_only_the_keys_of_the_stages_that_read_it(overrides, expected):
    before, after = _keys(CI), _keys(apply_overrides(CI, overrides))
    assert {s for s in before if before[s] != after[s]} == expected


def test_an_mpc_change_after_a_fine_tune_change_reflies_with_the_new_fit():
    flies_ms = apply_overrides(CI, ('mpc.models=["relu-net-ms"]',))
    tuned = apply_overrides(flies_ms, ("relu_multistep.steps=30",))
    before, after = _keys(flies_ms), _keys(tuned)
    assert {s for s in before if before[s] != after[s]} == {"relu-net-ms", "rollout", "mpc"}


def test_seed_data_and_code_change_every_key(monkeypatch):
    before = _keys(CI)
    seed = study_stages.plan_keys(CI, "fast", 1, "d" * 64)
    data = study_stages.plan_keys(CI, "fast", 0, "e" * 64)
    monkeypatch.setattr(store, "code_id", lambda: "another helijax")
    code = _keys(CI)
    for other in (seed, data, code):
        assert all(before[s] != other[s] for s in before)
    assert set(before) == set(study_stages.STORED)
    assert set(_keys(CI, extensions=False, fly_mpc=False)) == {
        "baselines", "relu-net", "mlp", "init-ablation", "history-ablation", "hidden-unit-sweep"}


def test_recipe_name_reaches_the_relu_stages_keys():
    fast, paper = _keys(CI), study_stages.plan_keys(CI, "paper", 0, "d" * 64)
    changed = {s for s in fast if fast[s] != paper[s]}
    assert {"relu-net", "history-ablation", "hidden-unit-sweep", "relu-net-ms"} <= changed
    assert "baselines" not in changed and "mlp" not in changed and "init-ablation" not in changed


def test_an_interrupted_stage_leaves_no_entry_and_the_next_run_computes_it(tmp_path, monkeypatch):
    st = store.Store(str(tmp_path / "store"))
    runner = stage_runner.Runner(st, 0, 1, study_stages.VERSION, verbose=False)
    real = stage_results.save_value

    def killed(directory, value):
        real(directory, value)
        raise Killed  # after the value is written, before the entry is renamed into place

    monkeypatch.setattr(stage_runner, "save_value", killed)
    with pytest.raises(Killed):
        runner.stage("mlp", {"mlp": CI.mlp}, lambda: {"rms": 1.0})
    assert st.entries() == [] and os.listdir(st.root) == []
    monkeypatch.setattr(stage_runner, "save_value", real)
    value, key = runner.stage("mlp", {"mlp": CI.mlp}, lambda: {"rms": 2.0})
    assert value == {"rms": 2.0} and runner.records[-1].status == "ran"
    again, same = runner.stage("mlp", {"mlp": CI.mlp}, lambda: {"rms": 3.0})
    assert (again, same) == ({"rms": 2.0}, key) and runner.records[-1].status == "reused"
    assert dataclasses.asdict(runner.records[-1])["computed_s"] is not None


def test_a_study_killed_mid_fit_resumes_from_its_checkpoint_with_identical_metrics(three_runs, toy_dir, tmp_path,
                                                                                   monkeypatch):
    """relu-deep killed right after its first checkpoint (step 100 of 300): the next run resumes it there and
    writes the metrics.json of the uninterrupted run, byte for byte."""
    from helijax.training import checkpoints as ckpt_mod

    cold, _, _, store_root = three_runs
    st = str(tmp_path / "store")
    shutil.copytree(store_root, st)
    for name in ("relu-deep", "relu-deep-multistep", "rollout"):  # what a kill during relu-deep leaves undone
        shutil.rmtree(os.path.join(st, cold["keys"][name]))
    real_save, saved = ckpt_mod.Checkpoints.save, []

    def save_then_die(self, step, *args, **kwargs):
        real_save(self, step, *args, **kwargs)
        if self.identity["model"] == "relu-deep":
            saved.append(step)
            self.wait()
            raise Killed

    monkeypatch.setattr(ckpt_mod.Checkpoints, "save", save_then_die)
    with pytest.raises(Killed):
        _run(CI, toy_dir, tmp_path / "reports", st)
    assert saved == [100]
    work = os.path.join(st, store.WORK, cold["keys"]["relu-deep"], "checkpoints")
    assert "100" in os.listdir(work)  # the checkpoint the next run resumes from
    assert not os.path.exists(os.path.join(st, cold["keys"]["relu-deep"]))  # and no entry
    monkeypatch.setattr(ckpt_mod.Checkpoints, "save", real_save)
    resumed = _run(CI, toy_dir, tmp_path / "reports", st)
    assert resumed["status"]["relu-deep"] == "resumed"
    assert [n for n, s in resumed["status"].items() if s in ("ran", "resumed")] == [
        "relu-deep", "relu-deep-multistep", "rollout"]
    assert resumed["metrics_bytes"] == cold["metrics_bytes"]
    assert not os.path.exists(os.path.join(st, store.WORK, cold["keys"]["relu-deep"]))  # done: nothing to resume
