"""Tests for helijax.plots: each figure writes a readable PNG of the expected size, and bad input fails loudly."""

import os
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from helijax import models, plots, report
from helijax.dynamics import F_NAMES

MANEUVERS = ("forward_sideways_flight", "orientation_sweeps_with_motion", "chaos")


def _metrics(models=("linear-accel", "relu-net"), drop=None):
    """A tiny metrics.json dict; `drop=(model, maneuver)` leaves one maneuver out for one model."""
    out = {}
    for k, model in enumerate(models):
        per = {}
        for i, man in enumerate(MANEUVERS):
            if drop == (model, man):
                continue
            row = {c: 1.0 + i + 0.1 * j - 0.5 * k for j, c in enumerate(F_NAMES)}
            row["overall"] = float(np.sqrt(np.mean([row[c] ** 2 for c in F_NAMES])))
            per[man] = row
        rms = {c: 2.0 - 0.5 * k + 0.1 * j for j, c in enumerate(F_NAMES)}
        rms["overall"] = 2.2 - 0.5 * k
        out[model] = {"split": "test", "rms": rms, "nrmse": {}, "per_maneuver": per, "n_examples": 100}
    return out


@pytest.fixture
def captured(monkeypatch):
    """Record every Figure the module saves, so tests can count the artists actually drawn."""
    figs = []
    real_save = plots._save

    def save(fig, path):
        figs.append(fig)
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    return figs


def _png_shape(path):
    assert path.stat().st_size > 0
    return mpimg.imread(path).shape


def _bars(ax):
    return sum(len(c) for c in ax.containers)


# ------------------------------------------------------------------------------------------- per figure


def test_fig3_updown_one_panel_per_part(tmp_path, captured):
    t = [np.linspace(0.0, 10.0, 200), np.linspace(0.0, 5.0, 100)]
    obs = [np.sin(x) for x in t]
    preds = {"relu-net": [o + 0.1 for o in obs], "linear-accel": [0.5 * o for o in obs]}
    out = plots.fig3_updown(t, obs, preds, ["Chaos", "Tic-toc"], tmp_path / "fig3.png")
    assert out == tmp_path / "fig3.png"
    # 10 in wide at 150 dpi; two panels of 2.7 in plus 0.6 in for the title.
    assert _png_shape(out)[:2] == (round((2 * 2.7 + 0.6) * plots.DPI), 10 * plots.DPI)
    axes = captured[0].axes
    assert len(axes) == 2
    # The legend reports the RMS it computed: predictions offset by 0.1 have RMS exactly 0.10.
    labels = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert "ReLU Net (RMS 0.10 m/s²)" in labels and labels[0] == "Observed"


def test_fig3_rejects_nan_and_mismatched_lengths(tmp_path):
    t = [np.arange(5.0)]
    bad = [np.array([0.0, 1.0, np.nan, 1.0, 0.0])]
    with pytest.raises(ValueError, match=r"observed\[0\].*non-finite"):
        plots.fig3_updown(t, bad, {}, ["p"], tmp_path / "nan.png")
    assert not (tmp_path / "nan.png").exists()
    with pytest.raises(ValueError, match="length"):
        plots.fig3_updown(t, [np.zeros(5)], {"relu-net": [np.zeros(4)]}, ["p"], tmp_path / "len.png")
    with pytest.raises(ValueError, match="titles"):
        plots.fig3_updown(t, [np.zeros(5)], {}, ["a", "b"], tmp_path / "titles.png")


def test_maneuver_gallery_grid_hides_spare_panels(tmp_path, captured):
    t = [np.linspace(0.0, 2.0, 50)] * 4
    obs = [np.cos(x) for x in t]
    preds = {"relu-deep": [o - 0.25 for o in obs]}
    out = plots.maneuver_gallery(t, obs, preds, ["loops", "flips", "tic_tocs", "chaos"], tmp_path / "g.png", ncols=3)
    assert _png_shape(out)[:2] == (round((2 * 2.4 + 0.9) * plots.DPI), round(3 * 4.2 * plots.DPI))
    axes = captured[0].axes
    assert [ax.get_visible() for ax in axes] == [True] * 4 + [False] * 2
    assert axes[2].get_title() == "tic tocs\nRMS (m/s²): ReLU Deep 0.25"


def test_dead_or_saturated_fraction_hand_computed():
    # 2 always off + 1 always on out of 8 units; 1e-6 is rarely active but still "useful".
    act = np.array([0.0, 0.0, 1.0, 0.5, 0.25, 1e-6, 0.999, 0.6])
    assert plots.dead_or_saturated_fraction(act) == pytest.approx(3 / 8)
    assert plots.dead_or_saturated_fraction(np.full(4, 0.3)) == 0.0
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        plots.dead_or_saturated_fraction(np.array([0.2, 1.5]))


