"""Hyper-parameter studies of the paper: hidden units N (Fig. 6), horizon H, initialisation (Section V-C).

Each ``run_*`` function takes a :class:`~helijax.configs.StudyConfig`, trains what
it needs, writes ``OUT/<name>.json`` and a PNG, and returns the rows; the
scripts in ``experiments/`` only parse flags and call them.
"""

from __future__ import annotations

import json
import os
import time

import jax
import numpy as np

from helijax import configs, evaluation, features, plots
from helijax.data import pipeline


def init_activity(prepared, recipe, key, raw_inputs: bool = True) -> np.ndarray:
    """Per-unit activity over the training set right after initialisation (Fig. 4): ``[6 · N]``.

    ``raw_inputs`` measures the units on raw windows p_t, the paper's setting
    (its Gaussian units see unstandardised inputs); otherwise in the recipe's
    own input units.
    """
    import dataclasses

    from helijax import training
    from helijax.models import relu

    if raw_inputs:
        recipe = dataclasses.replace(recipe, standardise=False)
    train = prepared.splits["train"]
    base = relu.base_fit(prepared)
    width = (train.num_lags + 1) * features.XY_SIZE
    mean_D, inv_std_D = np.zeros(width, np.float32), np.ones(width, np.float32)
    if recipe.standardise:
        mean_D, inv_std_D = training.window_moments(train)
    data = training.make_train_data(train, base, mean_D, inv_std_D)
    heads = relu.fold_standardisation(training.init_heads(data, recipe, key), data.mean_D, data.inv_std_D)
    return np.asarray(relu.unit_activity_on_split({"heads": heads}, train)).reshape(-1)


def relu_recipe(config: configs.StudyConfig, recipe_name: str, **overrides):
    """The ReLU recipe of a study: ``recipe_name`` with the config's N (and steps, when set)."""
    from helijax import training

    overrides.setdefault("hidden_units", config.relu_hidden_units)
    steps = overrides.pop("steps", config.relu_steps)
    return with_steps(training.Recipe.named(recipe_name, **overrides), steps).validate()


