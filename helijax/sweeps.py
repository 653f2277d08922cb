"""Hyper-parameter studies: hidden units N (Fig. 6), horizon H, initialisation (Section V-C), relu-deep's depth.

The building blocks (:func:`sweep_hidden_units`, :func:`sweep_horizon`,
:func:`ablate_init`, :func:`sweep_depth`) train what they need and return rows;
``make reproduce`` calls them inside the study. The ``run_*`` entry points are
what the scripts in ``experiments/`` call: each writes one directory
``OUT/<experiment>-<config>-seed<S>/`` holding ``sweep.json`` and its figures,
staged and renamed like every helijax output.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import jax
import numpy as np

from helijax import configs, evaluation, features, models, outputs, plots, rollout, text, training
from helijax.configs import DeepConfig, MultistepConfig, RolloutConfig, StudyConfig
from helijax.data import pipeline
from helijax.models import deep, linear, relu
from helijax.sim import cache
from helijax.training import multistep, relu_data, relu_deep
from helijax.training.loop import TrainingDiverged


def init_activity(prepared, recipe, key, raw_inputs: bool = True) -> np.ndarray:
    """Per-unit activity over the training set right after initialisation (Fig. 4): ``[6 · N]``.

    ``raw_inputs`` measures the units on raw windows p_t, the paper's setting
    (its Gaussian units see unstandardised inputs); otherwise in the recipe's
    own input units.
    """
    if raw_inputs:
        recipe = dataclasses.replace(recipe, standardise=False)
    train = prepared.splits["train"]
    base = relu.base_fit(prepared)
    width = (train.num_lags + 1) * int(train.xy.shape[-1])
    mean_D, inv_std_D = np.zeros(width, np.float32), np.ones(width, np.float32)
    if recipe.standardise:
        mean_D, inv_std_D = pipeline.window_moments(train)
    data = relu_data.make_train_data(train, base, mean_D, inv_std_D)
    heads = relu.fold_standardisation(relu_data.init_heads(data, recipe, key), data.mean_D, data.inv_std_D)
    return np.asarray(relu.unit_activity_on_split({"heads": heads}, train)).reshape(-1)


def fit_relu(prepared, recipe, key, progress: bool = True):
    """Train relu-net; ``-> (params, FitReport, seconds)``."""
    t0 = time.perf_counter()
    params, report = training.fit("relu-net", prepared, recipe, key, progress=progress)
    return params, report, time.perf_counter() - t0


def rms(spec, params, prepared, split_name: str) -> dict:
    """RMS per component and overall of a fitted model on one split."""
    return evaluation.evaluate_model(spec, params, prepared, split_name)["rms"]


def sweep_hidden_units(prepared, config: StudyConfig, recipe_name, grid, steps, key, progress=False) -> list[dict]:
    """Train and validation RMS against N (Fig. 6), one trained model per grid point."""
    spec = models.get("relu-net")
    rows = []
    for i, n in enumerate(grid):
        # N is the swept variable: the plan (which would choose it) is off
        recipe = config.recipe(recipe_name, hidden_units=int(n), steps=steps, budget_s=None, work_budget=None)
        params, _, seconds = fit_relu(prepared, recipe, jax.random.fold_in(key, i), progress)
        train, val = rms(spec, params, prepared, "train"), rms(spec, params, prepared, "val")
        rows.append({"hidden_units": int(n), "steps": recipe.steps, "seconds": seconds,
                     "train_rms": train["overall"], "val_rms": val["overall"],
                     "train_rms_fv_z": train["fv_z"], "val_rms_fv_z": val["fv_z"]})
        print(f"  N = {n}: train {train['overall']:.3f}, val {val['overall']:.3f} ({seconds:.0f} s)", flush=True)
    return rows


LAG_MODELS = ("linear-lag", "quadratic-lag", "linear-lag-states")


def sweep_horizon(parts, config: StudyConfig, recipe_name, grid_s, steps, seed, key, progress=False) -> list[dict]:
    """Validation RMS of the lag models and relu-net against the horizon H (same split for every H)."""
    rows = []
    for i, h in enumerate(grid_s):
        prepared = pipeline.prepare(parts, config.protocol.rate_hz, float(h), seed, config.protocol.split)
        row = {"horizon_s": float(h), "num_lags": prepared.num_lags}
        for name in LAG_MODELS:
            row[name] = rms(models.get(name), training.fit(name, prepared, config.linear)[0], prepared, "val")
        # the same N and steps at every H: no plan
        recipe = config.recipe(recipe_name, steps=steps, budget_s=None, work_budget=None)
        params, _, seconds = fit_relu(prepared, recipe, jax.random.fold_in(key, i), progress)
        row["relu-net"] = rms(models.get("relu-net"), params, prepared, "val")
        row["relu_seconds"] = seconds
        rows.append(row)
        print(f"  H = {h:g} s: " + ", ".join(f"{m} {row[m]['overall']:.3f}" for m in (*LAG_MODELS, "relu-net")),
              flush=True)
    return rows


def _arm_summary(spec, params, prepared, act, seconds, **extra) -> dict:
    val = rms(spec, params, prepared, "val")
    return {"val_rms": val["overall"], "val_rms_fv_z": val["fv_z"], "seconds": seconds,
            "useless_units_pct": 100.0 * plots.dead_or_saturated_fraction(act), "activity_min": float(act.min()),
            "activity_max": float(act.max()), **extra}


def init_curvature(data, recipe, key, pool: int = 4096) -> float:
    """λ_max of the output-layer Hessian at init, the largest over the six heads, on training windows as the
    net sees them (``data`` from :func:`helijax.training.relu_data.prepare_data`)."""
    heads = relu_data.init_heads(data, recipe, key)
    p = relu_data.exemplar_pool(data, jax.random.fold_in(key, 99), pool)
    return float(np.max(np.asarray(relu.output_curvature(heads, p))))


def window_offset_ratio(split) -> float:
    """|mean p|² / tr Cov p over the split's windows: how far the raw inputs sit from the origin (Section V-C)."""
    mean, std = pipeline.window_mean_std(split)
    return float(np.sum(mean**2) / max(np.sum(std**2), 1e-30))


