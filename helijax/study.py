"""The paper's whole study as one function: data, every model, evaluation, figures, report.

``helijax reproduce`` (and ``make reproduce``) call :func:`run_study`. Stages:

1. data — the simulator's preset (cached under ``data/`` by a hash of its
   recipe and seed) or a dataset directory (``--data``, e.g. from
   ``helijax import-stanford``);
2. the protocol of Section V (50 Hz, H = 0.5 s, 10 s parts split by part);
3. the baselines of Section III and the extended Linear Lag ablation;
4. the ReLU Network Model (Eq. 6–8) with the chosen recipe;
5. the initialisation ablation (Section V-C, Fig. 4);
6. train / validation RMS against N (Fig. 6);
7. beyond the paper: ``relu-deep`` and its multi-step fine-tune;
8. multi-step rollouts of every model;
9. figures and ``report.md``.

No number in the report is typed in: each comes from this run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time

import jax
import numpy as np

from helijax import configs, evaluation, features, plots, sweeps
from helijax.data import dataset, pipeline

BASELINES = ("linear-accel", "linear-lag", "quadratic-lag", "linear-lag-states")
PAPER_NUMBERS = {  # Punjani & Abbeel 2015, Section V (for the report's side-by-side column)
    "improvement_overall_pct": 58.0,
    "improvement_fv_z_pct": 60.0,
    "linear_accel_fv_z": 6.62,  # m/s², test RMS
    "relu_fv_z": 2.66,  # m/s², test RMS
    "ext_linear_lag_gain_fv_z_pct": 2.3,
    "init_val_rms_gaussian": 4.27,  # m/s², 5000 units
    "init_val_rms_exemplar": 2.70,  # m/s², 5000 units
    "gaussian_useless_units_pct": 56.0,
}


class Stages:
    """Stage-by-stage progress on stdout and the wall time of each stage."""

    def __init__(self, total: int, verbose: bool = True):
        self.total, self.verbose, self.done, self.seconds = total, verbose, 0, {}

    def run(self, name: str, fn, *args, **kwargs):
        self.done += 1
        if self.verbose:
            print(f"[{self.done}/{self.total}] {name} ...", flush=True)
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.seconds[name] = time.perf_counter() - t0
        if self.verbose:
            print(f"[{self.done}/{self.total}] {name}: {self.seconds[name]:.1f} s", flush=True)
        return out


# ----------------------------------------------------------------------------- data


def sim_cache_dir(cache_root: str, preset_name: str, seed: int) -> str:
    """Where the simulator's ``preset_name`` with ``seed`` is cached: keyed by a hash of its recipe."""
    from helijax import sim

    recipe = repr((sim.get_preset(preset_name), sim.VehicleParams(), sim.PilotParams(), seed))
    digest = hashlib.sha1(recipe.encode()).hexdigest()[:10]
    return os.path.join(cache_root, f"sim-{preset_name}-seed{seed}-{digest}")


def load_or_simulate(config: configs.StudyConfig, seed: int, data_dir: str | None, cache_root: str,
                     progress: bool = True) -> tuple[dataset.Parts, str]:
    """The study's data: ``data_dir`` if given, else the simulator's preset (generated once, then reused)."""
    if data_dir:
        return dataset.load_dataset(data_dir), os.path.abspath(data_dir)
    from helijax import sim

    path = sim_cache_dir(cache_root, config.sim_preset, seed)
    if os.path.isfile(os.path.join(path, "dataset.json")):
        return dataset.load_dataset(path), path
    parts = sim.simulate(sim.get_preset(config.sim_preset), seed, progress=progress)
    dataset.save_dataset(parts, path)
    return parts, path


# ----------------------------------------------------------------------------- models


# ----------------------------------------------------------------------------- figures


