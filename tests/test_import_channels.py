"""Any set of controls, end to end: a log with six named control channels through import-log, fit, evaluate
and rollouts. Nothing downstream of the import assumes the helicopter's four sticks: the window row is
6 + 2 C + 1 wide (``features.row_size``), and the names travel in ``dataset.json`` and ``model.json``.
"""

import dataclasses
import json

import numpy as np
import pytest
from logwriters import csv_columns, toy_flight, write_csv

from helijax import cli, configs, evaluation, features, rollout, runs
from helijax.commands.common import prepare_data
from helijax.data import load_dataset

NAMES = ("aileron", "elevator", "rudder", "collective", "throttle", "tail_gain")  # 4 sticks + 2 more channels
RELU = ["--recipe", "tiny", "--hidden-units", "8", "--steps", "50"]
SHORT = configs.RolloutConfig(horizon_s=1.0, start_stride_s=None, report_horizons_s=(0.5, 1.0),
                               envelope=configs.Envelope(60.0, 20.0))


@pytest.fixture(scope="module")
def six(toy_parts, tmp_path_factory):
    """Twelve toy flights logged as CSV with six control columns, imported, and two models fitted on them."""
    root = tmp_path_factory.mktemp("six")
    (root / "logs").mkdir()
    for k in range(toy_parts.num_parts):
        fl = toy_flight(toy_parts, k)
        t = fl.t - fl.t[0]
        extra = np.stack([0.3 * np.sin(2 * np.pi * (0.2 + 0.05 * k) * t), 0.5 + 0.1 * np.cos(2 * np.pi * 0.7 * t)], 1)
        cols, toml = csv_columns(dataclasses.replace(fl, u=np.concatenate([fl.u, extra], axis=1)), control_names=NAMES)
        write_csv(root / "logs" / f"flight_{k:02d}.csv", cols)
    (root / "map.toml").write_text(toml)
    assert cli.main(["import-log", "--format", "csv", "--columns", str(root / "map.toml"), str(root / "logs"),
                     "--out", str(root / "ds"), "--part-seconds", "1.9", "--min-part-seconds", "1.9"]) == 0
    for model, extra_argv in (("linear-lag", []), ("relu-net", RELU)):
        assert cli.main(["fit", model, "--data", str(root / "ds"), "--out", str(root / model), "--quiet",
                         *extra_argv]) == 0
    return root


def test_the_dataset_names_six_controls(six):
    parts = load_dataset(six / "ds")
    assert parts.control_names == NAMES and parts.u.shape[-1] == 6 and parts.num_parts == 24
    assert json.loads((six / "ds" / "dataset.json").read_text())["control_names"] == list(NAMES)
    prepared = prepare_data(six / "ds", 50.0, 0.5, 0)
    assert prepared.splits["train"].xy.shape[-1] == features.row_size(6) == 19  # 6 + 2·6 + 1


def test_fit_and_evaluate_run_on_six_channels(six, capsys):
    for model in ("linear-lag", "relu-net"):
        meta = json.loads((six / model / "model.json").read_text())
        assert meta["controls"] == list(NAMES)
    _, relu_params, _ = runs.load_run(six / "relu-net")
    assert relu_params["heads"]["W"].shape == (6, 26 * 19, 8)  # six heads on windows of 26 rows × 19
    assert cli.main(["evaluate", str(six / "linear-lag"), str(six / "relu-net"), "--data", str(six / "ds"),
                     "--out", str(six / "cmp")]) == 0
    metrics = json.loads((six / "cmp" / "metrics.json").read_text())
    for model in ("linear-lag", "relu-net"):
        rms = metrics[model]["rms"]
        assert metrics[model]["n_examples"] > 0 and all(np.isfinite(v) for v in rms.values()), rms


def test_rollouts_run_on_six_channels(six):
    prepared = prepare_data(six / "ds", 50.0, 0.5, 0)
    test = prepared.splits["test"]
    for model in ("linear-lag", "relu-net"):
        spec, params, _ = runs.load_run(six / model)
        ro = rollout.rollout_parts(spec.predict_window, params, test, SHORT)
        assert ro.pred.shape == (test.parts.num_parts, 51, 13)
        m = evaluation.rollout_metrics(ro, prepared.maneuver_names, SHORT)
        assert m["num_rollouts"] == test.parts.num_parts and m["horizons"]["1"]["n"] > 0
        assert all(np.isfinite(m["horizons"]["1"][k]) for k in ("v", "w", "attitude", "position"))
