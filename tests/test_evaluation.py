"""Evaluation metrics (Section V-D, Fig. 5): hand-computed RMS, NRMSE, fit %, per maneuver, improvement."""

import json
import math

import numpy as np
import pytest

from helijax import evaluation
from helijax.dynamics import F_NAMES
from helijax.errors import HelijaxError

NAMES = ("hover", "flip", "loop")


def _case():
    """4 examples; errors of 1 or 3 on fv_z only (others exact), maneuvers hover ×2, flip ×2, loop none."""
    target = np.zeros((4, 6))
    target[:, 2] = [0.0, 2.0, 4.0, 6.0]  # fv_z: mean 3, population std sqrt(5)
    target[:, 0] = [1.0, -1.0, 1.0, -1.0]  # fv_x: std 1, predicted exactly
    target[:, 3:] = [[1, 2, 3]] * 2 + [[2, 3, 4]] * 2  # fw: non-constant, predicted exactly
    pred = target.copy()
    pred[:, 2] += [1.0, -1.0, 3.0, -3.0]
    return pred, target, np.array([0, 0, 1, 1])


def test_rms_overall_and_per_maneuver_hand_computed():
    m = evaluation.evaluate_predictions(*_case(), NAMES, "test")
    assert m["split"] == "test" and m["n_examples"] == 4
    assert m["rms"]["fv_z"] == pytest.approx(math.sqrt((1 + 1 + 9 + 9) / 4))  # √5
    assert m["rms"]["fv_x"] == 0.0
    assert m["rms"]["overall"] == pytest.approx(math.sqrt(5.0 / 6.0))  # root of the mean over components of MSE
    assert set(m["rms"]) == set(F_NAMES) | {"overall"}
    assert m["per_maneuver"]["hover"]["fv_z"] == pytest.approx(1.0)
    assert m["per_maneuver"]["flip"]["fv_z"] == pytest.approx(3.0)
    assert m["per_maneuver"]["flip"]["overall"] == pytest.approx(math.sqrt(9.0 / 6.0))
    assert m["per_maneuver"]["flip"]["n_examples"] == 2
    assert "loop" not in m["per_maneuver"] and m["empty_maneuvers"] == ["loop"]


def test_nrmse_and_fit_percent():
    pred, target, man = _case()
    target[:, 1] = 5.0  # fv_y constant: NRMSE undefined, reported as None
    pred[:, 1] = 5.0
    m = evaluation.evaluate_predictions(pred, target, man, NAMES, "val")
    assert m["nrmse"]["fv_z"] == pytest.approx(1.0)  # √5 / √5
    assert m["fit_percent"]["fv_z"] == pytest.approx(0.0)
    assert m["nrmse"]["fv_x"] == 0.0 and m["fit_percent"]["fv_x"] == 100.0
    assert m["nrmse"]["fv_y"] is None and m["fit_percent"]["fv_y"] is None
    assert m["nrmse"]["overall"] == pytest.approx(math.sqrt(1.0 / 5.0))  # RMS over the 5 defined components


def test_bad_shapes_and_empty_split_raise():
    pred, target, man = _case()
    with pytest.raises(HelijaxError, match="must both be"):
        evaluation.evaluate_predictions(pred[:, :5], target[:, :5], man, NAMES, "test")
    with pytest.raises(HelijaxError, match="do not match"):
        evaluation.evaluate_predictions(pred, target, man[:3], NAMES, "test")
    with pytest.raises(HelijaxError, match="no examples"):
        evaluation.evaluate_predictions(pred[:0], target[:0], man[:0], NAMES, "test")


def _two_models():
    pred, target, man = _case()
    base = evaluation.evaluate_predictions(pred, target, man, NAMES, "test")
    better = target.copy()
    better[:, 2] += [0.5, -0.5, 1.5, -1.5]  # half the error everywhere
    return {"linear-accel": base, "relu-net": evaluation.evaluate_predictions(better, target, man, NAMES, "test")}


def test_improvement_over_linear_accel():
    imp = evaluation.improvement_over(_two_models())
    assert imp["relu-net"]["fv_z"] == pytest.approx(50.0)
    assert imp["relu-net"]["overall"] == pytest.approx(50.0)
    assert imp["relu-net"]["per_maneuver"]["flip"]["fv_z"] == pytest.approx(50.0)
    assert imp["linear-accel"]["fv_z"] == 0.0
    assert imp["relu-net"]["fv_x"] is None  # base error 0: no meaningful ratio
    with pytest.raises(HelijaxError, match="no 'linear-accel' entry"):
        evaluation.improvement_over({"relu-net": _two_models()["relu-net"]})
    alone = {"relu-net": _two_models()["relu-net"]}
    assert evaluation.with_improvement(alone) is alone


def test_write_metrics_is_strict_json(tmp_path):
    metrics = evaluation.with_improvement(_two_models())
    metrics["relu-net"]["rms"]["fv_x"] = float("nan")  # a non-finite metric is an error, never a result
    path = tmp_path / "sub" / "metrics.json"
    with pytest.raises(HelijaxError, match=r"metric relu-net\.rms\.fv_x = nan is not finite"):
        evaluation.write_metrics(path, metrics)
    assert not path.exists()
    metrics["relu-net"]["rms"]["fv_x"] = None  # undefined (e.g. a constant target) is null
    evaluation.write_metrics(path, metrics)
    back = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert back["relu-net"]["rms"]["fv_x"] is None
    assert back["relu-net"]["improvement_pct"]["fv_z"] == pytest.approx(50.0)
    assert back["linear-accel"]["per_maneuver"]["hover"]["fv_z"] == pytest.approx(1.0)


def test_markdown_table_mirrors_fig5():
    metrics = _two_models()
    del metrics["relu-net"]["per_maneuver"]["hover"]  # a maneuver one model lacks shows as a dash
    md = evaluation.markdown_table(metrics)
    assert "| flip | 3.000 | 1.500 |" in md  # fv_z per maneuver
    assert "| hover | 1.000 | — |" in md
    assert "| **all** | 2.236 | 1.118 |" in md
    assert "| relu-net | 0.000 | 0.000 | 1.118 |" in md and "50.0 %" in md
    assert "Maneuvers with no test examples: loop." in md