def difficult_test_parts(split, pred_Ex6, target_Ex6, count: int) -> list[int]:
    """Indices (within the split) of the ``count`` parts with the largest up-down error, one per maneuver."""
    part_E = np.asarray(split.index[:, 0])
    err = (pred_Ex6[:, 2] - target_Ex6[:, 2]) ** 2
    rms = np.array([np.sqrt(err[part_E == p].mean()) if np.any(part_E == p) else -1.0
                    for p in range(split.parts.num_parts)])
    chosen, seen = [], set()
    for p in np.argsort(-rms):
        m = int(split.parts.maneuver[p])
        if rms[p] >= 0 and m not in seen:
            chosen.append(int(p))
            seen.add(m)
        if len(chosen) == count:
            break
    return chosen


def figure_3(out_dir, prepared, preds: dict, target_Ex6, count: int) -> str:
    test = prepared.splits["test"]
    chosen = difficult_test_parts(test, preds["linear-accel"], target_Ex6, count)
    part_E, t_E = np.asarray(test.index[:, 0]), np.asarray(test.index[:, 1])
    ts, obs, titles = [], [], []
    per_model = {m: [] for m in preds}
    for p in chosen:
        sel = part_E == p
        ts.append(np.asarray(test.parts.t[p, t_E[sel]]) - float(test.parts.t[p, 0]))
        obs.append(target_Ex6[sel, 2])
        titles.append(f"{prepared.maneuver_names[test.parts.maneuver[p]]} ({test.parts.source[p]})")
        for m in preds:
            per_model[m].append(preds[m][sel, 2])
    return str(plots.fig3_updown(ts, obs, per_model, titles, os.path.join(out_dir, "fig3_updown.png")))


def figure_7(out_dir, prepared, relu_params, key, num_units: int) -> str:
    from helijax.models import relu

    test = prepared.splits["test"]
    part_E = np.asarray(test.index[:, 0])
    p = int(part_E[np.argmax(np.bincount(part_E))])  # a full-length test part
    idx = test.index[part_E == p]
    win = features.window(test.xy, idx, test.num_lags)
    act_ExN = np.asarray(relu.hidden_activations(relu_params, win))[2]  # the up-down head
    active = np.flatnonzero(act_ExN.max(axis=0) > 0)
    pool = active if active.size >= num_units else np.arange(act_ExN.shape[1])
    units = np.sort(np.asarray(jax.random.choice(key, pool.size, (min(num_units, pool.size),), replace=False)))
    t = np.asarray(test.parts.t[p, idx[:, 1]]) - float(test.parts.t[p, 0])
    return str(plots.fig7_activations(t, act_ExN[:, pool[units]], os.path.join(out_dir, "fig7_activations.png"),
                                      max_units=num_units))


# ----------------------------------------------------------------------------- the study


class Results:
    """Every fitted model of a study with its test-split predictions and metrics, by name."""

    def __init__(self, prepared):
        self.prepared, self.test = prepared, prepared.splits["test"]
        self.target = np.asarray(features.at_index(self.test.f, self.test.index))
        self.fitted, self.preds, self.metrics = {}, {}, {}

    def add(self, name, spec, params):
        """Predict the test split with a fitted model and keep its predictions and metrics."""
        self.fitted[name] = (spec, params)
        self.preds[name] = spec.predict(params, self.test)
        self.metrics[name] = evaluation.evaluate_predictions(
            self.preds[name], self.target, self.test.example_maneuver(), self.prepared.maneuver_names, "test")