def ablate_init(prepared, config: StudyConfig, key, progress=False) -> dict:
    """Gaussian vs exemplar initialisation as the paper ran it (Section V-C): raw inputs, the paper recipe.

    Each init trains at its own largest stable rate: it starts at
    ``init_ablation_stable_fraction`` of the heavy-ball stability edge 2(1 + μ)/λ_max,
    λ_max the output layer's curvature at init, and backs off by
    ``init_ablation_backoff`` while the run blows up (the curvature grows as the
    output weights do). Both inits also train at the recipe's shared rate (the
    second row pair: one rate favours one init by construction when the curvatures
    differ by orders of magnitude). Activity is measured on the raw windows the net
    trains on.
    """
    spec = models.get("relu-net")
    N, steps = config.init_ablation_hidden_units, config.init_ablation_steps
    shared = configs.with_steps(configs.paper_recipe(hidden_units=N), steps)
    out = {"hidden_units": N, "steps": shared.steps, "recipe": "paper", "shared_learning_rate": shared.learning_rate,
           "offset_ratio": window_offset_ratio(prepared.splits["train"]),
           "start_fraction": config.init_ablation_stable_fraction, "backoff": config.init_ablation_backoff, "arms": []}
    _, data, _ = relu_data.prepare_data(prepared, shared)
    for i, init in enumerate(("exemplar", "gaussian")):
        recipe = dataclasses.replace(shared, init=init).validate()
        k_init = jax.random.fold_in(key, 20 + i)
        act = init_activity(prepared, recipe, k_init)
        lam = init_curvature(data, recipe, jax.random.fold_in(key, 30 + i))
        edge = 2.0 * (1.0 + recipe.momentum) / lam
        own = dataclasses.replace(recipe, learning_rate=config.init_ablation_stable_fraction * edge).validate()
        out[init] = {"curvature": lam, "stability_edge": edge, "activity": act.tolist(),
                     "useless_units_pct": 100.0 * plots.dead_or_saturated_fraction(act)}
        for rate_name, r in (("own", own), ("shared", recipe)):
            retries = config.init_ablation_retries if rate_name == "own" else 0
            arm_key = jax.random.fold_in(key, 40 + 2 * i + (rate_name == "own"))

            def train(rate_recipe, arm_key=arm_key, act=act):
                params, _, seconds = fit_relu(prepared, rate_recipe, arm_key, progress)
                return _arm_summary(spec, params, prepared, act, seconds)

            arm = stable_arm(train, r, retries, config.init_ablation_backoff)
            arm["fraction_of_edge"] = arm["learning_rate"] / edge
            out["arms"].append({"init": init, "rate": rate_name, **arm})
            print(f"  {init} at the {rate_name} rate {arm['learning_rate']:.3g}: val {arm['val_rms']}", flush=True)
    out["paper_rate_fraction_of_edge"] = 1e-8 / out["exemplar"]["stability_edge"]
    return out


