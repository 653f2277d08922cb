"""Time to accuracy: validation RMS against wall time of relu-net, relu-deep and the MLP, fitted side by side.

On the paper preset and on the ``rmax`` and ``450`` airframes (each the simulator's
``paper`` preset flown by that airframe), every model is fitted in this one process,
one after another, and its validation curve is read against the wall clock from the
call of its fit (data preparation, closed-form base, planning and checks included):

* ``t_pass_mlp_s``: when relu-net's best-so-far validation RMS first reaches the MLP's
  final one;
* ``t_99_s``: when it first has 99 % of its own final gain over its start (the base);
* the final validation and test RMS (fp32, whole splits) and the fit time.

relu-net runs twice on the paper preset: ``relu-net`` is the ``fast`` recipe
(planned within its work budget, :mod:`helijax.training.relu_budget`); ``relu-net-fixed`` is the ``fast``
recipe as it was before the budget (20 000 steps, the whole validation split
every 2 000). Curves of budgeted relu-net are scored on its fixed validation
subsample, the others on the whole split; final numbers are all whole-split.
The scaling part fits every model on 6, 25 and 100 % of the paper preset's training
parts and on the ``paper-4x`` preset, and gives the slope of log fit time on log
training windows. ``quick`` shrinks everything to the tiny preset (a smoke run).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time

import jax
import numpy as np

from helijax import configs, evaluation, models, plots
from helijax.data import pipeline
from helijax.sim import cache
from helijax.sweeps import keep_training_parts
from helijax.training import fit as fit_model
from helijax.training import mlp as mlp_training
from helijax.training import relu_deep, relu_fit

AIRFRAMES = ("n9", "rmax", "450")
SCALING_FRACTIONS = (0.06, 0.25, 1.0)
SCALING_PRESET = "paper-4x"
CLOSED = ("linear-accel", "linear-lag", "quadratic-lag", "linear-lag-states")


def overall(rms) -> float:
    return float(np.sqrt(np.mean(np.square(np.asarray(rms, np.float64)))))


def fixed_fast_recipe(config) -> configs.ReluRecipe:
    """``fast`` as it was before the budget: 20 000 steps, no subsample, no early stop (the 'before' row)."""
    return configs.fast_recipe(hidden_units=config.relu_hidden_units, steps=20_000, batch_size=100,
                               learning_rate=1e-3, chunk=500, eval_every=2_000, checkpoint_every=2_000,
                               work_budget=None, val_rows=0, patience=0, output_init="zero",
                               matmul_dtype="bfloat16").validate()


def timed_fit(name: str, prepared, config, key) -> dict:
    """Fit ``name``; ``-> {"params", "report", "fit_s", "curve": [(seconds, best-so-far overall val RMS)]}``."""
    ticks = {}
    t0 = time.perf_counter()
    on_chunk = lambda step: ticks.__setitem__(step, time.perf_counter() - t0)  # noqa: E731
    fitter = {"relu-net": relu_fit.fit, "relu-deep": relu_deep.fit, "mlp": mlp_training.fit}[name]
    params, report = fitter(pipeline.without_fits(prepared), config, key, progress=False, on_chunk=on_chunk)
    fit_s = time.perf_counter() - t0
    start_s = getattr(report, "setup_s", None) or math.nan  # when the untrained start was ready (relu-net says)
    best, curve = None, []
    for h in report.history:
        if "val" not in h:
            continue
        val = np.asarray(h["val"], np.float64)
        best = val if best is None else np.minimum(best, val)
        curve.append((float(ticks.get(h["step"], start_s)), overall(best)))
    return {"params": params, "report": report, "fit_s": fit_s, "curve": curve}


def first_time(curve, below: float) -> float | None:
    """The first known time the curve is at or below ``below`` (None: never)."""
    return next((t for t, v in curve if v <= below and math.isfinite(t)), None)


def scores(name: str, params, prepared) -> dict:
    spec = models.get(name)
    return {split: evaluation.evaluate_model(spec, params, prepared, split)["rms"] for split in ("val", "test")}


def airframe_row(prepared, config, key, with_fixed: bool) -> dict:
    """Every trained model on one data set, side by side."""
    runs = {"mlp": ("mlp", config.mlp, 6), "relu-net": ("relu-net", config.recipe("fast"), 1),
            "relu-deep": ("relu-deep", config.deep, 4)}
    if with_fixed:
        runs["relu-net-fixed"] = ("relu-net", fixed_fast_recipe(config), 1)
    out = {}
    for label, (name, cfg, fold) in runs.items():
        fit = timed_fit(name, prepared, cfg, jax.random.fold_in(key, fold))
        s = scores(name, fit["params"], prepared)
        out[label] = {"fit_s": fit["fit_s"], "curve": fit["curve"], "val_rms": s["val"]["overall"],
                      "test_rms": s["test"]["overall"], "test_fv_z": s["test"]["fv_z"],
                      "choice": getattr(fit["report"], "choice", None)}
        print(f"  {label}: {fit['fit_s']:.1f} s, val {s['val']['overall']:.4f}, test {s['test']['overall']:.4f}",
              flush=True)
    mlp_val, mlp_s = out["mlp"]["val_rms"], out["mlp"]["fit_s"]
    for label in ("relu-net", "relu-net-fixed", "relu-deep"):
        if label not in out:
            continue
        row = out[label]
        start, end = row["curve"][0][1], row["curve"][-1][1]
        row["t_pass_mlp_s"] = first_time(row["curve"], mlp_val)
        row["t_99_s"] = first_time(row["curve"], start - 0.99 * (start - end))
        row["pass_mlp_within_half_mlp_time"] = row["t_pass_mlp_s"] is not None and row["t_pass_mlp_s"] <= 0.5 * mlp_s
        row["t_99_within_mlp_time"] = row["t_99_s"] is not None and row["t_99_s"] <= mlp_s
    return out


def scaling(config, key, quick: bool) -> dict:
    """Fit time of every model against the number of training windows, and each model's log-log slope."""
    p = config.protocol
    sets = []
    parts, _ = cache.load_or_simulate(config.sim_preset, 0, None, cache.DEFAULT_ROOT, False, "n9", config.sim_via)
    full = pipeline.prepare(parts, p.rate_hz, p.horizon_s, 0, p.split)
    sets += [(f"{round(100 * f)} %", keep_training_parts(full, f, 0)) for f in SCALING_FRACTIONS]
    if not quick:
        big, _ = cache.load_or_simulate(SCALING_PRESET, 0, None, cache.DEFAULT_ROOT, True, "n9", config.sim_via)
        sets.append(("4x preset", pipeline.prepare(big, p.rate_hz, p.horizon_s, 0, p.split)))
    trained = {"mlp": config.mlp, "relu-net": config.recipe("fast"), "relu-deep": config.deep}
    rows = []
    for label, prepared in sets:
        row = {"data": label, "train_windows": prepared.splits["train"].num_examples, "fit_s": {}}
        for name in CLOSED + tuple(trained):
            t0 = time.perf_counter()
            cfg = trained.get(name, config.linear)
            fit_model(name, pipeline.without_fits(prepared), cfg, jax.random.fold_in(key, 9))
            row["fit_s"][name] = time.perf_counter() - t0
        print(f"  {label}: " + ", ".join(f"{m} {s:.1f} s" for m, s in row["fit_s"].items()), flush=True)
        rows.append(row)
    x = np.log([r["train_windows"] for r in rows])
    slopes = {m: float(np.polyfit(x, np.log([r["fit_s"][m] for r in rows]), 1)[0]) for m in rows[0]["fit_s"]}
    return {"rows": rows, "slope_log_fit_s_per_log_windows": slopes}