def run_study(config: configs.StudyConfig, *, seed: int = 0, recipe: str = "fast", data_dir: str | None = None,
              out_root: str = "reports", cache_root: str = "data", progress: bool = True,
              extensions: bool = True) -> str:
    """Run the whole study and write ``OUT/<run>/`` (report.md, metrics.json, figures); returns that path."""
    from helijax import models
    from helijax.models import relu

    stages = Stages(total=9 if extensions else 7)
    key = jax.random.PRNGKey(seed)
    parts, data_path = stages.run("data", load_or_simulate, config, seed, data_dir, cache_root, progress)
    label = os.path.basename(os.path.normpath(data_path))
    run_dir = os.path.join(out_root, f"{label}-{config.name}-{recipe}-seed{seed}")
    os.makedirs(run_dir, exist_ok=True)
    prepared = stages.run("protocol (50 Hz, H, split by part)", pipeline.prepare, parts, config.rate_hz,
                          config.horizon_s, seed, config.split_sizes)
    res = Results(prepared)

    def fit_baselines():
        for name in BASELINES:
            spec = models.get(name)
            res.add(name, spec, spec.fit(prepared, None, None))

    stages.run("baselines (Eq. 3-5, extended Linear Lag)", fit_baselines)

    main_recipe = sweeps.relu_recipe(config, recipe)
    relu_params, relu_report, relu_s = stages.run(f"relu-net (N = {main_recipe.hidden_units}, {recipe})",
                                                  sweeps.fit_relu, prepared, main_recipe,
                                                  jax.random.fold_in(key, 1), progress)
    res.add("relu-net", models.get("relu-net"), relu_params)
    relu.save(relu_params, os.path.join(run_dir, "relu-net"))

    ablation_steps = config.relu_steps if config.init_ablation_steps is None else config.init_ablation_steps
    # the main run doubles as the exemplar arm when the ablation's recipe is exactly its recipe
    same = sweeps.relu_recipe(config, recipe, hidden_units=config.init_ablation_hidden_units,
                              steps=ablation_steps) == main_recipe
    reuse = {"exemplar": relu_params} if same else None
    ablation = stages.run("init ablation (gaussian vs exemplar)", sweeps.ablate_init, prepared, config, recipe,
                          config.init_ablation_hidden_units, ablation_steps, jax.random.fold_in(key, 2),
                          progress, trained=reuse)
    sweep = stages.run("hidden-unit sweep (Fig. 6)", sweeps.sweep_hidden_units, prepared, config, recipe,
                       config.fig6_hidden_units, config.fig6_steps, jax.random.fold_in(key, 3))
    extra = {}
    if extensions:
        extra = stages.run("beyond the paper: relu-deep, multi-step fine-tune", fit_extensions, prepared, config,
                           key, res)
        extra["rollout"] = stages.run("multi-step rollouts of every model", rollouts, prepared, config, res)
    metrics = evaluation.with_improvement(res.metrics)
    figs = stages.run("figures", make_figures, run_dir, prepared, metrics, res.preds, res.target, relu_params,
                      ablation, sweep, extra, config, key)
    summary = {"config": dataclasses.asdict(config), "seed": seed, "recipe": dataclasses.asdict(main_recipe),
               "data": data_path, "data_meta": _jsonable(parts.meta), "num_parts": parts.num_parts,
               "split_parts": {k: s.parts.num_parts for k, s in prepared.splits.items()},
               "split_examples": {k: s.num_examples for k, s in prepared.splits.items()},
               "dropped_parts": prepared.dropped_parts, "relu_seconds": relu_s,
               "relu_best_val_rms": relu_report.best_val_rms, "ablation": ablation, "sweep": sweep,
               "extensions": {k: v for k, v in extra.items() if k != "rollout"}, "stage_seconds": stages.seconds,
               "figures": figs, "device": str(jax.devices()[0].device_kind)}
    evaluation.write_metrics(os.path.join(run_dir, "metrics.json"), metrics)
    with open(os.path.join(run_dir, "study.json"), "w") as fh:
        json.dump(_jsonable(summary), fh, indent=1)
    from helijax import report

    report.write_report(run_dir, metrics, summary)
    print(f"report: {os.path.join(run_dir, 'report.md')}  (total {sum(stages.seconds.values()) / 60:.1f} min)")
    return run_dir