def stable_arm(train, recipe, retries: int, backoff: float) -> dict:
    """One init-ablation arm, ``train(recipe) -> its summary``; on a blow-up (:class:`TrainingDiverged`) it is
    retried at ``backoff`` × the rate, up to ``retries`` times, and a run that never settles is reported."""
    blown = []
    while True:
        try:
            return {"learning_rate": recipe.learning_rate, "blown_up_at": blown, **train(recipe)}
        except TrainingDiverged as e:
            blown.append(recipe.learning_rate)
            if len(blown) > retries:
                why = str(e).split(": ")[1] if ": " in str(e) else str(e)  # "training blew up", "... diverged"
                return {"learning_rate": recipe.learning_rate, "blown_up_at": blown, "val_rms": None,
                        "val_rms_fv_z": None, "seconds": None, "diverged": why}
            recipe = dataclasses.replace(recipe, learning_rate=recipe.learning_rate * backoff).validate()


def history_ablation(parts, prepared, config: StudyConfig, recipe_name, key, progress=False) -> dict:
    """How much of the ReLU's gain needs history: arms B (QL at H = 0 + η on x_t, y_t), C (QL at H + η on x_t,
    y_t) and A (the full model), same recipe, scored on the same test examples, overall and per maneuver.

    The history share of the gain is (B − A) / (Linear Accel − A) in RMS.
    """
    p = config.protocol
    arm = dict(hidden_units=config.history_ablation_hidden_units, steps=config.history_ablation_steps,
               base="quadratic-lag")
    prepared0 = pipeline.prepare(parts, p.rate_hz, 0.0, prepared.seed, prepared.split_sizes)
    same = {name: _same_examples(prepared0.splits[name], prepared.splits[name]) for name in prepared0.splits}
    prepared0 = dataclasses.replace(prepared0, splits=same)
    arms = {"A: full window": (prepared, {}), "B: H = 0, current x, y": (prepared0, {}),
            "C: H window base, net on current x, y": (prepared, {"net_inputs": "current"})}
    spec = models.get("relu-net")
    out = {"hidden_units": arm["hidden_units"], "steps": arm["steps"], "arms": {}}
    la, _ = training.fit("linear-accel", prepared, config.linear)
    out["linear-accel"] = evaluation.evaluate_model(models.get("linear-accel"), la, prepared, "test")
    for i, (name, (prep, extra)) in enumerate(arms.items()):
        params, _, seconds = fit_relu(prep, config.recipe(recipe_name, **arm, **extra), jax.random.fold_in(key, i),
                                      progress)
        out["arms"][name] = dict(evaluation.evaluate_model(spec, params, prep, "test"), seconds=seconds)
    a, b = out["arms"]["A: full window"], out["arms"]["B: H = 0, current x, y"]
    out["history_share"] = {k: _share(out["linear-accel"]["rms"][k], a["rms"][k], b["rms"][k])
                            for k in ("fv_z", "overall")}
    out["history_share_per_maneuver"] = {
        m: _share(out["linear-accel"]["per_maneuver"][m]["fv_z"], a["per_maneuver"][m]["fv_z"],
                  b["per_maneuver"][m]["fv_z"]) for m in a["per_maneuver"] if m in b["per_maneuver"]}
    return out


def _share(la: float, full: float, no_history: float) -> float | None:
    gain = la - full
    return None if gain <= 0 else (no_history - full) / gain


def _same_examples(split0, split):
    """``split0`` (H = 0) restricted to the (part, t) examples of ``split`` (H > 0): one test set for every arm."""
    keep = {tuple(r) for r in np.asarray(split.index)}
    mask = np.array([tuple(r) in keep for r in np.asarray(split0.index)], bool)
    return dataclasses.replace(split0, index=np.asarray(split0.index)[mask])


