"""The paper's whole study as one function: data, every model, evaluation, figures, report.

``helijax reproduce`` (and ``make reproduce``) call :func:`run_study`. Stages:

1. data — the simulator's preset (cached by :mod:`helijax.sim.cache`) or a
   dataset directory (``--data``, e.g. from ``helijax import-stanford``);
2. the protocol of Section V (50 Hz, H = 0.5 s, 10 s parts split by part);
3. the baselines of Section III and the extended Linear Lag ablation;
4. the ReLU Network Model (Eq. 6–8) with the chosen recipe;
5. the initialisation ablation (Section V-C, Fig. 4);
6. train / validation RMS against N (Fig. 6);
7. beyond the paper: ``relu-deep`` and its multi-step fine-tune, and ``relu-net-ms``: the
   relu-net of stage 4 K-step fine-tuned through its own rollouts;
8. multi-step rollouts of every model (0.5, 1, 2 and 5 s);
9. figures and ``report.md``.

No number in the report is typed in: each comes from this run. Every model is
also saved as a loadable run under ``runs/<model>/`` of the report directory.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import subprocess
import time
from importlib import metadata

import jax
import numpy as np

from helijax import evaluation, features, models, mpc, outputs, plots, report, rollout, runs, sweeps, training
from helijax.configs import ReluMultistepRecipe, StudyConfig
from helijax.data import pipeline
from helijax.dynamics import F_NAMES
from helijax.fitted import compress, fitted_relu_net
from helijax.models import base_choice, linear, predict_split, relu
from helijax.mpc import guards
from helijax.overrides import digest as overrides_digest
from helijax.sim import cache
from helijax.training import multistep
from helijax.version import __version__

PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "optax", "flax", "orbax-checkpoint", "matplotlib")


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


def provenance() -> dict:
    """Package versions, Python, platform and the git commit of the working tree (when there is one)."""
    versions = {"helijax": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    here = os.path.dirname(os.path.abspath(__file__))
    commit = dirty = None
    try:
        commit = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, timeout=10, check=True).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"versions": versions, "git_commit": commit, "git_dirty": dirty}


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


def _part_traces(prepared, preds: dict, target_Ex6, chosen):
    test = prepared.splits["test"]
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
    return ts, obs, per_model, titles


def figure_3(out_dir, prepared, preds: dict, target_Ex6, count: int) -> str:
    chosen = difficult_test_parts(prepared.splits["test"], preds["linear-accel"], target_Ex6, count)
    ts, obs, per_model, titles = _part_traces(prepared, preds, target_Ex6, chosen)
    return str(plots.fig3_updown(ts, obs, per_model, titles, os.path.join(out_dir, "fig3_updown.png")))


def figure_3_gallery(out_dir, prepared, preds: dict, target_Ex6) -> str:
    """Fig. 3 for every maneuver: the hardest test part of each, one small panel apiece."""
    test = prepared.splits["test"]
    count = len(np.unique(test.parts.maneuver))
    chosen = difficult_test_parts(test, preds["linear-accel"], target_Ex6, count)
    ts, obs, per_model, titles = _part_traces(prepared, preds, target_Ex6, chosen)
    return str(plots.maneuver_gallery(ts, obs, per_model, titles, os.path.join(out_dir, "fig3_gallery.png")))


def figure_7(out_dir, prepared, relu_params, key, num_units: int) -> str:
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
        self.fitted, self.preds, self.metrics, self.configs = {}, {}, {}, {}

    def add(self, name, spec, params, config=None):
        """Predict the test split with a fitted model and keep its predictions and metrics."""
        self.fitted[name] = (spec, params)
        self.configs[name] = config
        self.preds[name] = predict_split(spec.predict_window, params, self.test)
        self.metrics[name] = evaluation.evaluate_predictions(
            self.preds[name], self.target, self.test.example_maneuver(), self.prepared.maneuver_names, "test")

    def save_runs(self, directory, data: dict) -> dict:
        """Every fitted model as a loadable run ``directory/<name>/`` (``helijax evaluate`` opens them)."""
        out = {}
        for name, (spec, params) in self.fitted.items():
            path = os.path.join(directory, name)
            runs.save_run(path, spec.name, params, self.prepared, config=self.configs[name], data=data)
            out[name] = path
        return out


def report_dir(config: StudyConfig, seed: int, recipe: str, data_label: str, out_root: str,
               overrides: tuple[str, ...] = ()) -> str:
    """``OUT/<data>-<config>-<recipe>-seed<S>`` (``-set<hash>`` after it with ``--set`` overrides): where one
    study run is written."""
    tag = f"-set{overrides_digest(overrides)}" if overrides else ""
    return os.path.join(out_root, f"{data_label}-{config.name}-{recipe}-seed{seed}{tag}")


def run_study(config: StudyConfig, *, seed: int = 0, recipe: str | None = None, data_dir: str | None = None,
              out_root: str = "reports", cache_root: str = cache.DEFAULT_ROOT, progress: bool = True,
              extensions: bool = True, overwrite: bool = False, overrides: tuple[str, ...] = ()) -> str:
    """Run the whole study and write ``OUT/<run>/`` (report.md, metrics.json, figures, runs/); returns that path.

    The report directory is checked before any work (an existing report is
    replaced only with ``overwrite``) and written through a temporary sibling.
    """
    recipe = recipe or config.relu_recipe
    label = os.path.basename(os.path.normpath(data_dir if data_dir else cache.route_dir(
        config.sim_preset, seed, cache_root, config.sim_vehicle, config.sim_via)))
    run_dir = os.path.abspath(report_dir(config, seed, recipe, label, out_root, overrides))
    outputs.check_target(run_dir, "report", overwrite=overwrite)
    fly_mpc = extensions and data_dir is None and config.sim_vehicle == "n9"  # the plant is the n9 simulator
    stages = Stages(total=(12 if extensions else 9) + fly_mpc)
    key = jax.random.PRNGKey(seed)
    parts, data_path = stages.run("data", cache.load_or_simulate, config.sim_preset, seed, data_dir, cache_root,
                                  progress, config.sim_vehicle, config.sim_via)
    p = config.protocol
    prepared = stages.run("protocol (50 Hz, H, split by part)", pipeline.prepare, parts, p.rate_hz, p.horizon_s,
                          seed, p.split)
    res = Results(prepared)
    with outputs.staged(run_dir, "report", overwrite=overwrite) as tmp:
        stages.run("baselines (Eq. 3-5, extended Linear Lag)", fit_baselines, prepared, config, res)
        main_recipe = config.recipe(recipe)
        relu_params, relu_report, relu_s = stages.run(f"relu-net ({relu_stage_label(main_recipe)})",
                                                      sweeps.fit_relu, prepared, main_recipe,
                                                      jax.random.fold_in(key, 1), progress)
        res.add("relu-net", models.get("relu-net"), relu_params, relu_report.config)
        mlp_s = stages.run("generic MLP (the row to beat)", fit_mlp, prepared, config, key, res, progress)
        ablation = stages.run("init ablation (gaussian vs exemplar, paper recipe, raw inputs)", sweeps.ablate_init,
                              prepared, config, jax.random.fold_in(key, 2), progress)
        history = stages.run("no-history ablation (QL at H = 0 + net on x_t, y_t, ...)", sweeps.history_ablation,
                             parts, prepared, config, recipe, jax.random.fold_in(key, 8), progress)
        sweep = stages.run("hidden-unit sweep (Fig. 6)", sweeps.sweep_hidden_units, prepared, config, recipe,
                           config.fig6_hidden_units, config.fig6_steps, jax.random.fold_in(key, 3))
        extra = {}
        if extensions:
            extra = stages.run("beyond the paper: relu-deep, multi-step fine-tune", fit_extensions, prepared,
                               config, key, res, progress)
            ms = config.relu_multistep
            ks = " -> ".join(str(k) for k in (ms.curriculum or (ms.rollout_steps,)))
            extra["relu-net-ms"] = stages.run(f"relu-net K-step fine-tune (K = {ks})", fine_tune_relu, prepared,
                                              config, main_recipe, relu_params, key, res, progress)
            extra["rollout"] = stages.run("multi-step rollouts of every model", rollouts, prepared, config, res)
        mpc_flights = None
        if fly_mpc:
            label = f"MPC in the loop ({', '.join(t.name for t in config.mpc.tasks)})"
            extra["mpc"], mpc_flights = stages.run(label, fly_models, prepared, config, res, seed, progress)
        metrics = evaluation.with_improvement(res.metrics)
        figs = stages.run("figures", make_figures, tmp, prepared, metrics, res.preds, res.target, relu_params,
                          ablation, sweep, extra, config, key)
        if mpc_flights is not None:
            figs["mpc"] = str(plots.mpc_trajectories(mpc.figure_data(extra["mpc"], mpc_flights),
                                                     os.path.join(tmp, "mpc.png")))
        run_paths = res.save_runs(os.path.join(tmp, "runs"), {"path": data_path, "sha256": runs.data_hash(data_path)})
        summary = {"config": dataclasses.asdict(config), "overrides": list(overrides), "seed": seed,
                   "recipe": dataclasses.asdict(relu_report.config),
                   "relu_choice": relu_report.choice,
                   "data": data_path, "data_meta": parts.meta, "num_parts": parts.num_parts,
                   "split_parts": {k: s.parts.num_parts for k, s in prepared.splits.items()},
                   "split_examples": {k: s.num_examples for k, s in prepared.splits.items()},
                   "dropped_parts": prepared.dropped_parts, "relu_seconds": relu_s, "mlp_seconds": mlp_s,
                   "relu_base": base_summary(relu_params["base"]),
                   "relu_best_val_rms": relu_report.best_val, "ablation": ablation, "sweep": sweep,
                   "history_ablation": history,
                   "omega_extrapolation": sweeps.omega_extrapolation(prepared, config.extrapolation_lags),
                   "extensions": {k: v for k, v in extra.items() if k not in ("rollout", "mpc")},
                   "rollout": extra.get("rollout"), "mpc": extra.get("mpc"),
                   "stage_seconds": stages.seconds,
                   "figures": {k: os.path.join(run_dir, os.path.relpath(v, tmp)) for k, v in figs.items()},
                   "runs": {k: os.path.join(run_dir, os.path.relpath(v, tmp)) for k, v in run_paths.items()},
                   "device": str(jax.devices()[0].device_kind), "provenance": provenance()}
        evaluation.write_metrics(os.path.join(tmp, "metrics.json"), metrics)
        report.write_report(tmp, metrics, summary)
        # study.json last: it is the marker of a complete report directory.
        with open(os.path.join(tmp, "study.json"), "w") as fh:
            json.dump(outputs.jsonable(summary), fh, indent=1)
    print(f"report: {os.path.join(run_dir, 'report.md')}  (total {sum(stages.seconds.values()) / 60:.1f} min)")
    return run_dir


def relu_stage_label(recipe) -> str:
    """The relu-net stage's recipe in words: its N, or the budget that chooses N."""
    if recipe.budget_s is not None:
        return f"{recipe.name}: N ≤ {recipe.hidden_units} and steps chosen within {recipe.budget_s:g} s of wall clock"
    if recipe.work_budget is not None:
        return (f"{recipe.name}: N ≤ {recipe.hidden_units} and steps chosen within {recipe.work_budget:.3g} "
                "example-unit gradients")
    return f"N = {recipe.hidden_units}, {recipe.name}"


