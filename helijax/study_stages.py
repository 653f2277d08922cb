"""The study's stages, each a function of its config subtree, its inputs and the study's key.

Every function here computes one stage of :func:`helijax.study.run_study` and
returns a :mod:`helijax.stage_results` value, so its result can be kept in the
stage store (:mod:`helijax.store`) and read back instead of computed again.
Fitting and scoring are apart: the fits return :class:`Fitted` models, and the
rollout and MPC stages score stored fits, so a changed ``rollout.*`` or ``mpc.*``
setting re-scores without refitting. Each stage folds the study key with the
same constant as before the store (1 relu-net, 2 the init ablation, 3 Fig. 6,
4 relu-deep, 5 its fine-tune, 6 the MLP, 8 the no-history ablation, 9
relu-net-ms), so results are unchanged.

:data:`SUBTREES` says which part of the study config each stage reads: that part,
and nothing else of the config, goes into the stage's key.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time

import jax

from helijax import evaluation, models, mpc, rollout, store, sweeps, training
from helijax.configs import ReluMultistepRecipe, StudyConfig
from helijax.fitted import compress, fitted_relu_net
from helijax.mpc import guards
from helijax.stage_results import Fitted
from helijax.training import multistep
from helijax.training.checkpoints import Checkpoints

# Bump a stage's version when its result changes meaning for the same inputs (the code id already
# changes with any source edit; a version names the change in the entry).
VERSION = 1


def recipe_json(recipe) -> dict:
    """A config dataclass as the plain dict kept in a run's model.json and the report."""
    return dataclasses.asdict(recipe)


def subtree(stage: str, config: StudyConfig, recipe_name: str) -> dict:
    """The part of ``config`` that stage ``stage`` reads (resolved: recipes as they run, not by name)."""
    main = config.recipe(recipe_name)
    if stage == "baselines":
        return {"linear": config.linear}
    if stage == "relu-net":
        return {"recipe": main}
    if stage == "mlp":
        return {"mlp": config.mlp}
    if stage == "init-ablation":
        return {k: getattr(config, k) for k in ("init_ablation_hidden_units", "init_ablation_steps",
                                               "init_ablation_stable_fraction", "init_ablation_backoff",
                                               "init_ablation_retries")}
    if stage == "history-ablation":
        return {"protocol": config.protocol, "linear": config.linear,
                "recipes": [config.recipe(recipe_name, **arm) for arm in history_arms(config)]}
    if stage == "hidden-unit-sweep":
        return {"grid": config.fig6_hidden_units, "steps": config.fig6_steps,
                "recipes": [sweep_recipe(config, recipe_name, n, config.fig6_steps) for n in config.fig6_hidden_units]}
    if stage == "relu-deep":
        return {"deep": config.deep}
    if stage == "relu-deep-multistep":
        return {"multistep": config.multistep}
    if stage == "relu-net-ms":
        return {"relu_multistep": config.relu_multistep, "recipe": main}
    if stage == "rollout":
        return {"rollout": config.rollout}
    if stage == "mpc":
        return {"mpc": config.mpc}
    raise ValueError(f"unknown study stage {stage!r}")


FITS = ("baselines", "relu-net", "mlp", "relu-deep", "relu-deep-multistep", "relu-net-ms")  # stages that fit
STORED = (*FITS[:3], "init-ablation", "history-ablation", "hidden-unit-sweep", *FITS[3:], "rollout", "mpc")  # order


def input_keys(stage: str, keys: dict[str, str], config: StudyConfig) -> dict[str, str]:
    """The keys of the results stage ``stage`` reads, from ``keys`` (each fitted model's name -> its stage's key).

    A fine-tune reads its start; the rollouts read every fit; MPC the fits of the models it flies; the
    others read only the prepared data (an input of every stage, added by the runner).
    """
    if stage == "relu-deep-multistep":
        return {"relu-deep": keys["relu-deep"]}
    if stage == "relu-net-ms":
        return {"relu-net": keys["relu-net"]}
    if stage == "rollout":
        return dict(keys)
    if stage == "mpc":
        return {m: keys[m] for m in config.mpc.models if m in keys}
    return {}


def produces(stage: str) -> tuple[str, ...]:
    """The fitted models a stage's result holds, by the name the study gives them (none for a scoring stage)."""
    if stage == "baselines":
        return models.CLOSED_FORM
    return (stage,) if stage in FITS else ()


BEYOND_THE_PAPER = ("relu-deep", "relu-deep-multistep", "relu-net-ms", "rollout")