def run(quick: bool = False, out_dir: str = "bench") -> dict:
    config = configs.tiny() if quick else configs.paper()
    if quick:
        config = dataclasses.replace(config, mlp=configs.tiny_mlp())
    p, key = config.protocol, jax.random.PRNGKey(0)
    result = {"airframes": {}}
    for vehicle in AIRFRAMES[:1] if quick else AIRFRAMES:
        print(f"[time_to_accuracy] {vehicle}", flush=True)
        parts, _ = cache.load_or_simulate(config.sim_preset, 0, None, cache.DEFAULT_ROOT, False, vehicle,
                                          config.sim_via)
        prepared = pipeline.prepare(parts, p.rate_hz, p.horizon_s, 0, p.split)
        result["airframes"][vehicle] = airframe_row(prepared, config, key, with_fixed=vehicle == "n9")
    print("[time_to_accuracy] scaling", flush=True)
    result["scaling"] = scaling(config, key, quick)
    os.makedirs(out_dir, exist_ok=True)
    result["figure"] = str(plots.time_to_accuracy(result, os.path.join(out_dir, "time_to_accuracy.png")))
    return result


def summary_lines(result: dict) -> list[str]:
    """The closing-note table: per airframe and model, fit time, the two times, final val/test RMS."""
    lines = ["| data | model | fit [s] | passes MLP val at [s] | 99 % of own gain at [s] | val RMS | test RMS |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for vehicle, rows in result["airframes"].items():
        for label, r in rows.items():
            fmt = lambda v: "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.1f}"  # noqa: E731
            lines.append(f"| {vehicle} | {label} | {r['fit_s']:.1f} | {fmt(r.get('t_pass_mlp_s'))} | "
                         f"{fmt(r.get('t_99_s'))} | {r['val_rms']:.4f} | {r['test_rms']:.4f} |")
    return lines
