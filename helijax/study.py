"""The paper's whole study as one function: data, every model, evaluation, figures, report.

``helijax reproduce`` (and ``make reproduce``) call :func:`run_study`. Its stages, in order (the
stored ones are functions of :mod:`helijax.study_stages`, kept in the stage store, :mod:`helijax.store`):

1. data — the simulator's preset (cached by :mod:`helijax.sim.cache`) or a
   dataset directory (``--data``, e.g. from ``helijax import-stanford``);
2. protocol — Section V (50 Hz, H = 0.5 s, 10 s parts split by part);
3. baselines — Section III (Eq. 3–5) and the extended Linear Lag ablation (stored);
4. relu-net — the ReLU Network Model (Eq. 6–8) with the chosen recipe (stored);
5. mlp — the generic MLP, the row to beat (stored);
6. init-ablation — Section V-C, Fig. 4 (stored);
7. history-ablation — the no-history ablation (stored);
8. hidden-unit-sweep — train / validation RMS against N, Fig. 6 (stored);
9. beyond the paper: relu-deep, relu-deep-multistep (its K-step fine-tune) and relu-net-ms (stage 4's
   relu-net K-step fine-tuned through its own rollouts) (each stored);
10. rollout — multi-step rollouts of every stored fit (stored; re-scored alone when ``rollout.*`` changes);
11. mpc — MPC in the loop on the simulator (stored; re-flown alone when ``mpc.*`` changes);
12. scores — each model's test-split metrics; figures; ``report.md``, ``metrics.json``, ``study.json``.

No number in the report is typed in: each comes from this run or from the stored
result of the same stage, inputs, data and code. Every model is also saved as a
loadable run under ``runs/<model>/`` of the report directory.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import subprocess
import tempfile
from importlib import metadata

import jax
import numpy as np

from helijax import evaluation, features, models, outputs, plots, report, runs, stage_runner, sweeps
from helijax import study_stages as stages
from helijax.configs import StudyConfig
from helijax.data import pipeline
from helijax.dynamics import F_NAMES
from helijax.models import base_choice, linear, predict_split, relu
from helijax.overrides import digest as overrides_digest
from helijax.sim import cache
from helijax.stage_results import Fitted
from helijax.store import Store
from helijax.version import __version__

PACKAGES = ("jax", "jaxlib", "numpy", "scipy", "optax", "flax", "orbax-checkpoint", "matplotlib")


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
    """Every fitted model of a study with its test-split predictions and metrics, by name (scoring, not stored)."""

    def __init__(self, prepared):
        self.prepared, self.test = prepared, prepared.splits["test"]
        self.target = np.asarray(features.at_index(self.test.f, self.test.index))
        self.fitted, self.preds, self.metrics = {}, {}, {}

    def add(self, name: str, fit: Fitted) -> None:
        """Predict the test split with a fitted model and keep its predictions and metrics."""
        self.fitted[name] = fit
        self.preds[name] = predict_split(fit.spec.predict_window, fit.params, self.test)
        self.metrics[name] = evaluation.evaluate_predictions(
            self.preds[name], self.target, self.test.example_maneuver(), self.prepared.maneuver_names, "test")

    def save_runs(self, directory, data: dict) -> dict:
        """Every fitted model as a loadable run ``directory/<name>/`` (``helijax evaluate`` opens them)."""
        out = {}
        for name, fit in self.fitted.items():
            path = os.path.join(directory, name)
            runs.save_run(path, fit.spec.name, fit.params, self.prepared, config=fit.config, data=data)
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
              extensions: bool = True, overwrite: bool = False, overrides: tuple[str, ...] = (),
              store_root: str | None = None) -> str:
    """Run the whole study and write ``OUT/<run>/`` (report.md, metrics.json, figures, runs/); returns that path.

    The report directory is checked before any work (an existing report is
    replaced only with ``overwrite``) and written through a temporary sibling.
    Each stage goes through the stage store at ``store_root`` (:mod:`helijax.store`):
    a stage stored there is read, not computed. ``store_root`` None: a store for
    this run alone, removed at the end (every stage runs).
    """
    recipe = recipe or config.relu_recipe
    label = os.path.basename(os.path.normpath(data_dir if data_dir else cache.route_dir(
        config.sim_preset, seed, cache_root, config.sim_vehicle, config.sim_via)))
    run_dir = os.path.abspath(report_dir(config, seed, recipe, label, out_root, overrides))
    outputs.check_target(run_dir, "report", overwrite=overwrite)
    with contextlib.ExitStack() as stack:  # a throwaway store, removed however the run ends
        if store_root is None:
            store_root = stack.enter_context(tempfile.TemporaryDirectory(prefix="helijax-store-"))
            kept = False
        else:
            kept = True
        return _run_study(config, seed, recipe, data_dir, run_dir, cache_root, progress, extensions, overwrite,
                          overrides, Store(store_root), kept)


def _run_study(config, seed, recipe, data_dir, run_dir, cache_root, progress, extensions, overwrite, overrides,
               store: Store, kept: bool) -> str:
    fly_mpc = extensions and data_dir is None and config.sim_vehicle == "n9"  # the plant is the n9 simulator
    total = (14 if extensions else 10) + fly_mpc
    runner = stage_runner.Runner(store, seed, total, stages.VERSION)
    key = jax.random.PRNGKey(seed)
    parts, data_path = runner.step("data", cache.load_or_simulate, config.sim_preset, seed, data_dir, cache_root,
                                   progress, config.sim_vehicle, config.sim_via)
    runner.data = runs.data_hash(data_path)
    p = config.protocol
    prepared = runner.step("protocol", pipeline.prepare, parts, p.rate_hz, p.horizon_s, seed, p.split,
                           label="protocol (50 Hz, H, split by part)")
    runner.common = {"prepared": runner.key("prepared", {"protocol": p})}

    main_recipe = config.recipe(recipe)
    fits, keys = {}, {}
    with outputs.staged(run_dir, "report", overwrite=overwrite) as tmp:
        def stage(name, compute, label, work=False):  # a stored stage, reading what stages.input_keys says
            value, k = runner.stage(name, stages.subtree(name, config, recipe), compute, label=label,
                                    inputs=stages.input_keys(name, keys, config), work=work)
            keys.update(dict.fromkeys(stages.produces(name), k))
            return value

        fits.update(stage("baselines", lambda: stages.fit_baselines(prepared, config.linear),
                          "baselines (Eq. 3-5, extended Linear Lag)"))
        fits["relu-net"] = stage("relu-net", lambda wd: stages.fit_relu_net(prepared, main_recipe, key, progress, wd),
                                 f"relu-net ({relu_stage_label(main_recipe)})", work=True)
        fits["mlp"] = stage("mlp", lambda wd: stages.fit_mlp(prepared, config.mlp, key, progress, wd),
                            "generic MLP (the row to beat)", work=True)
        ablation = stage("init-ablation", lambda: stages.init_ablation(prepared, config, key, progress),
                         "init ablation (gaussian vs exemplar, paper recipe, raw inputs)")
        history = stage("history-ablation",
                        lambda: stages.history_ablation(parts, prepared, config, recipe, key, progress),
                        "no-history ablation (QL at H = 0 + net on x_t, y_t, ...)")
        sweep = stage("hidden-unit-sweep", lambda: stages.hidden_unit_sweep(prepared, config, recipe, key),
                      "hidden-unit sweep (Fig. 6)")
        roll = block = None
        if extensions:
            fits["relu-deep"] = stage("relu-deep",
                                      lambda wd: stages.fit_relu_deep(prepared, config.deep, key, progress, wd),
                                      "beyond the paper: relu-deep", work=True)
            fits["relu-deep-multistep"] = stage(
                "relu-deep-multistep",
                lambda wd: stages.fine_tune_relu_deep(prepared, config.multistep, fits["relu-deep"], key, progress,
                                                      wd),
                "relu-deep multi-step fine-tune", work=True)
            ms = config.relu_multistep
            ks = " -> ".join(str(k) for k in (ms.curriculum or (ms.rollout_steps,)))
            fits["relu-net-ms"] = stage(
                "relu-net-ms",
                lambda: stages.fine_tune_relu_net(prepared, ms, main_recipe, fits["relu-net"], key, progress),
                f"relu-net K-step fine-tune (K = {ks})")
            roll = stage("rollout", lambda: stages.rollouts(prepared, config.rollout, fits),
                         "multi-step rollouts of every model")
        if fly_mpc:
            flown = {m: fits[m] for m in config.mpc.models if m in fits}
            flight = stage("mpc", lambda: stages.fly(prepared, config.mpc, flown, seed, progress),
                           f"MPC in the loop ({', '.join(t.name for t in config.mpc.tasks)})")
            block = flight["block"]
        res = runner.step("scores", score, prepared, fits, label="test-split scores of every model")
        if roll is not None:  # the rollout stage's blocks, merged here (the stage changes nothing in place)
            for m, b in roll["models"].items():
                res.metrics[m]["rollout"] = b
        metrics = evaluation.with_improvement(res.metrics)
        relu = fits["relu-net"]
        extra = {name: fits[name].facts for name in ("relu-deep", "relu-deep-multistep", "relu-net-ms") if name in fits}
        figs = runner.step("figures", make_figures, tmp, prepared, metrics, res.preds, res.target, relu.params,
                           ablation, sweep, roll is not None, config, key)
        if block is not None:
            figs["mpc"] = str(plots.mpc_trajectories(flight["figure"], os.path.join(tmp, "mpc.png")))
        run_paths = res.save_runs(os.path.join(tmp, "runs"), {"path": data_path, "sha256": runner.data})
        rollout_summary = None if roll is None else {k: roll[k] for k in ("config", "wall_s", "total_wall_s")}
        summary = {"config": dataclasses.asdict(config), "overrides": list(overrides), "seed": seed,
                   "recipe": relu.facts["recipe"],
                   "relu_choice": relu.facts["choice"],
                   "data": data_path, "data_meta": parts.meta, "num_parts": parts.num_parts,
                   "split_parts": {k: s.parts.num_parts for k, s in prepared.splits.items()},
                   "split_examples": {k: s.num_examples for k, s in prepared.splits.items()},
                   "dropped_parts": prepared.dropped_parts, "relu_seconds": relu.facts["seconds"],
                   "mlp_seconds": fits["mlp"].facts["seconds"],
                   "relu_base": base_summary(relu.params["base"]),
                   "relu_best_val_rms": relu.facts["best_val"], "ablation": ablation, "sweep": sweep,
                   "history_ablation": history,
                   "omega_extrapolation": sweeps.omega_extrapolation(prepared, config.extrapolation_lags),
                   "extensions": extra, "rollout": rollout_summary, "mpc": block,
                   "store": store.root if kept else None, "stages": runner.summary(),
                   "stage_seconds": {r.name: r.seconds for r in runner.records},
                   "figures": {k: os.path.join(run_dir, os.path.relpath(v, tmp)) for k, v in figs.items()},
                   "runs": {k: os.path.join(run_dir, os.path.relpath(v, tmp)) for k, v in run_paths.items()},
                   "device": str(jax.devices()[0].device_kind), "provenance": provenance()}
        evaluation.write_metrics(os.path.join(tmp, "metrics.json"), metrics)
        report.write_report(tmp, metrics, summary)
        # study.json last: it is the marker of a complete report directory.
        with open(os.path.join(tmp, "study.json"), "w") as fh:
            json.dump(outputs.jsonable(summary), fh, indent=1)
    print(f"report: {os.path.join(run_dir, 'report.md')}  (total {sum(r.seconds for r in runner.records) / 60:.1f} "
          f"min; {sum(r.status == stage_runner.REUSED for r in runner.records)} stages reused)")
    return run_dir


def score(prepared, fits: dict) -> Results:
    """Every fit's test-split predictions and metrics (cheap: one pass of each model, never stored)."""
    res = Results(prepared)
    for name, fit in fits.items():
        res.add(name, fit)
    return res


def relu_stage_label(recipe) -> str:
    """The relu-net stage's recipe in words: its N, or the budget that chooses N."""
    if recipe.budget_s is not None:
        return f"{recipe.name}: N ≤ {recipe.hidden_units} and steps chosen within {recipe.budget_s:g} s of wall clock"
    if recipe.work_budget is not None:
        return (f"{recipe.name}: N ≤ {recipe.hidden_units} and steps chosen within {recipe.work_budget:.3g} "
                "example-unit gradients")
    return f"N = {recipe.hidden_units}, {recipe.name}"


def base_summary(base) -> dict:
    """Which closed-form model relu-net's frozen base is, per component (a mixed base says so)."""
    info = base.info_dict()
    components = info.get("components") or (base.model,) * len(F_NAMES)
    return {"model": base.model, "members": list(linear.mixed_members(base.model)),
            "components": dict(zip(F_NAMES, components, strict=True)), "choice": base_choice.summary(base),
            "rule": info.get("rule")}


def make_figures(run_dir, prepared, metrics, preds, target, relu_params, ablation, sweep, with_rollouts: bool, config,
                 key):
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
    if with_rollouts:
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