def test_fig4_activity_annotates_not_useful_percent(tmp_path, captured):
    gaussian = np.concatenate([np.zeros(30), np.ones(26), np.linspace(0.1, 0.9, 44)])  # 56 % not useful
    exemplar = np.linspace(0.05, 0.6, 100)
    out = plots.fig4_activity({"gaussian": gaussian, "exemplar": exemplar}, tmp_path / "fig4.png")
    assert _png_shape(out)[:2] == (4 * plots.DPI, 10 * plots.DPI)
    texts = [t.get_text() for ax in captured[0].axes for t in ax.texts]
    assert any("not useful: 56.0 %" in t for t in texts)
    assert any("not useful: 0.0 %" in t for t in texts)


def test_fig5_per_maneuver_leaves_a_gap_for_a_missing_maneuver(tmp_path, captured):
    metrics = _metrics(drop=("relu-net", "chaos"))
    metrics["_meta"] = {"git": "abc"}  # not a model entry: must be ignored, not plotted
    out = plots.fig5_per_maneuver(metrics, tmp_path / "fig5.png")
    assert _png_shape(out)[0] > 0
    (ax,) = captured[0].axes
    # 2 models x (3 maneuvers + overall) bars, less the one missing maneuver.
    assert _bars(ax) == 2 * 4 - 1
    assert [t.get_text() for t in ax.get_xticklabels()][-1] == "overall"
    assert "m/s²" in ax.get_ylabel()


def test_fig5_rejects_nan_and_unknown_models(tmp_path):
    metrics = _metrics()
    metrics["relu-net"]["per_maneuver"]["chaos"]["fv_z"] = float("nan")
    with pytest.raises(ValueError, match=r"relu-net.*chaos.*fv_z.*non-finite"):
        plots.fig5_per_maneuver(metrics, tmp_path / "nan.png")
    with pytest.raises(ValueError, match="not in metrics"):
        plots.fig5_per_maneuver(_metrics(), tmp_path / "x.png", models=["relu-deep"])
    with pytest.raises(ValueError, match="component"):
        plots.fig5_per_maneuver(_metrics(), tmp_path / "x.png", component="fv_q")


def test_fig5_components_panels_and_improvement(tmp_path, captured):
    metrics = _metrics(drop=("linear-accel", "chaos"))
    out = plots.fig5_components(metrics, tmp_path / "fig5c.png")
    assert _png_shape(out)[0] > 0
    top, bottom = captured[0].axes
    assert _bars(top) == 6 * 4 - 6  # six components, one maneuver absent for Linear Accel
    assert _bars(bottom) == 6 * 4
    # overall 2.2 -> 1.7 is 23 % lower.
    assert "23 % lower than Linear Accel" in bottom.get_title()


def test_fig6_hidden_units_with_time_axis(tmp_path, captured):
    n = [2500, 10, 100, 1000]  # unsorted on purpose: the line must still run left to right
    out = plots.fig6_hidden_units(
        n, [1.0, 3.0, 2.0, 1.2], [2.0, 3.5, 2.5, 2.1], tmp_path / "fig6.png", seconds=[600.0, 5.0, 30.0, 250.0]
    )
    assert _png_shape(out)[:2] == (round(4.5 * plots.DPI), round(7.5 * plots.DPI))
    ax, tax = captured[0].axes
    assert ax.get_xscale() == "log"
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), [10, 100, 1000, 2500])
    assert tax.get_ylabel() == "training time per point (min)"  # 600 s max -> minutes
    np.testing.assert_allclose(tax.lines[0].get_ydata(), [5 / 60, 0.5, 250 / 60, 10.0])
    with pytest.raises(ValueError, match="positive"):
        plots.fig6_hidden_units([0, 10], [1, 1], [1, 1], tmp_path / "bad.png")
    with pytest.raises(ValueError, match="val_rms.*non-finite"):
        plots.fig6_hidden_units([1, 10], [1, 1], [1, np.inf], tmp_path / "bad.png")