def fit_baselines(prepared, config: StudyConfig, res: Results) -> None:
    """The closed-form models of Section III and V-E, evaluated on the test split."""
    for name in models.CLOSED_FORM:
        params, _ = training.fit(name, prepared, config.linear)
        res.add(name, models.get(name), params, config.linear)


def fit_mlp(prepared, config: StudyConfig, key, res: Results, progress: bool = False) -> float:
    """The generic MLP on the same windows and split: the row every helijax model has to beat."""
    t0 = time.perf_counter()
    params, _ = training.fit("mlp", prepared, config.mlp, jax.random.fold_in(key, 6), progress=progress)
    res.add("mlp", models.get("mlp"), params, config.mlp)
    return time.perf_counter() - t0


def base_summary(base) -> dict:
    """Which closed-form model relu-net's frozen base is, per component (a mixed base says so)."""
    info = base.info_dict()
    components = info.get("components") or (base.model,) * len(F_NAMES)
    return {"model": base.model, "members": list(linear.mixed_members(base.model)),
            "components": dict(zip(F_NAMES, components, strict=True)), "choice": base_choice.summary(base),
            "rule": info.get("rule")}


def fit_extensions(prepared, config: StudyConfig, key, res: Results, progress: bool = False) -> dict:
    """relu-deep and its multi-step fine-tune, evaluated like every other model."""
    spec = models.get("relu-deep")
    t0 = time.perf_counter()
    params, _ = training.fit("relu-deep", prepared, config.deep, jax.random.fold_in(key, 4), progress=progress)
    out = {"relu-deep": {"config": dataclasses.asdict(config.deep), "seconds": time.perf_counter() - t0}}
    t0 = time.perf_counter()
    tuned, _ = multistep.fine_tune(params, prepared, config.multistep, jax.random.fold_in(key, 5), progress=progress)
    out["relu-deep-multistep"] = {"config": dataclasses.asdict(config.multistep), "seconds": time.perf_counter() - t0}
    res.add("relu-deep", spec, params, config.deep)
    res.add("relu-deep-multistep", spec, tuned, config.multistep)
    return out


