"""The paper's figures (Punjani & Abbeel 2015, Fig. 3-7) as pure functions from arrays/dicts to PNG files.

Every public function takes plain NumPy arrays or the ``metrics.json`` dict, writes one PNG and returns its
path. Figures are built on ``matplotlib.figure.Figure`` directly (rendered by Agg), so neither pyplot nor
the backend is touched and the functions are safe to call from tests, the CLI, workers and notebooks alike.

Inputs containing NaN or inf raise ``ValueError``: a silently broken line in a figure is worse than a crash.

Axis legend for array names: T time steps, N hidden units, G grid points (hidden-unit counts, horizons), S seeds,
K units shown.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

# Figure, not pyplot: saving a bare Figure to PNG always goes through the Agg canvas, so there is no need
# for matplotlib.use(), which would switch the backend of a caller's whole process (e.g. a notebook).
from matplotlib.figure import Figure

from helijax import outputs
from helijax.dynamics import F_NAMES
from helijax.models import MODEL_NAMES
from helijax.models import find as find_model

DPI = 150

# A model's colour, marker and legend label live on its ModelSpec (helijax.models), so a model looks the
# same in every figure; the legend order is the registry's.
MODEL_ORDER: tuple[str, ...] = MODEL_NAMES
OBSERVED_COLOUR = "#000000"
# Unknown models get one of these, chosen by a stable hash of the name (Python's hash() is salted per run).
_FALLBACK_COLOURS = ("#7F7F7F", "#882255", "#44AA99", "#332288", "#999933")
_FALLBACK_MARKERS = ("X", "*", "h", "<", ">")

COMPONENT_UNITS: dict[str, str] = {
    "fv_x": "m/s²",
    "fv_y": "m/s²",
    "fv_z": "m/s²",
    "fw_x": "rad/s²",
    "fw_y": "rad/s²",
    "fw_z": "rad/s²",
}
COMPONENT_NAMES: dict[str, str] = {
    "fv_x": "fore-aft accel.",
    "fv_y": "lateral accel.",
    "fv_z": "up-down accel.",
    "fw_x": "roll ang. accel.",
    "fw_y": "pitch ang. accel.",
    "fw_z": "yaw ang. accel.",
}
# Paul Tol's "bright" scheme: colour-blind safe and distinct from the per-model palette above.
COMPONENT_COLOURS: dict[str, str] = {
    "fv_x": "#4477AA",
    "fv_y": "#66CCEE",
    "fv_z": "#228833",
    "fw_x": "#CCBB44",
    "fw_y": "#EE6677",
    "fw_z": "#AA3377",
}


# ----------------------------------------------------------------------------------------------- styling


def model_colour(model: str) -> str:
    """Colour of a model: its spec's, or a stable fallback for unknown names (and rows that are no model)."""
    spec = find_model(model)
    if spec is not None and spec.colour:
        return spec.colour
    return _FALLBACK_COLOURS[zlib.crc32(model.encode()) % len(_FALLBACK_COLOURS)]


def model_marker(model: str) -> str:
    """Marker of a model: its spec's, or a stable fallback for unknown names."""
    spec = find_model(model)
    if spec is not None and spec.marker:
        return spec.marker
    return _FALLBACK_MARKERS[zlib.crc32(model.encode()) % len(_FALLBACK_MARKERS)]


def display_name(model: str) -> str:
    """Human-readable model name for legends: its spec's label (unknown names are shown as given)."""
    spec = find_model(model)
    return spec.label if spec is not None and spec.label else model


def _ordered(models) -> list[str]:
    """Known models in the paper's order first, then unknown ones in the order given."""
    models = list(models)
    return [m for m in MODEL_ORDER if m in models] + [m for m in models if m not in MODEL_ORDER]


def _component_label(component: str) -> str:
    if component == "overall":
        return "overall, all components (fv: m/s², fw: rad/s²)"
    name = COMPONENT_NAMES.get(component, component)
    unit = COMPONENT_UNITS.get(component)
    return f"{component} {name} ({unit})" if unit else component


# ---------------------------------------------------------------------------------------------- checking


def _finite(name: str, values, ndim: int | tuple[int, ...] | None = 1) -> np.ndarray:
    """`values` as a float array, raising ValueError if it is empty, has the wrong rank or holds NaN/inf."""
    arr = np.asarray(values, dtype=float)
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if ndims is not None and arr.ndim not in ndims:
        raise ValueError(f"{name}: expected an array of rank {ndim}, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: empty array")
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name}: {bad} non-finite value(s) (NaN or inf); refusing to plot them")
    return arr