def omega_extrapolation(prepared, lags: int) -> dict:
    """The trivial f_ω reference: per axis, OLS of ω̇ on that axis's last ``lags`` samples of ω and a constant.

    Fitted on train, RMS on test per component [rad/s²]: what numerical
    differentiation alone gets on f_ω, next to which a model's f_ω is read.
    """
    train, test = prepared.splits["train"], prepared.splits["test"]
    if prepared.num_lags + 1 < lags:
        return {"lags": lags, "rms": None}

    def omega_and_target(split):  # the last ``lags`` ω samples [E, lags, 3] and ω̇ [E, 3], built once per split
        w = np.asarray(features.window(split.xy, split.index, prepared.num_lags))[:, -lags:, 3:6]
        return w.astype(np.float64), np.asarray(features.at_index(split.f, split.index))[:, 3:6].astype(np.float64)

    def design(w_ExLx3, axis):
        return np.concatenate([w_ExLx3[:, :, axis], np.ones((w_ExLx3.shape[0], 1))], axis=1)

    (w_tr, y_tr), (w_te, y_te) = omega_and_target(train), omega_and_target(test)
    rms = {}
    for axis, name in enumerate(("fw_x", "fw_y", "fw_z")):
        coef, *_ = np.linalg.lstsq(design(w_tr, axis), y_tr[:, axis], rcond=None)
        rms[name] = float(np.sqrt(np.mean((design(w_te, axis) @ coef - y_te[:, axis]) ** 2)))
    return {"lags": lags, "rms": rms}


# ----------------------------------------------------------------------------- relu-deep's depth