def plan_keys(config: StudyConfig, recipe_name: str, seed: int, data: str, *, extensions: bool = True,
              fly_mpc: bool = True) -> dict[str, str]:
    """Every stored stage's key for a study run, computed without running anything (what a run will look up)."""
    common = {"prepared": store.stage_key("prepared", VERSION, {"protocol": config.protocol}, seed, {}, data)}
    keys, out = {}, {}
    for stage in STORED:
        if (stage in BEYOND_THE_PAPER and not extensions) or (stage == "mpc" and not fly_mpc):
            continue
        out[stage] = store.stage_key(stage, VERSION, subtree(stage, config, recipe_name), seed,
                                     {**common, **input_keys(stage, keys, config)}, data)
        keys.update(dict.fromkeys(produces(stage), out[stage]))
    return out


def history_arms(config: StudyConfig) -> list[dict]:
    """The recipe overrides of the no-history ablation's arms (:func:`helijax.sweeps.history_ablation`)."""
    arm = dict(hidden_units=config.history_ablation_hidden_units, steps=config.history_ablation_steps,
               base="quadratic-lag")
    return [arm, dict(arm, net_inputs="current")]


def sweep_recipe(config: StudyConfig, recipe_name: str, n: int, steps):
    """Fig. 6's recipe at N = ``n`` (N is the swept variable: the plan, which would choose it, is off)."""
    return config.recipe(recipe_name, hidden_units=int(n), steps=steps, budget_s=None, work_budget=None)


# ----------------------------------------------------------------------------- fits


def fit_baselines(prepared, linear) -> dict[str, Fitted]:
    """The closed-form models of Section III and V-E (Eq. 3–5, least squares Eq. 2), by name."""
    out = {}
    for name in models.CLOSED_FORM:
        params, _ = training.fit(name, prepared, linear)
        out[name] = Fitted(name, params, recipe_json(linear))
    return out


def checkpoint_dir(work_dir: str | None) -> str | None:
    """Where a training stage keeps its checkpoints in its working directory (None: keeps none)."""
    return None if work_dir is None else os.path.join(work_dir, "checkpoints")


@contextlib.contextmanager
def resumable(work_dir: str | None, name: str, prepared, config):
    """:class:`Checkpoints` of a fine-tune in ``work_dir``, resumed when it holds some (None: no checkpoints)."""
    if work_dir is None:
        yield None
        return
    ckpt = Checkpoints(checkpoint_dir(work_dir), training.run_identity(name, prepared, config),
                       max_to_keep=config.max_to_keep, resume=True)
    try:
        yield ckpt
    finally:
        ckpt.close()


def fit_relu_net(prepared, recipe, key, progress: bool = False, work_dir: str | None = None) -> Fitted:
    """The ReLU Network Model (Eq. 6–8) with the study's recipe; its facts hold what the fit chose.

    ``work_dir``: checkpoints there, and a killed fit resumes from them (here and in the other fits)."""
    t0 = time.perf_counter()
    params, report = training.fit("relu-net", prepared, recipe, jax.random.fold_in(key, 1), progress=progress,
                                  checkpoint_dir=checkpoint_dir(work_dir), resume=True)
    seconds = time.perf_counter() - t0
    ran = recipe_json(report.config)
    return Fitted("relu-net", params, ran, {"recipe": ran, "choice": report.choice, "best_val": report.best_val,
                                            "seconds": seconds})


def fit_mlp(prepared, mlp_config, key, progress: bool = False, work_dir: str | None = None) -> Fitted:
    """The generic MLP on the same windows and split: the row every helijax model has to beat."""
    t0 = time.perf_counter()
    params, _ = training.fit("mlp", prepared, mlp_config, jax.random.fold_in(key, 6), progress=progress,
                             checkpoint_dir=checkpoint_dir(work_dir), resume=True)
    return Fitted("mlp", params, recipe_json(mlp_config), {"seconds": time.perf_counter() - t0})


def fit_relu_deep(prepared, deep, key, progress: bool = False, work_dir: str | None = None) -> Fitted:
    """relu-deep, one step ahead, on relu-net's free-run base."""
    t0 = time.perf_counter()
    params, _ = training.fit("relu-deep", prepared, deep, jax.random.fold_in(key, 4), progress=progress,
                             checkpoint_dir=checkpoint_dir(work_dir), resume=True)
    return Fitted("relu-deep", params, recipe_json(deep), {"config": recipe_json(deep),
                                                          "seconds": time.perf_counter() - t0})