def _finite_scalar(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not np.isfinite(x):
        raise ValueError(f"{name}: non-finite value {x} (NaN or inf); refusing to plot it")
    return x


def _same_length(name_a: str, a: np.ndarray, name_b: str, b: np.ndarray) -> None:
    if a.shape[-1] != b.shape[-1]:
        raise ValueError(f"{name_b} has length {b.shape[-1]} but {name_a} has length {a.shape[-1]}")


# ------------------------------------------------------------------------------------------------ saving


def _figure(width_in: float, height_in: float) -> Figure:
    # Constrained layout keeps rotated tick labels, legends and twin axes from overlapping.
    return Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: figures are written as PNG; give a path ending in .png")
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write then rename so a crash mid-write never leaves a truncated PNG behind for `reproduce`.
    with outputs.atomic_file(path) as tmp:  # a unique, exclusively created name: never a file of the user's
        fig.savefig(tmp, dpi=DPI, format="png")
    return path


def _style_axes(ax) -> None:
    ax.grid(True, alpha=0.3, linewidth=0.6)
    ax.set_axisbelow(True)


# -------------------------------------------------------------------------------------------------- Fig. 3


def _check_parts(caller: str, t_s, observed, predictions, titles) -> int:
    n_parts = len(t_s)
    if n_parts == 0:
        raise ValueError(f"{caller}: no parts given")
    if not (len(observed) == len(titles) == n_parts):
        raise ValueError(
            f"{caller}: {n_parts} time arrays, {len(observed)} observed arrays and {len(titles)} titles; "
            "they must match (one per part)"
        )
    for model, preds in predictions.items():
        if len(preds) != n_parts:
            raise ValueError(f"{caller}: model {model!r} has {len(preds)} prediction arrays, expected {n_parts}")
    return n_parts


def _draw_part(ax, i: int, t_s, observed, predictions, unit: str) -> dict[str, float]:
    """Observed and predicted traces of part i on `ax`; returns each model's RMS error on the part."""
    t_T = _finite(f"t_s[{i}]", t_s[i])
    obs_T = _finite(f"observed[{i}]", observed[i])
    _same_length(f"t_s[{i}]", t_T, f"observed[{i}]", obs_T)
    ax.plot(t_T, obs_T, color=OBSERVED_COLOUR, linewidth=1.8, label="Observed")
    rms = {}
    for model in _ordered(predictions):
        pred_T = _finite(f"predictions[{model!r}][{i}]", predictions[model][i])
        _same_length(f"t_s[{i}]", t_T, f"predictions[{model!r}][{i}]", pred_T)
        rms[model] = float(np.sqrt(np.mean((pred_T - obs_T) ** 2)))
        label = f"{display_name(model)} (RMS {rms[model]:.2f} {unit})"
        ax.plot(t_T, pred_T, color=model_colour(model), linewidth=1.2, alpha=0.9, label=label)
    ax.axhline(0.0, color="0.5", linewidth=0.6, zorder=0)
    ax.set_xlim(t_T[0], t_T[-1])
    _style_axes(ax)
    return rms


def fig3_updown(
    t_s: Sequence,
    observed: Sequence,
    predictions: Mapping[str, Sequence],
    titles: Sequence[str],
    path,
) -> Path:
    """Fig. 3: observed vs predicted up-down acceleration fv_z (m/s²) over test parts, one subplot per part."""
    n_parts = _check_parts("fig3_updown", t_s, observed, predictions, titles)
    fig = _figure(10.0, 2.7 * n_parts + 0.6)
    axes = fig.subplots(n_parts, 1, squeeze=False)[:, 0]
    for i, ax in enumerate(axes):
        _draw_part(ax, i, t_s, observed, predictions, "m/s²")
        ax.set_title(str(titles[i]), fontsize=11)
        ax.set_ylabel("up-down accel. fv_z (m/s²)")
        # Outside the axes: the traces fill the whole panel, so any inside spot would hide data.
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.9)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Observed and predicted up-down acceleration on test-set parts", fontsize=12)
    return _save(fig, path)


def maneuver_gallery(
    t_s: Sequence,
    observed: Sequence,
    predictions: Mapping[str, Sequence],
    titles: Sequence[str],
    path,
    *,
    component: str = "fv_z",
    ncols: int = 3,
) -> Path:
    """Fig. 3 as a grid: one small observed-vs-predicted panel per maneuver (e.g. one test part of each)."""
    n_parts = _check_parts("maneuver_gallery", t_s, observed, predictions, titles)
    unit = COMPONENT_UNITS.get(component, "")
    ncols = max(1, min(ncols, n_parts))
    nrows = -(-n_parts // ncols)
    fig = _figure(4.2 * ncols, 2.4 * nrows + 0.9)
    grid = fig.subplots(nrows, ncols, squeeze=False)
    for i, ax in enumerate(grid.flat):
        if i >= n_parts:
            ax.set_visible(False)
            continue
        rms = _draw_part(ax, i, t_s, observed, predictions, unit)
        # Per-panel RMS under the title (three models a line): inside the axes it would cover the traces.
        cells = [f"{display_name(m)} {v:.2f}" for m, v in rms.items()]
        lines = [", ".join(cells[k : k + 3]) for k in range(0, len(cells), 3)]
        if lines:
            lines[0] = f"RMS ({unit}): " + lines[0]
        ax.set_title("\n".join([str(titles[i]).replace("_", " ")] + lines), fontsize=8.5)
        if i % ncols == 0:
            ax.set_ylabel(f"{component} ({unit})")
        if i >= n_parts - ncols:
            ax.set_xlabel("time (s)")
        ax.tick_params(labelsize=8)
    handles, _ = grid.flat[0].get_legend_handles_labels()
    labels = ["Observed"] + [display_name(m) for m in _ordered(predictions)]
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=9, frameon=False)
    fig.suptitle(f"Observed and predicted {COMPONENT_NAMES.get(component, component)} per maneuver", fontsize=12)
    return _save(fig, path)