def test_normalise_units_keeps_zero_activity_at_zero():
    act = np.array([[0.0, 2.0, 0.0], [1.0, 4.0, 0.0], [2.0, 0.0, 0.0]])
    scaled, zero = plots._normalise_units(act)
    np.testing.assert_allclose(scaled, [[0.0, 0.5, 0.0], [0.5, 1.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(zero, 0.0)


def test_fig7_activations_subsamples_units(tmp_path, captured):
    t = np.linspace(0.0, 10.0, 300)
    act = np.maximum(np.sin(t[:, None] * np.arange(1, 31)[None, :]) - 0.5, 0.0)  # T=300, U=30
    out = plots.fig7_activations(t, act, tmp_path / "fig7.png", max_units=5)
    assert _png_shape(out)[1] == 9 * plots.DPI
    (ax,) = captured[0].axes
    assert len(ax.get_yticklabels()) == 5
    traces = [ln for ln in ax.lines if ln.get_label() != "zero activity" and len(ln.get_xdata()) == t.size]
    assert all(0.0 <= np.ptp(ln.get_ydata()) <= 1.0 + 1e-12 for ln in traces)
    with pytest.raises(ValueError, match="time steps"):
        plots.fig7_activations(t[:10], act, tmp_path / "bad.png")


def test_horizon_sweep_and_rollout_error(tmp_path, captured):
    h = np.array([0.1, 0.25, 0.5, 1.0])
    seeds = np.stack([3.0 - h, 3.2 - h, 2.8 - h])  # S=3 seeds x H=4 horizons -> mean 3 - h
    out = plots.horizon_sweep(
        h, {"relu-net": seeds, "my-new-model": 2.0 + h}, tmp_path / "h.png", "up-down RMS error (m/s²)"
    )
    assert _png_shape(out)[:2] == (round(4.5 * plots.DPI), 7 * plots.DPI)
    ax = captured[0].axes[0]
    np.testing.assert_allclose(ax.lines[0].get_ydata(), 3.0 - h)  # relu-net drawn as its seed mean
    assert ax.lines[1].get_color() == plots.model_colour("my-new-model")
    out = plots.rollout_error(h, {"linear-accel": h * 2.0}, tmp_path / "r.png", quantity="ω", unit="rad/s")
    assert captured[1].axes[0].get_ylabel() == "rollout RMS error in ω (rad/s)"
    with pytest.raises(ValueError, match="non-finite"):
        plots.rollout_error(h, {"relu-net": np.array([1.0, np.nan, 1.0, 1.0])}, tmp_path / "bad.png")


def test_time_to_accuracy_draws_every_curve_and_the_mlp_line(tmp_path, captured):
    rows = {"mlp": {"curve": [(5.0, 1.4), (30.0, 1.0)], "val_rms": 1.0, "fit_s": 35.0},
            "relu-net": {"curve": [(15.0, 0.85), (40.0, 0.7), (70.0, 0.65)], "val_rms": 0.65, "fit_s": 75.0},
            "relu-net-fixed": {"curve": [(float("nan"), 1.08), (43.0, 0.79), (311.0, 0.65)], "val_rms": 0.65,
                               "fit_s": 320.0}}
    result = {"airframes": {"n9": rows}, "scaling": {"rows": [
        {"train_windows": 9000, "fit_s": {"mlp": 10.0, "relu-net": 60.0}},
        {"train_windows": 150000, "fit_s": {"mlp": 35.0, "relu-net": 75.0}}]}}
    plots.time_to_accuracy(result, tmp_path / "t.png")
    curves, scaling = captured[0].axes
    assert len(curves.lines) == 4  # three models and the MLP's final validation line
    np.testing.assert_allclose(curves.lines[2].get_xdata(), [43.0, 311.0])  # an unknown time is left out
    assert curves.lines[3].get_ydata()[0] == 1.0
    assert len(scaling.lines) == 2 and scaling.get_xscale() == "log"
    with pytest.raises(ValueError, match="no data sets"):
        plots.time_to_accuracy({"airframes": {}}, tmp_path / "e.png")


# --------------------------------------------------------------------------------------------- shared


def test_colours_are_distinct_and_fallback_is_stable():
    known = [plots.model_colour(m) for m in plots.MODEL_ORDER]
    assert len(set(known)) == len(known) == len(models.MODEL_NAMES)
    assert len({plots.model_marker(m) for m in models.MODEL_NAMES}) == len(models.MODEL_NAMES)
    for m in models.MODEL_NAMES:  # every registered model brings its whole look
        spec = models.get(m)
        assert spec.title and spec.label and spec.colour and spec.marker, m
        assert plots.display_name(m) == spec.label and report.title(m) == spec.title
    fallback = plots.model_colour("some-future-model")
    assert fallback == plots.model_colour("some-future-model") and fallback not in known
    assert plots.display_name("some-future-model") == "some-future-model"


def test_non_png_path_is_rejected(tmp_path):
    with pytest.raises(ValueError, match="png"):
        plots.rollout_error([0.0, 1.0], {"relu-net": [0.0, 1.0]}, tmp_path / "fig.pdf")


def test_import_leaves_pyplot_and_backend_alone():
    # A fresh interpreter, since other tests in this process may import pyplot themselves; an explicit
    # backend, since matplotlib.get_backend() imports pyplot to resolve the automatic one.
    code = (
        "import sys, helijax.plots, matplotlib; "
        "assert 'matplotlib.pyplot' not in sys.modules, 'pyplot imported'; "
        "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend()"
    )
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "MPLBACKEND": "svg", "PYTHONPATH": root}
    subprocess.run([sys.executable, "-c", code], check=True, env=env, cwd=root)