def fit_extensions(prepared, config, key, res: Results) -> dict:
    """relu-deep and its multi-step fine-tune (issue 8), evaluated like every other model."""
    from helijax import models, multistep
    from helijax.models import deep

    spec = models.get("relu-deep")
    deep_cfg = deep.DeepConfig.tiny() if config.name == "tiny" else deep.DeepConfig()
    t0 = time.perf_counter()
    params = spec.fit(prepared, deep_cfg, jax.random.fold_in(key, 4))
    out = {"relu-deep": {"config": dataclasses.asdict(deep_cfg), "seconds": time.perf_counter() - t0}}
    ms_cfg = multistep.MultistepConfig()
    if config.name == "tiny":
        ms_cfg = dataclasses.replace(ms_cfg, rollout_steps=5, steps=100, batch_size=16, chunk_steps=50)
    t0 = time.perf_counter()
    tuned = multistep.fine_tune(params, prepared, ms_cfg, jax.random.fold_in(key, 5))
    out["relu-deep-multistep"] = {"config": _jsonable(dataclasses.asdict(ms_cfg)), "seconds": time.perf_counter() - t0}
    res.add("relu-deep", spec, params)
    res.add("relu-deep-multistep", spec, tuned)
    return out


def rollouts(prepared, config, res: Results) -> dict:
    """Multi-step rollouts of every fitted model on the test split; adds a ``rollout`` block to each metrics entry."""
    from helijax import rollout

    rcfg = rollout.RolloutConfig(horizon_s=max(config.rollout_horizons_s),
                                 report_horizons_s=tuple(config.rollout_horizons_s))
    block = rollout.evaluate_models({m: (spec.predict_window, p) for m, (spec, p) in res.fitted.items()},
                                    prepared.splits["test"], prepared.maneuver_names, rcfg)
    for m, b in block["models"].items():
        res.metrics[m]["rollout"] = b
    return {"config": block["config"], "total_wall_s": block["total_wall_s"]}


def make_figures(run_dir, prepared, metrics, preds, target, relu_params, ablation, sweep, extra, config, key):
    figs = {"fig3": figure_3(run_dir, prepared, {m: preds[m] for m in ("linear-accel", "relu-net")}, target,
                             config.fig3_parts)}
    figs["fig4"] = str(plots.fig4_activity({k: np.asarray(ablation[k]["activity"]) for k in ("gaussian", "exemplar")},
                                           os.path.join(run_dir, "fig4_activity.png")))
    paper_models = [m for m in metrics if m in BASELINES or m == "relu-net"]
    figs["fig5"] = str(plots.fig5_per_maneuver(metrics, os.path.join(run_dir, "fig5_updown.png"), models=paper_models))
    figs["fig5_components"] = str(plots.fig5_components(metrics, os.path.join(run_dir, "fig5_components.png")))
    figs["fig6"] = str(plots.fig6_hidden_units([r["hidden_units"] for r in sweep], [r["train_rms"] for r in sweep],
                                               [r["val_rms"] for r in sweep], os.path.join(run_dir, "fig6_hidden.png"),
                                               seconds=[r["seconds"] for r in sweep]))
    figs["fig7"] = figure_7(run_dir, prepared, relu_params, jax.random.fold_in(key, 7), config.fig7_units)
    if "rollout" in extra:
        curves = {m: e["rollout"] for m, e in metrics.items() if "rollout" in e}
        for q, unit in (("v", "m/s"), ("attitude", "deg")):
            t = next(iter(curves.values()))["curve"]["t_s"]
            errs = {m: np.array([np.nan if x is None else x for x in c["curve"][q]]) for m, c in curves.items()}
            errs = {m: e for m, e in errs.items() if np.all(np.isfinite(e))}
            if errs:
                figs[f"rollout_{q}"] = str(plots.rollout_error(np.asarray(t), errs,
                                                               os.path.join(run_dir, f"rollout_{q}.png"),
                                                               quantity=q, unit=unit))
    return figs


def _jsonable(obj):
    """Tuples to lists, NumPy scalars to floats, non-finite to None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    return obj