# -------------------------------------------------------------------------------------------------- Fig. 4


def _off_on_fractions(activity_N: np.ndarray) -> tuple[float, float]:
    # Activity fractions are counts / n_examples, so "never" and "always" are exactly 0.0 and 1.0.
    return float(np.mean(activity_N == 0.0)), float(np.mean(activity_N == 1.0))


def _check_activity(name: str, activity_N) -> np.ndarray:
    arr = _finite(name, activity_N)
    if np.any(arr < 0.0) or np.any(arr > 1.0):
        raise ValueError(f"{name}: activation fractions must lie in [0, 1], got range [{arr.min()}, {arr.max()}]")
    return arr


def dead_or_saturated_fraction(activity) -> float:
    """Fraction of hidden units never active (0) or always active (1) over the data: the paper's "not useful"."""
    off, on = _off_on_fractions(_check_activity("activity", activity))
    return off + on


def fig4_activity(activity: Mapping[str, np.ndarray], path, bins: int = 20) -> Path:
    """Fig. 4: histograms of per-unit activation fraction over the training set, one panel per initialisation."""
    if len(activity) == 0:
        raise ValueError("fig4_activity: no activity arrays given")
    names = list(activity)
    fig = _figure(5.0 * len(names), 4.0)
    axes = fig.subplots(1, len(names), squeeze=False, sharey=True)[0]
    edges = np.linspace(0.0, 1.0, bins + 1)
    for ax, name in zip(axes, names, strict=True):
        act_N = _check_activity(f"activity[{name!r}]", activity[name])
        off, on = _off_on_fractions(act_N)
        useful = act_N[(act_N > 0.0) & (act_N < 1.0)]
        useless = act_N[(act_N == 0.0) | (act_N == 1.0)]
        # Stacked so the units at exactly 0 or 1 stand out inside the edge bins instead of hiding in them.
        ax.hist(
            [useful, useless],
            bins=edges,
            stacked=True,
            color=["#0072B2", "#D55E00"],
            edgecolor="white",
            linewidth=0.5,
            label=["active on some examples", "always off / always on"],
        )
        ax.set_title(f"{name} initialisation (N = {act_N.size} units)", fontsize=11)
        ax.set_xlabel("fraction of training examples on which unit is active (0–1)")
        ax.set_xlim(0.0, 1.0)
        ax.text(
            0.5,
            0.97,
            f"always off: {100 * off:.1f} %   always on: {100 * on:.1f} %\nnot useful: {100 * (off + on):.1f} %",
            transform=ax.transAxes,
            ha="center",
            va="top",
            fontsize=9,
            bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "0.7", "alpha": 0.9},
        )
        _style_axes(ax)
    axes[0].set_ylabel("number of hidden units")
    axes[-1].legend(loc="center right", fontsize=8, framealpha=0.9)
    fig.suptitle("Hidden-unit activation over the training set", fontsize=12)
    return _save(fig, path)


# -------------------------------------------------------------------------------------------------- Fig. 5


def _metric_models(metrics: Mapping, models) -> list[str]:
    if models is None:
        # Anything that is not a model entry (e.g. run metadata) has no "rms" table and is left out.
        models = [m for m, v in metrics.items() if isinstance(v, Mapping) and "rms" in v]
        models = _ordered(models)
    else:
        models = list(models)
        missing = [m for m in models if m not in metrics]
        if missing:
            raise ValueError(f"models {missing} not in metrics (have {sorted(metrics)})")
    if not models:
        raise ValueError("metrics: no model entries with an 'rms' table")
    return models


def _maneuvers(metrics: Mapping, models: Sequence[str]) -> list[str]:
    # Union in first-seen order, so a maneuver missing for one model still gets a group.
    seen: dict[str, None] = {}
    for m in models:
        for man in metrics[m].get("per_maneuver", {}):
            if man == "overall":
                raise ValueError(f"metrics[{m!r}]: a maneuver named 'overall' clashes with the overall group")
            seen.setdefault(man, None)
    return list(seen)


def _lookup(metrics: Mapping, model: str, maneuver: str | None, component: str) -> float | None:
    """RMS of one component; None where the maneuver or component is absent, ValueError where it is NaN."""
    entry = metrics[model]
    table = entry.get("rms", {}) if maneuver is None else entry.get("per_maneuver", {}).get(maneuver)
    if table is None or component not in table or table[component] is None:
        return None
    where = f"metrics[{model!r}]" + ("['rms']" if maneuver is None else f"['per_maneuver'][{maneuver!r}]")
    return _finite_scalar(f"{where}[{component!r}]", table[component])