def fine_tune_relu_deep(prepared, ms, deep_fit: Fitted, key, progress: bool = False,
                        work_dir: str | None = None) -> Fitted:
    """relu-deep's K-step fine-tune (the stored relu-deep its start)."""
    t0 = time.perf_counter()
    with resumable(work_dir, "relu-deep-multistep", prepared, ms) as ckpt:
        tuned, _ = multistep.fine_tune(deep_fit.params, prepared, ms, jax.random.fold_in(key, 5), checkpoints=ckpt,
                                       progress=progress)
    return Fitted("relu-deep", tuned, recipe_json(ms), {"config": recipe_json(ms), "seconds": time.perf_counter() - t0})


def fine_tune_relu_net(prepared, ms, recipe, relu_fit: Fitted, key, progress: bool = False) -> Fitted:
    """``relu-net-ms``: the study's relu-net, its η heads K-step fine-tuned (the base and one-step fit reused).

    Not checkpointed: :func:`helijax.training.multistep.fine_tune_relu` takes no checkpoints yet."""
    t0 = time.perf_counter()
    tuned, report = multistep.fine_tune_relu(relu_fit.params, prepared, ms, jax.random.fold_in(key, 9),
                                             progress=progress)
    seconds = time.perf_counter() - t0
    return Fitted("relu-net-ms", tuned, recipe_json(ReluMultistepRecipe(recipe, ms)),
                  {"config": recipe_json(ms), "seconds": seconds, "kept": report.history[-1].get("kept"),
                   "best_val_score": report.best_val, "history": report.history})


# ----------------------------------------------------------------------------- ablations and Fig. 6


def init_ablation(prepared, config: StudyConfig, key, progress: bool = False) -> dict:
    """Gaussian vs exemplar initialisation (Section V-C, Fig. 4); reads ``subtree('init-ablation')``."""
    return sweeps.ablate_init(prepared, config, jax.random.fold_in(key, 2), progress)


def history_ablation(parts, prepared, config: StudyConfig, recipe_name: str, key, progress: bool = False) -> dict:
    """The no-history ablation (QL at H = 0 + η on x_t, y_t, ...); reads ``subtree('history-ablation')``."""
    return sweeps.history_ablation(parts, prepared, config, recipe_name, jax.random.fold_in(key, 8), progress)


def hidden_unit_sweep(prepared, config: StudyConfig, recipe_name: str, key) -> list[dict]:
    """Train and validation RMS against N (Fig. 6); reads ``subtree('hidden-unit-sweep')``."""
    return sweeps.sweep_hidden_units(prepared, config, recipe_name, config.fig6_hidden_units, config.fig6_steps,
                                     jax.random.fold_in(key, 3))


# ----------------------------------------------------------------------------- scoring stored fits


def rollouts(prepared, rollout_config, fits: dict[str, Fitted]) -> dict:
    """Multi-step rollouts of every fit on the test split: ``{"models": {name: block}, "config", wall times}``.

    The blocks are merged into the metrics by the caller (nothing is changed in place)."""
    block = evaluation.evaluate_rollouts({m: (f.spec.predict_window, f.params) for m, f in fits.items()},
                                         prepared.splits["test"], prepared.maneuver_names,
                                         rollout.with_envelope(rollout_config, prepared.splits["train"]))
    return {"models": block["models"], "config": block["config"], "wall_s": block["wall_s"],
            "total_wall_s": block["total_wall_s"]}


def fly(prepared, mpc_config, fits: dict[str, Fitted], seed: int, progress: bool = False) -> dict:
    """The report's MPC table: each fit of ``mpc_config.models`` steering the simulator (``helijax.mpc``).

    ``-> {"block": the table, "figure": the trajectories figure's data}`` (the flights themselves are not kept).
    """
    fitted = {m: (f.spec, f.params) for m, f in fits.items()}
    models_ = mpc.models_from_fitted(fitted, prepared.rate_hz, prepared.num_lags, prepared.control_names)
    for m, model in models_.items():  # the real-time controller's relu-net (make bench)
        if mpc_config.relu_compressed and fitted_relu_net(model):
            models_[m], _ = compress(model, prepared, mpc_config.relu_compress)
    rng = guards.data_range(prepared.splits["train"], mpc_config.guard)  # every model's data is the study's
    block, flights = mpc.evaluate_models(models_, mpc_config, seed=seed, progress=progress,
                                         ranges=dict.fromkeys(models_, rng))
    return {"block": block, "figure": mpc.figure_data(block, flights)}
