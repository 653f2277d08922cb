"""The evaluation every model reports through (Section V-D, Fig. 5).

Per component (``F_NAMES``: body axes, z down, so fv_z is up-down):

  RMS      sqrt(mean_e (f̂ − f̃)²)                       m/s² (fv_*), rad/s² (fw_*)
  overall  sqrt(mean_k MSE_k)  (the paper's overall RMS; mixes units, as Fig. 5 does)
  NRMSE    RMS_k / std(f̃_k)    (population std of the split's targets)
  fit %    100 (1 − NRMSE_k)   (MATLAB ``compare`` / nonlinear-benchmark convention)

A metrics dict maps model name -> one entry from :func:`evaluate_predictions`;
:func:`improvement_over` compares every model with Linear Acceleration.

Rollouts (:mod:`helijax.rollout`) are scored here too (:func:`rollout_metrics`):
errors at horizon h are the state errors exactly h seconds after t0 — norm of
the body velocity error [m/s], norm of the body rate error [rad/s], angle of the
error rotation between predicted and logged attitude [deg], norm of the world
position error [m] — RMS over the rollouts still inside the envelope.

Axis legend: E examples, R rollouts, S rollout steps.
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax.numpy as jnp
import numpy as np

from helijax import features, models, outputs, rollout
from helijax.configs import ROLLOUT, RolloutConfig
from helijax.dynamics import F_NAMES
from helijax.errors import HelijaxError
from helijax.models import predict_split, stepping

ERROR_NAMES = ("v", "w", "attitude", "position")
ERROR_UNITS = {"v": "m/s", "w": "rad/s", "attitude": "deg", "position": "m"}

BASELINE = "linear-accel"


def _rms(err_Ex6: np.ndarray) -> dict[str, float]:
    mse = np.mean(err_Ex6 * err_Ex6, axis=0)
    out = {name: float(np.sqrt(m)) for name, m in zip(F_NAMES, mse, strict=True)}
    out["overall"] = float(np.sqrt(np.mean(mse)))
    return out


def _nrmse(err_Ex6: np.ndarray, target_Ex6: np.ndarray) -> dict[str, float | None]:
    """RMS over target std per component; None where the target is constant (undefined)."""
    rms = np.sqrt(np.mean(err_Ex6 * err_Ex6, axis=0))
    std = np.std(target_Ex6, axis=0)
    vals = [float(r / s) if s > 0 else None for r, s in zip(rms, std, strict=True)]
    out = dict(zip(F_NAMES, vals, strict=True))
    known = [v for v in vals if v is not None]
    out["overall"] = float(np.sqrt(np.mean(np.square(known)))) if known else None
    return out


def _fit_percent(nrmse: dict) -> dict[str, float | None]:
    return {k: None if v is None else 100.0 * (1.0 - v) for k, v in nrmse.items()}


def evaluate_predictions(pred_Ex6, target_Ex6, maneuver_E, maneuver_names, split_name: str) -> dict:
    """One model's metrics entry: RMS, NRMSE, fit % per component, overall, and per maneuver.

    Maneuvers with no examples in the split are listed under
    ``"empty_maneuvers"`` rather than given undefined numbers.
    """
    pred = np.asarray(pred_Ex6, np.float64)
    target = np.asarray(target_Ex6, np.float64)
    maneuver = np.asarray(maneuver_E)
    if pred.shape != target.shape or pred.ndim != 2 or pred.shape[1] != len(F_NAMES):
        raise HelijaxError(f"predictions {pred.shape} and targets {target.shape} must both be [E, {len(F_NAMES)}]")
    if maneuver.shape != (pred.shape[0],):
        raise HelijaxError(f"maneuver labels {maneuver.shape} do not match {pred.shape[0]} examples")
    if pred.shape[0] == 0:
        raise HelijaxError(f"split '{split_name}' has no examples to evaluate")
    err = pred - target
    nrmse = _nrmse(err, target)
    per_maneuver, empty = {}, []
    for m, name in enumerate(maneuver_names):
        sel = maneuver == m
        if not np.any(sel):
            empty.append(name)
            continue
        per_maneuver[name] = dict(_rms(err[sel]), n_examples=int(np.sum(sel)))
    return {
        "split": split_name,
        "rms": _rms(err),
        "nrmse": nrmse,
        "fit_percent": _fit_percent(nrmse),
        "per_maneuver": per_maneuver,
        "empty_maneuvers": empty,
        "n_examples": int(pred.shape[0]),
    }


def evaluate_model(spec, params, prepared, split_name: str = "test") -> dict:
    """Predict ``prepared.splits[split_name]`` with a registry model and evaluate it."""
    if split_name not in prepared.splits:
        raise HelijaxError(f"unknown split '{split_name}' (known: {', '.join(prepared.splits)})")
    split = prepared.splits[split_name]
    if split.num_examples == 0:
        raise HelijaxError(f"split '{split_name}' has no examples (parts shorter than {prepared.horizon_s} s?)")
    pred = predict_split(spec.predict_window, params, split)
    target = np.asarray(features.at_index(split.f, split.index))
    return evaluate_predictions(pred, target, split.example_maneuver(), prepared.maneuver_names, split_name)


one_step_rms = models.one_step_rms  # per-component one-step RMS of f on a split: [6]


def _improvement(rms: float, base: float) -> float | None:
    return None if base <= 0 else 100.0 * (1.0 - rms / base)


def improvement_over(metrics: dict, base: str = BASELINE) -> dict:
    """Improvement % in RMS of every model over ``base``: ``{model: {component|overall: %, "per_maneuver": …}}``.

    Positive means smaller error than ``base`` (the paper's "58 % overall").
    """
    if base not in metrics:
        raise HelijaxError(f"no '{base}' entry to compare against (have: {', '.join(metrics) or 'none'})")
    ref = metrics[base]
    out = {}
    for model, entry in metrics.items():
        imp = {k: _improvement(v, ref["rms"][k]) for k, v in entry["rms"].items()}
        imp["per_maneuver"] = {
            m: {k: _improvement(vals[k], ref["per_maneuver"][m][k]) for k in ("fv_z", "overall")}
            for m, vals in entry["per_maneuver"].items()
            if m in ref["per_maneuver"]
        }
        out[model] = imp
    return out


F_V = F_NAMES[:3]  # the linear accelerations: f_ω is predictable by differencing the ω in the window


def mean_improvement(metrics: dict, base: str = BASELINE) -> dict:
    """Mean over components of the improvement % over ``base``: ``{model: {"all_six": %, "f_v": %}}``.

    ``all_six`` averages the six per-component improvements, ``f_v`` the three linear ones only (f_ω's
    improvement is mostly numerical differentiation of the window's ω, so f_v says more about the model).
    """
    imp = improvement_over(metrics, base)

    def mean(vals):
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    return {m: {"all_six": mean(i[c] for c in F_NAMES), "f_v": mean(i[c] for c in F_V)} for m, i in imp.items()}


def with_improvement(metrics: dict, base: str = BASELINE) -> dict:
    """``metrics`` with an ``"improvement_pct"`` entry per model when ``base`` is present (else unchanged)."""
    if base not in metrics:
        return metrics
    imp, mean = improvement_over(metrics, base), mean_improvement(metrics, base)
    return {model: dict(entry, improvement_pct=imp[model], mean_improvement_pct=mean[model])
            for model, entry in metrics.items()}


def first_nonfinite(tree, prefix: str = "") -> str | None:
    """The dotted key of the first NaN/inf number in a nested dict/list of metrics, or None."""
    if isinstance(tree, dict):
        items = tree.items()
    elif isinstance(tree, (list, tuple)):
        items = ((str(i), v) for i, v in enumerate(tree))
    elif isinstance(tree, (float, np.floating)) and not np.isfinite(tree):
        return f"{prefix[:-1]} = {float(tree)}"
    elif isinstance(tree, np.ndarray) and tree.dtype.kind == "f" and not np.all(np.isfinite(tree)):
        return f"{prefix[:-1]} holds NaN/inf"
    else:
        return None
    for k, v in items:
        found = first_nonfinite(v, f"{prefix}{k}.")
        if found:
            return found
    return None


def write_metrics(path, metrics: dict) -> None:
    """Write ``metrics`` as strict JSON, atomically; undefined values are None (null), a NaN/inf is refused.

    A non-finite metric means the model predicted NaN/inf: it is an error naming the metric, never a
    result (nothing is written).
    """
    bad = first_nonfinite(metrics)
    if bad is not None:
        raise HelijaxError(f"{path}: not written: metric {bad} is not finite (the model predicts NaN/inf)")
    outputs.write_text_atomic(path, json.dumps(outputs.jsonable(metrics), indent=1, allow_nan=False) + "\n")


def _fmt(v, digits: int = 3) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _maneuver_rows(metrics: dict) -> list[str]:
    seen = []
    for entry in metrics.values():
        seen += [m for m in entry["per_maneuver"] if m not in seen]
    return seen


def _per_maneuver_table(metrics: dict, key: str) -> list[str]:
    models = list(metrics)
    lines = ["| maneuver | " + " | ".join(models) + " |", "|---" * (len(models) + 1) + "|"]
    for m in _maneuver_rows(metrics):
        vals = [metrics[model]["per_maneuver"].get(m, {}).get(key) for model in models]
        lines.append(f"| {m} | " + " | ".join(_fmt(v) for v in vals) + " |")
    lines.append("| **all** | " + " | ".join(_fmt(metrics[model]["rms"][key]) for model in models) + " |")
    return lines


def _component_table(metrics: dict) -> list[str]:
    imp = improvement_over(metrics) if BASELINE in metrics else None
    cols = list(F_NAMES) + ["overall"]
    head = cols + (["Δ fv_z vs linear-accel", "Δ overall vs linear-accel"] if imp else [])
    lines = ["| model | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    for model, entry in metrics.items():
        cells = [_fmt(entry["rms"][k]) for k in cols]
        if imp:
            cells += [_fmt(imp[model]["fv_z"], 1) + " %", _fmt(imp[model]["overall"], 1) + " %"]
        lines.append(f"| {model} | " + " | ".join(cells) + " |")
    return lines


def markdown_table(metrics: dict) -> str:
    """Fig. 5 of the paper in numbers: up-down and overall RMS per maneuver, and RMS per component."""
    if not metrics:
        return "_no models evaluated_\n"
    split = next(iter(metrics.values()))["split"]
    n = {model: e["n_examples"] for model, e in metrics.items()}
    out = [
        f"## Up-down acceleration (fv_z) RMS per maneuver, {split} split [m/s²] (Fig. 5, bottom)",
        "",
        *_per_maneuver_table(metrics, "fv_z"),
        "",
        f"## Overall RMS per maneuver, {split} split (Fig. 5, top and middle)",
        "",
        *_per_maneuver_table(metrics, "overall"),
        "",
        f"## RMS per component, all maneuvers, {split} split (fv: m/s², fw: rad/s²)",
        "",
        *_component_table(metrics),
        "",
        "Examples per model: " + ", ".join(f"{m} {k}" for m, k in n.items()) + ".",
    ]
    empty = sorted({m for e in metrics.values() for m in e.get("empty_maneuvers", [])})
    if empty:
        out.append(f"Maneuvers with no {split} examples: {', '.join(empty)}.")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- rollouts


def state_errors(pred, true) -> dict[str, np.ndarray]:
    """Per-step error magnitudes ``[..., S + 1]`` (:func:`helijax.models.stepping.state_errors`), as float64."""
    errs = stepping.state_errors(jnp.asarray(pred), jnp.asarray(true))
    return {k: np.asarray(e, np.float64) for k, e in errs.items()}


def _rms_at(errs, alive, step: int) -> dict:
    """RMS of each error over the rollouts alive at ``step``; None (JSON null) when none survive.

    ``left`` is the fraction of all rollouts that have left the envelope by then.
    """
    keep = alive[:, step]
    out = {"n": int(keep.sum()), "diverged": int((~keep).sum()), "left": float(np.mean(~keep)) if keep.size else None}
    for k, e in errs.items():
        out[k] = float(np.sqrt(np.mean(e[keep, step] ** 2))) if keep.any() else None
    return out


def _block(errs, alive, steps: dict[str, int]) -> dict:
    return {h: _rms_at(errs, alive, n) for h, n in steps.items()}


def rollout_metrics(result: rollout.Rollout, maneuver_names, config: RolloutConfig = ROLLOUT) -> dict:
    """The ``rollout`` block of ``metrics.json`` for one model (JSON-ready, no NaN).

    Keys: ``units``; ``horizons`` {"0.5": {v, w, attitude, position, n, diverged}, …}
    over all rollouts; ``per_maneuver`` {name: same}; ``divergence`` (count,
    fraction, median time of divergence [s]); ``curve`` (RMS against horizon every
    ``curve_every_s``, for the figure); ``num_rollouts``. Wall times are not
    metrics (they differ between any two runs): :func:`evaluate_rollouts` returns
    them beside the blocks.
    """
    errs = state_errors(result.pred, result.true)
    rate = 1.0 / result.dt
    # horizons past the rollouts' length (a shortened config keeping the default horizons) are not reported
    steps = {f"{h:g}": n for h in config.report_horizons_s if (n := features.lags_for(h, rate)) < result.alive.shape[1]}
    per_man = {}
    for m in np.unique(result.maneuver):
        sel = result.maneuver == m
        per_man[str(maneuver_names[m])] = _block({k: e[sel] for k, e in errs.items()}, result.alive[sel], steps)
    diverged = ~result.alive[:, -1]
    first_bad = np.argmin(result.alive, axis=1) * result.dt
    every = max(1, int(round(config.curve_every_s * rate)))
    curve_steps = list(range(0, result.alive.shape[1], every))
    curve = {"t_s": [n * result.dt for n in curve_steps]}
    rows = [_rms_at(errs, result.alive, n) for n in curve_steps]
    curve.update({k: [r[k] for r in rows] for k in (*ERROR_NAMES, "n")})
    return {
        "units": dict(ERROR_UNITS),
        "num_rollouts": int(result.alive.shape[0]),
        "horizons": _block(errs, result.alive, steps),
        "per_maneuver": per_man,
        "divergence": {
            "count": int(diverged.sum()),
            "fraction": float(diverged.mean()),
            "median_time_s": float(np.median(first_bad[diverged])) if diverged.any() else None,
            "envelope": dataclasses.asdict(config.envelope),
        },
        "curve": curve,
    }


def evaluate_rollouts(fitted: dict, split, maneuver_names, config: RolloutConfig = ROLLOUT) -> dict:
    """``{name: rollout_metrics}`` for ``fitted`` = ``{name: (predict_window_fn, params)}``, and the wall times.

    ``config``'s envelope must be resolved (:func:`helijax.rollout.with_envelope`)."""
    out, wall, t0 = {}, {}, time.perf_counter()
    for name, (fn, params) in fitted.items():
        result = rollout.rollout_parts(fn, params, split, config)
        out[name], wall[name] = rollout_metrics(result, maneuver_names, config), result.wall_s
    return {"models": out, "config": rollout_config_json(config), "wall_s": wall,
            "total_wall_s": time.perf_counter() - t0}


def evaluate_model_rollouts(spec, params, prepared, split_name: str = "test", config: RolloutConfig = ROLLOUT) -> dict:
    """:func:`rollout_metrics` of a registry model's rollouts on ``prepared.splits[split_name]`` (the envelope, where
    ``config`` names none, from ``prepared``'s training split)."""
    config = rollout.with_envelope(config, prepared.splits["train"])
    result = rollout.rollout_parts(spec.predict_window, params, prepared.splits[split_name], config)
    return rollout_metrics(result, prepared.maneuver_names, config)


def group_rms(rms: dict, names=F_V) -> float:
    """RMS over a group of components (e.g. f_v) from per-component RMS: sqrt(mean_k RMS_k²)."""
    return float(np.sqrt(np.mean([rms[n] ** 2 for n in names])))


def score_line(entry: dict) -> str:
    """One line of a model's one-step and free-run scores, for the command line."""
    rms = entry["rms"]
    text = f"one-step RMS overall {rms['overall']:.4g}, f_v {group_rms(rms):.4g} m/s², fv_z {rms['fv_z']:.4g}"
    roll = entry.get("rollout")
    if roll:
        cells = [f"{h} s {_fmt(b['position'], 2)} m / {_fmt(b['v'], 2)} m/s / {_fmt(b['attitude'], 1)}°"
                 for h, b in roll["horizons"].items()]
        text += (f"; free run pos / v / att at {', '.join(cells)}; "
                 f"{100 * roll['divergence']['fraction']:.1f} % left the envelope")
    return text


def rollout_config(seconds: float, base: RolloutConfig = ROLLOUT) -> RolloutConfig:
    """``base``'s rollout settings, shortened or lengthened to ``seconds`` (horizons past it are dropped)."""
    horizons = tuple(h for h in base.report_horizons_s if h < seconds) + (seconds,)
    return dataclasses.replace(base, horizon_s=seconds, report_horizons_s=horizons)


def rollout_config_json(config: RolloutConfig) -> dict:
    d = dataclasses.asdict(config)
    d["report_horizons_s"] = list(config.report_horizons_s)
    return d