def _group_axis(ax, labels: Sequence[str]) -> None:
    ax.set_xticks(np.arange(len(labels)))
    ax.set_xticklabels(
        [lab.replace("_", " ") for lab in labels], rotation=35, ha="right", rotation_mode="anchor", fontsize=9
    )
    ax.get_xticklabels()[-1].set_fontweight("bold")  # the "overall" group
    # Dashed separator so "overall" is not read as one more maneuver.
    ax.axvline(len(labels) - 1.5, color="0.4", linestyle="--", linewidth=0.8)
    ax.set_xlim(-0.6, len(labels) - 0.4)


def fig5_per_maneuver(metrics: Mapping, path, component: str = "fv_z", models=None) -> Path:
    """Fig. 5 (bottom): grouped bars of test RMS of one component per maneuver for each model, plus "overall"."""
    models = _metric_models(metrics, models)
    maneuvers = _maneuvers(metrics, models)
    groups = maneuvers + ["overall"]
    if all(_lookup(metrics, m, None, component) is None for m in models):
        raise ValueError(f"metrics: component {component!r} not in the 'rms' table of any of {models}")
    width = 0.8 / len(models)
    # Wide enough for ~6 bars per group, capped so 19 maneuvers still fit a page.
    fig = _figure(min(16.0, max(8.0, 0.45 * len(groups) * max(1.0, len(models) / 4) + 2.0)), 5.5)
    ax = fig.subplots()
    for j, model in enumerate(models):
        x = np.arange(len(groups)) + (j - (len(models) - 1) / 2) * width
        vals = [_lookup(metrics, model, man, component) for man in maneuvers] + [
            _lookup(metrics, model, None, component)
        ]
        # Absent entries are left as gaps (a model not evaluated on a maneuver), never drawn as zero.
        keep = [i for i, v in enumerate(vals) if v is not None]
        ax.bar(
            x[keep],
            [vals[i] for i in keep],
            width=width,
            color=model_colour(model),
            label=display_name(model),
            edgecolor="white",
            linewidth=0.4,
        )
        if vals[-1] is not None:
            ax.text(x[-1], vals[-1], f"{vals[-1]:.2f}", ha="center", va="bottom", rotation=90, fontsize=7)
    _group_axis(ax, groups)
    ax.set_ylabel(f"test RMS error, {_component_label(component)}")
    ax.set_xlabel("maneuver")
    ax.margins(y=0.12)
    split = metrics[models[0]].get("split", "test")
    ax.set_title(f"RMS error in {COMPONENT_NAMES.get(component, component)} per maneuver ({split} set)")
    fig.legend(ncols=min(len(models), 6), fontsize=8, loc="outside upper center", frameon=False)
    _style_axes(ax)
    ax.grid(False, axis="x")
    return _save(fig, path)


def fig5_components(metrics: Mapping, path, models=("linear-accel", "relu-net")) -> Path:
    """Fig. 5 (top, middle): per-maneuver test RMS of every component for each model, one panel per model."""
    models = _metric_models(metrics, models)
    maneuvers = _maneuvers(metrics, models)
    groups = maneuvers + ["overall"]
    present = [c for c in F_NAMES if any(_lookup(metrics, m, None, c) is not None for m in models)]
    if not present:
        raise ValueError(f"metrics: none of the components {F_NAMES} present for models {models}")
    width = 0.8 / len(present)
    fig = _figure(min(16.0, max(9.0, 0.7 * len(groups) + 2.5)), 3.6 * len(models) + 1.0)
    axes = fig.subplots(len(models), 1, squeeze=False, sharex=True, sharey=True)[:, 0]
    ref_overall = _lookup(metrics, models[0], None, "overall")
    for ax, model in zip(axes, models, strict=True):
        for j, comp in enumerate(present):
            x = np.arange(len(groups)) + (j - (len(present) - 1) / 2) * width
            vals = [_lookup(metrics, model, man, comp) for man in maneuvers] + [_lookup(metrics, model, None, comp)]
            keep = [i for i, v in enumerate(vals) if v is not None]
            ax.bar(
                x[keep],
                [vals[i] for i in keep],
                width=width,
                color=COMPONENT_COLOURS[comp],
                label=_component_label(comp),
                edgecolor="white",
                linewidth=0.3,
            )
        # The overall RMS (all components together) as a black bar across each group, like the paper's total.
        overall = [_lookup(metrics, model, man, "overall") for man in maneuvers] + [
            _lookup(metrics, model, None, "overall")
        ]
        for i, v in enumerate(overall):
            if v is not None:
                ax.hlines(
                    v,
                    i - 0.42,
                    i + 0.42,
                    color="black",
                    linewidth=1.6,
                    label="overall RMS (all components)" if i == len(groups) - 1 else None,
                )
        title = f"{display_name(model)}"
        if overall[-1] is not None:
            title += f": overall test RMS {overall[-1]:.2f}"
            if model != models[0] and ref_overall:
                title += f" ({100 * (1 - overall[-1] / ref_overall):.0f} % lower than {display_name(models[0])})"
        ax.set_title(title, fontsize=11, color=model_colour(model))
        ax.set_ylabel("test RMS error\n(fv: m/s², fw: rad/s²)")
        _style_axes(ax)
        ax.grid(False, axis="x")
    _group_axis(axes[-1], groups)
    for ax in axes[:-1]:
        ax.axvline(len(groups) - 1.5, color="0.4", linestyle="--", linewidth=0.8)
    axes[-1].set_xlabel("maneuver")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, ncols=4, fontsize=8, loc="outside lower center", frameon=False)
    fig.suptitle("Per-maneuver RMS prediction error by acceleration component", fontsize=12)
    return _save(fig, path)