def with_steps(recipe, steps: int | None):
    """``recipe`` shortened to ``steps``, keeping the schedule's shape and whole chunks."""
    import dataclasses

    if steps is None or steps == recipe.steps:
        return recipe
    chunk = min(recipe.chunk, steps)
    steps = max(chunk, steps // chunk * chunk)
    every = max(chunk, (steps // 4) // chunk * chunk)  # validate (and checkpoint) four times a run
    return dataclasses.replace(recipe, steps=steps, chunk=chunk, decay_step=max(1, steps // 2),
                               warmup_steps=min(recipe.warmup_steps, steps // 10), eval_every=every,
                               checkpoint_every=every)


def fit_relu(prepared, recipe, key, progress: bool = True):
    """Train relu-net; ``-> (params, FitReport, seconds)``."""
    from helijax import training

    t0 = time.perf_counter()
    params, report = training.fit(prepared, recipe, key, progress=progress)
    return params, report, time.perf_counter() - t0


def rms(spec, params, prepared, split_name: str) -> dict:
    """RMS per component and overall of a fitted model on one split."""
    return evaluation.evaluate_model(spec, params, prepared, split_name)["rms"]


def sweep_hidden_units(prepared, config, recipe_name, grid, steps, key, progress=False) -> list[dict]:
    """Train and validation RMS against N (Fig. 6), one trained model per grid point."""
    from helijax import models

    spec = models.get("relu-net")
    rows = []
    for i, n in enumerate(grid):
        recipe = relu_recipe(config, recipe_name, hidden_units=int(n), steps=steps)
        params, _, seconds = fit_relu(prepared, recipe, jax.random.fold_in(key, i), progress)
        train, val = rms(spec, params, prepared, "train"), rms(spec, params, prepared, "val")
        rows.append({"hidden_units": int(n), "steps": recipe.steps, "seconds": seconds,
                     "train_rms": train["overall"], "val_rms": val["overall"],
                     "train_rms_fv_z": train["fv_z"], "val_rms_fv_z": val["fv_z"]})
        print(f"  N = {n}: train {train['overall']:.3f}, val {val['overall']:.3f} ({seconds:.0f} s)", flush=True)
    return rows


def sweep_horizon(parts, config, recipe_name, grid_s, steps, seed, key, progress=False) -> list[dict]:
    """Validation RMS of the lag models and relu-net against the horizon H (same split for every H)."""
    from helijax import models

    rows = []
    for i, h in enumerate(grid_s):
        prepared = pipeline.prepare(parts, config.rate_hz, float(h), seed, config.split_sizes)
        row = {"horizon_s": float(h), "num_lags": prepared.num_lags}
        for name in ("linear-lag", "quadratic-lag", "linear-lag-states"):
            spec = models.get(name)
            row[name] = rms(spec, spec.fit(prepared, None, None), prepared, "val")
        recipe = relu_recipe(config, recipe_name, steps=steps)
        params, _, seconds = fit_relu(prepared, recipe, jax.random.fold_in(key, i), progress)
        row["relu-net"] = rms(models.get("relu-net"), params, prepared, "val")
        row["relu_seconds"] = seconds
        rows.append(row)
        names = ("linear-lag", "quadratic-lag", "linear-lag-states", "relu-net")
        print(f"  H = {h:g} s: " + ", ".join(f"{m} {row[m]['overall']:.3f}" for m in names), flush=True)
    return rows


def ablate_init(prepared, config, recipe_name, hidden_units, steps, key, progress=False, trained=None) -> dict:
    """Gaussian vs exemplar initialisation (Section V-C): activity at init and validation RMS after training.

    ``trained`` maps an init name to params already trained with exactly this
    recipe (e.g. the study's main run), which are then reused, not retrained.
    """
    from helijax import models
    from helijax.plots import dead_or_saturated_fraction

    spec = models.get("relu-net")
    out = {"hidden_units": int(hidden_units)}
    for i, init in enumerate(("exemplar", "gaussian")):
        recipe = relu_recipe(config, recipe_name, hidden_units=int(hidden_units), init=init, steps=steps)
        act = init_activity(prepared, recipe, jax.random.fold_in(key, 20 + i))
        if trained and init in trained:
            params, seconds = trained[init], None
        else:
            params, _, seconds = fit_relu(prepared, recipe, jax.random.fold_in(key, 30 + i), progress)
        val = rms(spec, params, prepared, "val")
        out[init] = {"val_rms": val["overall"], "val_rms_fv_z": val["fv_z"], "seconds": seconds,
                     "useless_units_pct": 100.0 * dead_or_saturated_fraction(act),
                     "activity_min": float(act.min()), "activity_max": float(act.max()), "activity": act.tolist()}
        print(f"  {init}: val {val['overall']:.3f}, units always on/off at init "
              f"{out[init]['useless_units_pct']:.1f} %", flush=True)
    return out


# ----------------------------------------------------------------------------- the experiment entry points


def _prepared(config, seed, data_dir, cache_root, progress):
    from helijax import study

    parts, path = study.load_or_simulate(config, seed, data_dir, cache_root, progress)
    return parts, path, pipeline.prepare(parts, config.rate_hz, config.horizon_s, seed, config.split_sizes)


def _write(out_dir, name, payload) -> str:
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"{name}.json")
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=1)
    print(f"wrote {path}")
    return path


def run_hidden_units(config, seed=0, recipe="fast", data_dir=None, out_dir="reports", cache_root="data",
                     progress=True) -> dict:
    """`make sweep-hidden-units`: Fig. 6 over ``config.sweep_hidden_units``."""
    _, path, prepared = _prepared(config, seed, data_dir, cache_root, progress)
    rows = sweep_hidden_units(prepared, config, recipe, config.sweep_hidden_units, config.sweep_steps,
                              jax.random.PRNGKey(seed), progress)
    png = plots.fig6_hidden_units([r["hidden_units"] for r in rows], [r["train_rms"] for r in rows],
                                  [r["val_rms"] for r in rows], os.path.join(out_dir, "sweep_hidden_units.png"),
                                  seconds=[r["seconds"] for r in rows])
    payload = {"config": config.name, "seed": seed, "recipe": recipe, "data": path, "rows": rows, "figure": str(png)}
    _write(out_dir, "sweep_hidden_units", payload)
    return payload


def run_horizon(config, seed=0, recipe="fast", data_dir=None, out_dir="reports", cache_root="data",
                progress=True) -> dict:
    """`make sweep-horizon`: validation RMS against H for the lag models and relu-net."""
    from helijax import study

    parts, path = study.load_or_simulate(config, seed, data_dir, cache_root, progress)
    rows = sweep_horizon(parts, config, recipe, config.sweep_horizon_s, config.sweep_steps, seed,
                         jax.random.PRNGKey(seed), progress)
    models_ = ("linear-lag", "quadratic-lag", "linear-lag-states", "relu-net")
    png = plots.horizon_sweep(np.array([r["horizon_s"] for r in rows]),
                              {m: np.array([r[m]["fv_z"] for r in rows]) for m in models_},
                              os.path.join(out_dir, "sweep_horizon.png"), "validation RMS, up-down fv_z (m/s²)")
    payload = {"config": config.name, "seed": seed, "recipe": recipe, "data": path, "rows": rows, "figure": str(png)}
    _write(out_dir, "sweep_horizon", payload)
    return payload


def run_init(config, seed=0, recipe="fast", data_dir=None, out_dir="reports", cache_root="data",
             progress=True) -> dict:
    """`make ablate-init`: gaussian vs exemplar at ``config.init_ablation_hidden_units``."""
    _, path, prepared = _prepared(config, seed, data_dir, cache_root, progress)
    steps = config.relu_steps if config.init_ablation_steps is None else config.init_ablation_steps
    result = ablate_init(prepared, config, recipe, config.init_ablation_hidden_units, steps,
                         jax.random.PRNGKey(seed), progress)
    png = plots.fig4_activity({k: np.asarray(result[k]["activity"]) for k in ("gaussian", "exemplar")},
                              os.path.join(out_dir, "ablate_init.png"))
    payload = {"config": config.name, "seed": seed, "recipe": recipe, "data": path, "result": result,
               "figure": str(png)}
    _write(out_dir, "ablate_init", payload)
    return payload