def fine_tune_relu(prepared, config: StudyConfig, recipe, relu_params, key, res: Results, progress: bool = False):
    """``relu-net-ms``: the study's relu-net, its η heads K-step fine-tuned (the base and the one-step fit reused)."""
    t0 = time.perf_counter()
    tuned, report = multistep.fine_tune_relu(relu_params, prepared, config.relu_multistep, jax.random.fold_in(key, 9),
                                             progress=progress)
    seconds = time.perf_counter() - t0
    res.add("relu-net-ms", models.get("relu-net-ms"), tuned, ReluMultistepRecipe(recipe, config.relu_multistep))
    return {"config": dataclasses.asdict(config.relu_multistep), "seconds": seconds,
            "kept": report.history[-1].get("kept"), "best_val_score": report.best_val, "history": report.history}


def fly_models(prepared, config: StudyConfig, res: Results, seed: int, progress: bool = False):
    """The report's MPC table: each of ``config.mpc.models`` steering the simulator (``helijax.mpc``)."""
    fitted = {m: res.fitted[m] for m in config.mpc.models if m in res.fitted}
    models_ = mpc.models_from_fitted(fitted, prepared.rate_hz, prepared.num_lags, prepared.control_names)
    for m, model in models_.items():  # the real-time controller's relu-net (make bench)
        if config.mpc.relu_compressed and fitted_relu_net(model):
            models_[m], _ = compress(model, prepared, config.mpc.relu_compress)
    rng = guards.data_range(prepared.splits["train"], config.mpc.guard)  # every model's data is the study's
    return mpc.evaluate_models(models_, config.mpc, seed=seed, progress=progress, ranges=dict.fromkeys(models_, rng))