# -------------------------------------------------------------------------------------------------- Fig. 6


def _time_scale(seconds_G: np.ndarray) -> tuple[float, str]:
    top = float(np.max(seconds_G))
    if top >= 2 * 3600:
        return 3600.0, "h"
    if top >= 2 * 60:
        return 60.0, "min"
    return 1.0, "s"


def fig6_hidden_units(n_units, train_rms, val_rms, path, seconds=None, *, ylabel: str = "RMS error (m/s²)") -> Path:
    """Fig. 6: training and validation RMS against the number of hidden units N (log x), with training time."""
    n_G = _finite("n_units", n_units)
    if np.any(n_G <= 0):
        raise ValueError("n_units: must be positive for a log axis")
    train_G = _finite("train_rms", train_rms)
    val_G = _finite("val_rms", val_rms)
    _same_length("n_units", n_G, "train_rms", train_G)
    _same_length("n_units", n_G, "val_rms", val_G)
    order = np.argsort(n_G)
    n_G, train_G, val_G = n_G[order], train_G[order], val_G[order]

    fig = _figure(7.5, 4.5)
    ax = fig.subplots()
    colour = model_colour("relu-net")
    handles = ax.plot(n_G, train_G, color=colour, marker="o", linestyle="--", label="training set")
    handles += ax.plot(n_G, val_G, color=colour, marker="s", linestyle="-", linewidth=2.0, label="validation set")
    best = int(np.argmin(val_G))
    # Text leans toward the middle of the axis so it never runs into the right-hand (time) axis.
    right_half = best >= n_G.size / 2
    ax.annotate(
        f"best validation: {val_G[best]:.2f} at N = {int(n_G[best])}",
        (n_G[best], val_G[best]),
        xytext=(-12 if right_half else 12, 22),
        textcoords="offset points",
        ha="right" if right_half else "left",
        fontsize=8,
        bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "0.7"},
        arrowprops={"arrowstyle": "->", "color": "0.3", "relpos": (1.0 if right_half else 0.0, 0.0)},
    )
    ax.set_xscale("log")
    ax.set_xticks(n_G)
    ax.set_xticklabels([f"{int(n)}" for n in n_G], rotation=0 if n_G.size <= 8 else 45, fontsize=8)
    ax.minorticks_off()
    ax.set_xlabel("number of hidden units N (log scale)")
    ax.set_ylabel(ylabel)
    ax.margins(y=0.15)
    _style_axes(ax)
    if seconds is not None:
        sec_G = _finite("seconds", seconds)
        _same_length("n_units", n_G, "seconds", sec_G)
        scale, unit = _time_scale(sec_G)
        tax = ax.twinx()
        handles += tax.plot(
            n_G, sec_G[order] / scale, color="0.45", marker="^", linestyle=":", label=f"training time ({unit})"
        )
        tax.set_ylabel(f"training time per point ({unit})", color="0.35")
        tax.set_ylim(bottom=0.0)
        # The twin is drawn after ax by default; lift ax so the error curves and the note stay on top.
        ax.set_zorder(tax.get_zorder() + 1)
        ax.patch.set_visible(False)
    ax.set_title("ReLU Network Model: error against number of hidden units")
    # One legend for both y axes, outside so neither family of curves is covered.
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8, frameon=False)
    return _save(fig, path)


# -------------------------------------------------------------------------------------------------- Fig. 7