def depth_points(config: StudyConfig):
    """``(name, DeepConfig, fine-tune MultistepConfig | None)`` for every point of the depth sweep, in order."""
    ds = config.depth_sweep
    base = DeepConfig(width=ds.width, steps=ds.steps, batch_size=ds.batch_size, chunk_steps=max(ds.steps // 10, 1))
    out = [(f"deep-L{L}", dataclasses.replace(base, depth=L), None) for L in ds.depths]
    at = dataclasses.replace(base, depth=ds.compare_depth)
    out.append((f"deep-L{ds.compare_depth}-six", dataclasses.replace(at, heads="six"), None))
    out.append((f"deep-L{ds.compare_depth}-joint", dataclasses.replace(at, training="joint"), None))
    for k in ds.multistep_steps:
        ms = MultistepConfig(rollout_steps=k, state_weight=ds.multistep_state_weight, steps=ds.multistep_train_steps,
                             chunk_steps=max(ds.multistep_train_steps // 6, 1))
        out.append((f"deep-L{ds.compare_depth}-ms{k}", at, ms))
    return out


def _depth_row(name, fn, params, prepared, rcfg, fit_s, extra=None) -> dict:
    """One-step test RMS per component and overall, plus the rollout block."""
    test = prepared.splits["test"]
    one = evaluation.one_step_rms(fn, params, test)
    ro = evaluation.rollout_metrics(rollout.rollout_parts(fn, params, test, rcfg), prepared.maneuver_names, rcfg)
    row = {"name": name, "fit_s": fit_s, "one_step_rms": [float(r) for r in one],
           "one_step_rms_all": float(np.sqrt(np.mean(np.square(one)))), "rollout": ro, **(extra or {})}
    h = ro["horizons"]["2"]
    print(f"[sweep-depth] {name:18s} 1-step {row['one_step_rms_all']:.3f} | v@2s {h['v']} att@2s {h['attitude']} "
          f"div {ro['divergence']['count']} | fit {fit_s:.0f} s", flush=True)
    return row


def sweep_depth(prepared, config: StudyConfig, key) -> dict:
    """relu-deep depth, head layout and training criterion, scored one-step and in rollouts (test split)."""
    # the sweep's own 2 s rollouts (its figure plots the 2 s errors), as before the study's went to 5 s
    rcfg = rollout.with_envelope(
        evaluation.rollout_config(2.0, RolloutConfig(start_stride_s=config.depth_sweep.rollout_stride_s,
                                                     envelope=config.rollout.envelope)), prepared.splits["train"])
    t0 = time.perf_counter()
    base, _ = training.fit("quadratic-lag", prepared, config.linear)
    rows = [_depth_row("quadratic-lag", linear.predict_window, base, prepared, rcfg, time.perf_counter() - t0)]
    floor = evaluation.rollout_metrics(rollout.replay_observed(prepared.splits["test"], rcfg),
                                       prepared.maneuver_names, rcfg)
    fitted = {}
    for name, dcfg, ms in depth_points(config):
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        if ms is None:
            params, _ = relu_deep.fit(prepared, dcfg, k, base=base)
            extra = {"depth": dcfg.depth, "width": dcfg.width, "heads": dcfg.heads, "training": dcfg.training,
                     "num_params": deep.num_params(params)}
            fitted[(dcfg.depth, dcfg.heads, dcfg.training)] = params
        else:
            params, _ = multistep.fine_tune(fitted[(dcfg.depth, "shared", "block")], prepared, ms, k)
            extra = {"depth": dcfg.depth, "width": dcfg.width, "heads": dcfg.heads, "training": "block",
                     "fine_tune": dataclasses.asdict(ms)}
        rows.append(_depth_row(name, deep.predict_window, params, prepared, rcfg, time.perf_counter() - t0, extra))
    return {"rows": rows, "observed_f_replay": floor,
            "rollout_config": {"horizon_s": rcfg.horizon_s, "start_stride_s": rcfg.start_stride_s,
                               "envelope": dataclasses.asdict(rcfg.envelope)},
            "num_test_parts": int(prepared.splits["test"].parts.num_parts)}


def depth_figures(result: dict, out_dir: str) -> dict:
    rows = result["rows"]
    depth_rows = [r for r in rows if "depth" in r and r["heads"] == "shared" and r["training"] == "block"
                  and "fine_tune" not in r]
    ql = rows[0]
    figs = {"depth": str(plots.depth_sweep(
        [r["depth"] for r in depth_rows], [r["one_step_rms_all"] for r in depth_rows],
        [r["rollout"]["horizons"]["2"]["v"] for r in depth_rows], os.path.join(out_dir, "sweep_depth.png"),
        reference=("quadratic-lag", ql["one_step_rms_all"], ql["rollout"]["horizons"]["2"]["v"])))}
    curves = {r["name"]: r["rollout"] for r in rows}
    curves["logged f replay (reference)"] = result["observed_f_replay"]
    figs["rollout"] = str(plots.rollout_curves(curves, os.path.join(out_dir, "sweep_depth_rollout.png"),
                                               title="test rollouts: RMS error against horizon"))
    return figs


# ----------------------------------------------------------------------------- generality (unseen vehicles, less data)

GENERALITY_MODELS = (*models.CLOSED_FORM, "relu-net", "relu-net-ms", "relu-deep", "mlp")


def keep_training_parts(prepared, fraction: float, seed: int):
    """``prepared`` with a seeded ``fraction`` of its training parts (at least one); val and test unchanged."""
    train = prepared.splits["train"]
    n = max(1, int(round(fraction * train.parts.num_parts)))
    if n == train.parts.num_parts:
        return prepared
    keep = np.sort(np.random.default_rng(seed).permutation(train.parts.num_parts)[:n])
    cut = pipeline.make_split(train.parts.select(keep), train.num_lags)
    return dataclasses.replace(prepared, splits=dict(prepared.splits, train=cut))


def generality_line(prepared, config: StudyConfig, key) -> dict:
    """Every model of :data:`GENERALITY_MODELS` on one data set: test RMS, improvement, fit time, checks."""
    g = config.generality
    relu_recipe = config.recipe(**({} if g.relu_budget_s is None else {"budget_s": g.relu_budget_s}))
    cfgs = {"relu-net": relu_recipe, "relu-deep": dataclasses.replace(config.deep, steps=g.deep_steps),
            "mlp": config.mlp}
    metrics, seconds, fitted = {}, {}, {}
    choice = None
    for i, name in enumerate(GENERALITY_MODELS):
        t0 = time.perf_counter()
        if name == "relu-net-ms":  # this line's relu-net, fine-tuned: its time is the fit's plus the fine-tune's
            params, _ = multistep.fine_tune_relu(fitted["relu-net"], prepared, config.relu_multistep,
                                                 jax.random.fold_in(key, i))
            seconds[name] = seconds["relu-net"] + time.perf_counter() - t0
        else:
            # on a copy without the line's earlier fits: each fit time is what fitting that model alone costs
            params, report = training.fit(name, pipeline.without_fits(prepared), cfgs.get(name, config.linear),
                                          jax.random.fold_in(key, i))
            seconds[name] = time.perf_counter() - t0
            if name == "relu-net":
                choice = relu_choice(report)
                gap = {sp: evaluation.evaluate_model(models.get(name), params, prepared, sp)["rms"]["overall"]
                       for sp in ("train", "val")}
                choice["val_over_train"] = gap["val"] / gap["train"]  # > 2: fit relu-net warns of over-fitting
        fitted[name] = params
        metrics[name] = evaluation.evaluate_model(models.get(name), params, prepared, "test")
        metrics[name]["rollout"] = evaluation.evaluate_model_rollouts(models.get(name), params, prepared, "test",
                                                                      config.rollout)
    imp = evaluation.improvement_over(metrics)
    means = evaluation.mean_improvement(metrics)
    mean_imp = {m: means[m]["all_six"] for m in metrics}
    fz = {m: metrics[m]["rms"]["fv_z"] for m in ("linear-accel", "linear-lag", "quadratic-lag", "relu-net")}
    base = fitted["relu-net"]["base"]
    val = {"relu-net": models.one_step_rms(models.get("relu-net").predict_window, fitted["relu-net"],
                                           prepared.splits["val"]),
           "base": models.one_step_rms(linear.predict_window, base, prepared.splits["val"])}
    best = max((m for m in metrics if m != "mlp"), key=lambda m: mean_imp[m])
    # the best helijax model that fits in no more time than the MLP (a user's budget)
    quick = max((m for m in metrics if m != "mlp" and seconds[m] <= seconds["mlp"]), key=lambda m: mean_imp[m])
    return {"train_parts": prepared.splits["train"].parts.num_parts, "relu_choice": choice,
            "test_rms": {m: e["rms"] for m, e in metrics.items()},
            "improvement_pct": imp, "mean_improvement_pct": mean_imp,
            "mean_improvement_fv_pct": {m: means[m]["f_v"] for m in metrics}, "fit_s": seconds,
            "rollout": {m: _rollout_summary(e["rollout"]) for m, e in metrics.items()},
            "ordering_holds": bool(fz["linear-accel"] > fz["linear-lag"] > fz["quadratic-lag"] > fz["relu-net"]),
            "relu_not_worse_than_base_on_val": bool(np.all(val["relu-net"] <= val["base"] * (1 + 1e-6))),
            "relu_base": base.model, "best": best,
            "best_beats_mlp": bool(mean_imp[best] > mean_imp["mlp"]),
            "best_fit_s_within_mlp": bool(seconds[best] <= seconds["mlp"]), "best_within_mlp_time": quick,
            "best_within_mlp_time_beats_mlp": bool(mean_imp[quick] > mean_imp["mlp"])}


def relu_choice(report) -> dict:
    """What relu-net's fit chose on validation (its budget's plan) and what it ran: N, λ per head, steps."""
    plan = (report.choice or {}).get("budget") or {}
    ran = [h["step"] for h in report.history if "step" in h]
    return {"hidden_units": report.config.hidden_units, "steps_planned": report.config.steps,
            "steps_run": max(ran) if ran else 0, "lam": plan.get("lam"), "unit_counts": plan.get("unit_counts"),
            "ridge_overall": plan.get("ridge_overall"), "matmul_dtype": report.config.matmul_dtype,
            "budget": plan.get("budget"), "work": plan.get("work"),
            "step_ms": plan.get("step_ms"), "planned_s": plan.get("planned_s"), "setup_s": report.setup_s}


def choice_cell(choice: dict | None) -> str:
    """relu-net's choice as a table cell: N, the steps run (of those planned) and the λ range over the heads."""
    if not choice:
        return text.DASH
    lam = choice.get("lam")
    lam_text = "" if not lam else (f", λ {min(lam):g}" if min(lam) == max(lam) else f", λ {min(lam):g}–{max(lam):g}")
    ratio = choice.get("val_over_train")
    ratio_text = "" if ratio is None else f"; val/train RMS {ratio:.2f}"
    return f"N {choice['hidden_units']}, {choice['steps_run']}/{choice['steps_planned']} steps{lam_text}{ratio_text}"


def _rollout_summary(block: dict) -> dict:
    """A rollout block's RMS position, velocity and attitude error per horizon, and the fraction that left."""
    return {"horizons": {h: {k: b[k] for k in ("position", "v", "attitude")} for h, b in block["horizons"].items()},
            "left": block["divergence"]["fraction"], "num_rollouts": block["num_rollouts"]}


def generality_table(lines: dict) -> list[str]:
    """The robustness table: mean per-component test improvement over Linear Accel (all six / f_v only), per data
    set; then every model's free-run errors (:func:`generality_rollout_table`)."""
    names = list(GENERALITY_MODELS)[1:]
    out = ["Cells: mean improvement over Linear Accel on all six components / on f_v only (fit time).", "",
           "| data set | train parts | " + " | ".join(names) + " | best helijax beats MLP | in no more time | "
           "best within the MLP's time beats it | ordering LA > LL > QL > ReLU (fv_z) | relu-net ≤ its base (val) | "
           "relu-net's choice on validation |",
           "|---" * (len(names) + 8) + "|"]
    for label, r in lines.items():
        fv = r.get("mean_improvement_fv_pct", {})
        cells = [f"{r['mean_improvement_pct'][m]:.1f} / {_pct_cell(fv.get(m))} ({r['fit_s'][m]:.0f} s)"
                 for m in names]
        yes = lambda b: "yes" if b else "**no**"  # noqa: E731
        out.append(f"| {label} | {r['train_parts']} | " + " | ".join(cells) + f" | {yes(r['best_beats_mlp'])} "
                   f"({r['best']}) | {yes(r['best_fit_s_within_mlp'])} | {yes(r['best_within_mlp_time_beats_mlp'])} "
                   f"({r['best_within_mlp_time']}) | {yes(r['ordering_holds'])} | "
                   f"{yes(r['relu_not_worse_than_base_on_val'])} | {choice_cell(r.get('relu_choice'))} |")
    return out + ["", *generality_rollout_table(lines)]


def _pct_cell(v) -> str:
    return text.num(v, 1, " %")


def generality_rollout_table(lines: dict) -> list[str]:
    """Every model of every data set in free runs: RMS position / velocity / attitude error h s after each test
    start, and the fraction of rollouts that left the envelope, beside its one-step improvement."""
    rolled = [r for r in lines.values() if "rollout" in r]
    if not rolled:
        return []
    hs = list(next(iter(rolled[0]["rollout"].values()))["horizons"])
    out = ["| data set | model | one-step vs LA, all six / f_v | "
           + " | ".join(f"@{h} s: pos [m] / v [m/s] / att [°]" for h in hs) + " | left |",
           "|---|---|" + "---:|" * (len(hs) + 2)]
    for label, r in lines.items():
        for m, ro in r.get("rollout", {}).items():
            cells = [f"{r['mean_improvement_pct'][m]:.1f} / {_pct_cell(r['mean_improvement_fv_pct'][m])}"]
            for h in hs:
                b = ro["horizons"].get(h)
                cells.append(text.DASH if b is None else " / ".join(
                    text.num(b[k], d) for k, d in (("position", 2), ("v", 2), ("attitude", 1))))
            out.append(f"| {label} | {m} | " + " | ".join(cells) + f" | {100 * ro['left']:.1f} % |")
    return out


# ----------------------------------------------------------------------------- the experiment entry points


@dataclasses.dataclass(frozen=True)
class Run:
    """What an experiment's work function gets: the data, where to write, and the run's settings."""

    parts: object
    tmp: str
    config: StudyConfig
    seed: int
    recipe: str
    progress: bool
    cache_root: str = cache.DEFAULT_ROOT

    def prepared(self):
        p = self.config.protocol
        return pipeline.prepare(self.parts, p.rate_hz, p.horizon_s, self.seed, p.split)

    def key(self):
        return jax.random.PRNGKey(self.seed)

    def path(self, name: str) -> str:
        return os.path.join(self.tmp, name)


def run_experiment(name: str, work, config: StudyConfig, seed=0, recipe=None, data_dir=None, out_dir="reports",
                   cache_root=cache.DEFAULT_ROOT, progress=True, overwrite=False) -> dict:
    """Check ``OUT/<name>-<config>-seed<S>`` first, load the data, run ``work(Run)`` into a staged directory."""
    recipe = recipe or config.relu_recipe
    target = os.path.abspath(os.path.join(out_dir, f"{name}-{config.name}-seed{seed}"))
    outputs.check_target(target, "sweep", overwrite=overwrite)
    parts, path = cache.load_or_simulate(config.sim_preset, seed, data_dir, cache_root, progress, config.sim_vehicle,
                                         config.sim_via)
    with outputs.staged(target, "sweep", overwrite=overwrite) as tmp:
        payload = work(Run(parts, tmp, config, seed, recipe, progress, cache_root))
        payload = {"experiment": name, "config": config.name, "seed": seed, "recipe": recipe, "data": path,
                   **payload}
        payload["figures"] = {k: os.path.join(target, os.path.relpath(v, tmp)) for k, v in payload["figures"].items()}
        with open(os.path.join(tmp, "sweep.json"), "w") as fh:
            json.dump(outputs.jsonable(payload), fh, indent=1, allow_nan=False)
    print(f"wrote {os.path.join(target, 'sweep.json')}")
    return payload


def _hidden_units_work(run: Run) -> dict:
    rows = sweep_hidden_units(run.prepared(), run.config, run.recipe, run.config.sweep_hidden_units,
                              run.config.sweep_steps, run.key(), run.progress)
    png = plots.fig6_hidden_units([r["hidden_units"] for r in rows], [r["train_rms"] for r in rows],
                                  [r["val_rms"] for r in rows], run.path("sweep_hidden_units.png"),
                                  seconds=[r["seconds"] for r in rows])
    return {"rows": rows, "figures": {"fig6": str(png)}}


def _horizon_work(run: Run) -> dict:
    rows = sweep_horizon(run.parts, run.config, run.recipe, run.config.sweep_horizon_s, run.config.sweep_steps,
                         run.seed, run.key(), run.progress)
    png = plots.horizon_sweep(np.array([r["horizon_s"] for r in rows]),
                              {m: np.array([r[m]["fv_z"] for r in rows]) for m in (*LAG_MODELS, "relu-net")},
                              run.path("sweep_horizon.png"), "validation RMS, up-down fv_z (m/s²)")
    return {"rows": rows, "figures": {"horizon": str(png)}}


def _init_work(run: Run) -> dict:
    result = ablate_init(run.prepared(), run.config, run.key(), run.progress)
    png = plots.fig4_activity({k: np.asarray(result[k]["activity"]) for k in ("gaussian", "exemplar")},
                              run.path("ablate_init.png"))
    return {"result": result, "figures": {"fig4": str(png)}}


def _depth_work(run: Run) -> dict:
    result = sweep_depth(run.prepared(), run.config, run.key())
    return {**result, "sweep": dataclasses.asdict(run.config.depth_sweep), "figures": depth_figures(result, run.tmp)}


def _generality_work(run: Run) -> dict:
    lines = {}
    p = run.config.protocol
    for i, (label, vehicle, fraction) in enumerate(run.config.generality.lines):
        parts = run.parts if vehicle == run.config.sim_vehicle else cache.load_or_simulate(
            run.config.sim_preset, run.seed, None, run.cache_root, run.progress, vehicle, run.config.sim_via)[0]
        prepared = keep_training_parts(pipeline.prepare(parts, p.rate_hz, p.horizon_s, run.seed, p.split), fraction,
                                       run.seed)
        lines[label] = generality_line(prepared, run.config, jax.random.fold_in(run.key(), i))
        print(f"[generality] {label}: " + ", ".join(f"{m} {v:.1f} %" for m, v in
                                                    lines[label]["mean_improvement_pct"].items()), flush=True)
    table = "\n".join(generality_table(lines)) + "\n"
    outputs.write_text_atomic(run.path("generality.md"), table)
    print(table)
    return {"lines": lines, "table": table, "figures": {}}


def run_generality(config: StudyConfig, **kwargs) -> dict:
    """`make generality`: every model on each airframe and on 6 / 25 / 100 % of the training parts."""
    return run_experiment("generality", _generality_work, config, **kwargs)


def run_hidden_units(config: StudyConfig, **kwargs) -> dict:
    """`make sweep-hidden-units`: Fig. 6 over ``config.sweep_hidden_units``."""
    return run_experiment("sweep_hidden_units", _hidden_units_work, config, **kwargs)


def run_horizon(config: StudyConfig, **kwargs) -> dict:
    """`make sweep-horizon`: validation RMS against H for the lag models and relu-net."""
    return run_experiment("sweep_horizon", _horizon_work, config, **kwargs)


def run_init(config: StudyConfig, **kwargs) -> dict:
    """`make ablate-init`: gaussian vs exemplar at ``config.init_ablation_hidden_units`` (the paper's way)."""
    return run_experiment("ablate_init", _init_work, config, **kwargs)


def run_depth(config: StudyConfig, **kwargs) -> dict:
    """`make sweep-depth`: relu-deep depth, heads, training and K-step fine-tunes, with rollouts."""
    return run_experiment("sweep_depth", _depth_work, config, **kwargs)