def rollouts(prepared, config: StudyConfig, res: Results) -> dict:
    """Multi-step rollouts of every fitted model on the test split; adds a ``rollout`` block to each metrics entry."""
    block = evaluation.evaluate_rollouts({m: (spec.predict_window, p) for m, (spec, p) in res.fitted.items()},
                                         prepared.splits["test"], prepared.maneuver_names,
                                         rollout.with_envelope(config.rollout, prepared.splits["train"]))
    for m, b in block["models"].items():
        res.metrics[m]["rollout"] = b
    return {"config": block["config"], "wall_s": block["wall_s"], "total_wall_s": block["total_wall_s"]}


def make_figures(run_dir, prepared, metrics, preds, target, relu_params, ablation, sweep, extra, config, key):
    paper_pair = {m: preds[m] for m in ("linear-accel", "relu-net")}
    figs = {"fig3": figure_3(run_dir, prepared, paper_pair, target, config.fig3_parts),
            "fig3_gallery": figure_3_gallery(run_dir, prepared, paper_pair, target)}
    figs["fig4"] = str(plots.fig4_activity({k: np.asarray(ablation[k]["activity"]) for k in ("gaussian", "exemplar")},
                                           os.path.join(run_dir, "fig4_activity.png")))
    paper_models = [m for m in metrics if m in models.CLOSED_FORM or m == "relu-net"]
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