def _normalise_units(act_TxN: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each unit scaled to [0, 1]; zero activity stays at 0 for ReLU outputs. Returns (scaled, zero level)."""
    lo_N = np.minimum(act_TxN.min(axis=0), 0.0)  # anchor at zero so "inactive" is the same level for all units
    span_N = act_TxN.max(axis=0) - lo_N
    span_N = np.where(span_N > 0.0, span_N, 1.0)  # a unit silent along the whole trajectory stays flat at 0
    return (act_TxN - lo_N) / span_N, -lo_N / span_N


def fig7_activations(t_s, activations_TxN, path, *, max_units: int = 12, seed: int = 0) -> Path:
    """Fig. 7: normalised activations of a subset of hidden units along one trajectory, offset, with zero lines."""
    t_T = _finite("t_s", t_s)
    act_TxN = _finite("activations_TxN", activations_TxN, ndim=2)
    if act_TxN.shape[0] != t_T.size:
        raise ValueError(f"activations_TxN has {act_TxN.shape[0]} time steps but t_s has {t_T.size}")
    n_units = act_TxN.shape[1]
    if n_units > max_units:
        # A random subset as in the paper; a fixed seed so the figure is the same on every run.
        units = np.sort(np.random.default_rng(seed).choice(n_units, size=max_units, replace=False))
    else:
        units = np.arange(n_units)
    scaled_TxK, zero_K = _normalise_units(act_TxN[:, units])

    spacing = 1.25
    fig = _figure(9.0, 0.55 * units.size + 1.5)
    ax = fig.subplots()
    colour = model_colour("relu-net")
    for k in range(units.size):
        offset = spacing * (units.size - 1 - k)  # first unit on top
        ax.plot(
            t_T,
            offset + scaled_TxK[:, k],
            color=colour,
            linewidth=1.2,
            label="normalised activation" if k == 0 else None,
        )
        # Dashed and drawn on top so the zero line stays visible where the unit is silent.
        ax.axhline(
            offset + zero_K[k],
            color="#009E73",
            linewidth=0.9,
            linestyle=(0, (4, 3)),
            zorder=3,
            label="zero activity" if k == 0 else None,
        )
    ax.set_yticks(spacing * np.arange(units.size))
    ax.set_yticklabels([f"unit {u}" for u in units[::-1]], fontsize=8)
    ax.set_ylim(-0.3, spacing * (units.size - 1) + 1.3)
    ax.set_xlim(t_T[0], t_T[-1])
    ax.set_xlabel("time (s)")
    ax.set_ylabel("hidden unit (activation scaled to [0, 1], offset)")
    ax.set_title(f"Activations of {units.size} of {n_units} hidden units along a test trajectory")
    fig.legend(loc="outside lower center", fontsize=8, ncols=2, frameon=False)
    ax.grid(True, axis="x", alpha=0.3)
    return _save(fig, path)


# ------------------------------------------------------------------------------------ horizon / rollout


def _curves(xs, ys: Mapping[str, np.ndarray], path, *, xlabel: str, ylabel: str, title: str) -> Path:
    """Shared line plot: one curve per model; a 2-D [S, G] array is drawn as mean with a ±1 std band over S."""
    x_G = _finite("horizons_s", xs)
    if len(ys) == 0:
        raise ValueError(f"{title}: no models given")
    fig = _figure(7.0, 4.5)
    ax = fig.subplots()
    for model in _ordered(ys):
        y = _finite(f"results[{model!r}]", ys[model], ndim=(1, 2))
        _same_length("horizons_s", x_G, f"results[{model!r}]", y)
        colour = model_colour(model)
        if y.ndim == 2:
            mean_G, std_G = y.mean(axis=0), y.std(axis=0)
            ax.fill_between(x_G, mean_G - std_G, mean_G + std_G, color=colour, alpha=0.2, linewidth=0)
            label = f"{display_name(model)} (mean ± std, {y.shape[0]} seeds)"
        else:
            mean_G, label = y, display_name(model)
        ax.plot(x_G, mean_G, color=colour, marker=model_marker(model), markersize=5, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=8, framealpha=0.9)
    _style_axes(ax)
    return _save(fig, path)


def horizon_sweep(horizons_s, results: Mapping[str, np.ndarray], path, ylabel: str) -> Path:
    """RMS error against history horizon H (s) for several models; `ylabel` should carry the unit."""
    return _curves(
        horizons_s,
        results,
        path,
        xlabel="history horizon H (s)",
        ylabel=ylabel,
        title="Prediction error against history horizon H",
    )


def rollout_error(horizons_s, errors: Mapping[str, np.ndarray], path, quantity: str = "v", unit: str = "m/s") -> Path:
    """Multi-step (simulated) rollout RMS error in `quantity` against prediction horizon (s), one curve per model."""
    return _curves(
        horizons_s,
        errors,
        path,
        xlabel="prediction horizon (s)",
        ylabel=f"rollout RMS error in {quantity} ({unit})",
        title=f"Multi-step rollout error in {quantity}",
    )


# ------------------------------------------------------------------------------ rollout error curves

ROLLOUT_QUANTITIES = (("v", "m/s"), ("w", "rad/s"), ("attitude", "deg"), ("position", "m"))


def rollout_curves(curves: Mapping[str, Mapping], path, title: str = "rollout error against horizon") -> Path:
    """RMS of v, ω, attitude and position against horizon (log y), one line per model, one panel per quantity.

    ``curves`` maps a name to a rollout block of ``metrics.json`` (its ``curve``
    holds ``t_s`` and one list per quantity; None where no rollout survives).
    """
    if len(curves) == 0:
        raise ValueError("rollout_curves: no models given")
    fig = _figure(16.0, 3.8)
    axes = fig.subplots(1, len(ROLLOUT_QUANTITIES))
    for ax, (q, unit) in zip(axes, ROLLOUT_QUANTITIES, strict=True):
        for name in _ordered(curves):
            t, e = curves[name]["curve"]["t_s"], curves[name]["curve"][q]
            pts = [(ti, ei) for ti, ei in zip(t, e, strict=True) if ei is not None and ti > 0 and ei > 0]
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], color=model_colour(name), label=display_name(name))
        ax.set_xlabel("horizon (s)")
        ax.set_ylabel(f"RMS {q} error ({unit})")
        ax.set_yscale("log")
        _style_axes(ax)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 6), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=12)
    return _save(fig, path)


def depth_sweep(depths, one_step_rms, rollout_v_rms, path, *, reference=None) -> Path:
    """relu-deep against its depth L: one-step test RMS of f and 2 s rollout v error, with a reference line each.

    ``reference`` is ``(name, one_step, rollout_v)`` of the comparison model (Quadratic Lag); a
    None rollout value (every rollout diverged) is left out.
    """
    L = _finite("depths", depths)
    one = _finite("one_step_rms", one_step_rms)
    _same_length("depths", L, "one_step_rms", one)
    v = np.array([np.nan if x is None else x for x in rollout_v_rms], float)
    fig = _figure(10.0, 3.8)
    axes = fig.subplots(1, 2)
    colour = model_colour("relu-deep")
    axes[0].plot(L, one, color=colour, marker="o", label="relu-deep (shared, block)")
    axes[0].set_ylabel("one-step test RMS of f (all 6)")
    keep = np.isfinite(v)
    axes[1].plot(L[keep], v[keep], color=colour, marker="o", label="relu-deep (shared, block)")
    axes[1].set_ylabel("rollout RMS v error at 2 s (m/s)")
    if reference is not None:
        name, ref_one, ref_v = reference
        axes[0].axhline(ref_one, color=model_colour(name), linestyle="--", label=display_name(name))
        if ref_v is not None:
            axes[1].axhline(ref_v, color=model_colour(name), linestyle="--", label=display_name(name))
    for ax in axes:
        ax.set_xlabel("hidden layers L")
        ax.set_xticks(L)
        _style_axes(ax)
        ax.legend(fontsize=8)
    fig.suptitle("relu-deep: depth against one-step and rollout error (test split)", fontsize=12)
    return _save(fig, path)


# ------------------------------------------------------------------------------------- MPC in the loop

# Rows of the MPC table that are not models: fixed colours from Tol's "muted" set, clear of the model palette
# (the hashed fallback gave the ideal controller Quadratic Lag's green).
MPC_ROW_COLOURS: dict[str, str] = {"zero-stick": "#999999", "trim-stick": "#332288", "simulator (ideal)": "#882255"}


def _mpc_colour(row: str) -> str:
    return MPC_ROW_COLOURS.get(row, model_colour(row))


def mpc_trajectories(panels: Mapping[str, Mapping], path, title: str = "MPC in the loop: one flight per task") -> Path:
    """Each task's reference and the paths flown by every controller (top), and their position error (bottom).

    ``panels`` maps a task to ``labels`` (the two axis labels of its view), ``reference``
    ``[N, 2]``, ``paths`` and ``errors`` (row -> ``[n, 2]`` and ``[n]``, cut where the flight left
    its envelope) and ``dt`` (s per sample), as :func:`helijax.mpc.figure_data` returns.
    """
    if len(panels) == 0:
        raise ValueError("mpc_trajectories: no tasks given")
    fig = _figure(5.0 * len(panels), 8.0)
    axes = np.asarray(fig.subplots(2, len(panels), squeeze=False))
    for col, (task, p) in enumerate(panels.items()):
        top, bottom = axes[0, col], axes[1, col]
        ref = _finite(f"{task} reference", p["reference"], ndim=2)
        top.plot(ref[:, 0], ref[:, 1], color=OBSERVED_COLOUR, linestyle="--", linewidth=1.2, label="reference")
        dt = _finite_scalar(f"{task} dt", p["dt"])
        for row in _ordered(p["paths"]):
            xy = _finite(f"{task} path of {row}", p["paths"][row], ndim=2)
            err = _finite(f"{task} error of {row}", p["errors"][row])
            if xy.shape[0] != err.shape[0]:
                raise ValueError(f"{task}: {row} has {xy.shape[0]} path samples but {err.shape[0]} errors")
            colour = _mpc_colour(row)
            top.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=1.0, label=display_name(row))
            # a marker where the flight ended (early if it left the envelope)
            top.plot(xy[-1:, 0], xy[-1:, 1], color=colour, marker=model_marker(row), markersize=4)
            # from the second sample: every flight starts on its reference (zero error, off a log axis)
            bottom.plot(np.arange(1, err.shape[0]) * dt, err[1:], color=colour, linewidth=1.0,
                        label=display_name(row))
        top.set_xlabel(p["labels"][0])
        top.set_ylabel(p["labels"][1])
        top.set_aspect("equal", adjustable="datalim")
        top.set_title(task)
        bottom.set_xlabel("time (s)")
        bottom.set_ylabel("position error (m)")
        bottom.set_yscale("log")
        for ax in (top, bottom):
            _style_axes(ax)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 7), fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=12)
    return _save(fig, path)


# ------------------------------------------------------------------------------- time to accuracy (make bench)


def time_to_accuracy(result: Mapping, path) -> Path:
    """Best-so-far validation RMS against wall seconds of each fit, one panel per data set, and fit time against
    training windows (log-log) in the last panel.

    ``result`` is the ``time_to_accuracy`` benchmark's dict: ``{"airframes": {name: {model: {"curve": [(s, rms)],
    "fit_s"}}}, "scaling": {"rows": [{"train_windows", "fit_s": {model: s}}]}}``. The MLP's final validation
    RMS is drawn dashed in each panel (the line to pass).
    """
    airframes = result["airframes"]
    if not airframes:
        raise ValueError("time_to_accuracy: no data sets given")
    fig = _figure(4.2 * (len(airframes) + 1), 4.0)
    axes = fig.subplots(1, len(airframes) + 1)
    for ax, (name, rows) in zip(axes, airframes.items(), strict=False):
        for model, row in rows.items():
            pts = np.asarray([(t, v) for t, v in row["curve"] if t is not None and np.isfinite(t)], np.float64)
            if pts.size == 0:
                continue
            _finite(f"{name}/{model} curve", pts, ndim=2)
            base = model.removesuffix("-fixed")
            style = "--" if model.endswith("-fixed") else "-"
            label = display_name(base) + (" (fast before: 20 000 fixed steps)" if model.endswith("-fixed") else "")
            ax.plot(pts[:, 0], pts[:, 1], style, color=model_colour(base), marker=model_marker(base), markersize=3,
                    label=label)
        if "mlp" in rows:
            ax.axhline(_finite_scalar("mlp val", rows["mlp"]["val_rms"]), color=model_colour("mlp"), linestyle=":",
                       linewidth=1.0, label="MLP final validation")
        ax.set_xscale("log")
        ax.set_xlabel("wall seconds from the call of the fit")
        ax.set_ylabel("validation RMS, overall (best so far)")
        ax.set_title(name)
        ax.legend(fontsize=7, framealpha=0.9)
        _style_axes(ax)
    ax = axes[-1]
    rows = result.get("scaling", {}).get("rows", [])
    if rows:
        windows = _finite("train_windows", [r["train_windows"] for r in rows])
        for model in rows[0]["fit_s"]:
            seconds = _finite(f"{model} fit_s", [r["fit_s"][model] for r in rows])
            ax.plot(windows, seconds, color=model_colour(model), marker=model_marker(model), markersize=4,
                    label=display_name(model))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.legend(fontsize=7, framealpha=0.9)
    ax.set_xlabel("training windows")
    ax.set_ylabel("fit seconds")
    ax.set_title("fit time against data size")
    _style_axes(ax)
    return _save(fig, path)


def mpc_diagnosis(panels: Mapping[str, Mapping], path, component: str = "fv_z",
                  title: str = "One MPC flight: f against f̃, and stick rates") -> Path:
    """Per row, one flight: the model's ``component`` against f̃ of the true states (top), |u̇| per stick (bottom).

    ``panels`` maps a row to ``t`` ``[T]`` and ``f_hat``, ``f_true`` ``[T, 6]`` (the model on windows of the
    true flight), ``rate_t`` ``[N]`` and ``rates`` ``[N, C]`` (|u̇| flown), ``data_rate`` ``[C]`` (the largest
    |u̇| of the model's training data), ``controls`` (C names) and ``lost_s`` (s, None if it stayed inside),
    as ``experiments/mpc_diagnosis.py`` builds them.
    """
    if len(panels) == 0:
        raise ValueError("mpc_diagnosis: no rows given")
    c = F_NAMES.index(component)
    fig = _figure(4.8 * len(panels), 6.5)
    axes = np.asarray(fig.subplots(2, len(panels), squeeze=False, sharex="col"))
    stick_colours = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9")
    for col, (row, p) in enumerate(panels.items()):
        top, bottom = axes[0, col], axes[1, col]
        if len(p["t"]):  # a flight lost before its first full window has no f to show
            t = _finite(f"{row} t", p["t"])
            f_hat = _finite(f"{row} f_hat", p["f_hat"], ndim=2)
            f_true = _finite(f"{row} f_true", p["f_true"], ndim=2)
            top.plot(t, f_true[:, c], color=OBSERVED_COLOUR, linewidth=0.8, label="f̃ of the true flight")
            top.plot(t, f_hat[:, c], color=_mpc_colour(row), linewidth=1.0, label="the model's f")
        top.set_ylabel(f"{_component_label(component)}")
        top.set_title(display_name(row) + ("" if p["lost_s"] is None else f" (lost at {p['lost_s']:.1f} s)"))
        rates = _finite(f"{row} rates", p["rates"], ndim=2)
        rate_t = _finite(f"{row} rate_t", p["rate_t"])
        if rates.shape[0] != rate_t.shape[0]:
            raise ValueError(f"{row}: {rates.shape[0]} rows of stick rates but {rate_t.shape[0]} times")
        for k, name in enumerate(p["controls"]):
            colour = stick_colours[k % len(stick_colours)]
            bottom.plot(rate_t, rates[:, k], color=colour, linewidth=0.8, label=f"|u̇| {name}")
            bottom.axhline(float(p["data_rate"][k]), color=colour, linestyle="--", linewidth=0.8)
        bottom.set_yscale("log")
        bottom.set_xlabel("time (s)")
        bottom.set_ylabel("|u̇| (1/s); dashed: the data's largest")
        for ax in (top, bottom):
            if p["lost_s"] is not None:
                ax.axvline(p["lost_s"], color="black", linewidth=0.6, linestyle=":")
            _style_axes(ax)
    for ax in axes[:, 0]:
        ax.legend(fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=12)
    return _save(fig, path)
