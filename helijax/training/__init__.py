"""Fitting every model: closed form (least squares, Eq. 2) or trained by the one loop (:mod:`.loop`).

    params, report = training.fit("relu-net", prepared, configs.fast_recipe(), key,
                                  checkpoint_dir="run/checkpoints", resume=False)

Trainers: :mod:`.relu_fit` (the paper's six heads: its data :mod:`.relu_data`, its step :mod:`.relu_step`,
its plan :mod:`.relu_budget`), :mod:`.relu_deep`, :mod:`.multistep` (K-step fine-tunes of relu-deep and relu-net;
``relu-net-ms`` is relu-net fitted, then fine-tuned), :mod:`.mlp`. All share :mod:`.loop`, :mod:`.optim` and
:mod:`.checkpoints`.
"""

from __future__ import annotations

import dataclasses

import jax

from helijax import models
from helijax.configs import DeepConfig, LinearConfig, MLPConfig, ReluMultistepRecipe, fast_recipe
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.models import linear
from helijax.training import mlp, multistep, relu_deep, relu_fit
from helijax.training.checkpoints import Checkpoints
from helijax.training.loop import FitReport

DEFAULT_CONFIGS = {"relu-net": fast_recipe, "relu-net-ms": ReluMultistepRecipe, "relu-deep": DeepConfig,
                   "mlp": MLPConfig}


def default_config(name: str):
    """The configuration a model is fitted with when none is given."""
    models.get(name)
    return DEFAULT_CONFIGS.get(name, LinearConfig)()


def run_identity(name: str, prepared, config) -> dict:
    """What a training run *is*, for its checkpoints: model, data fingerprint, protocol and config."""
    return {"model": name, "data": pipeline.fingerprint(prepared), "split_seed": prepared.seed,
            "rate_hz": prepared.rate_hz, "horizon_s": prepared.horizon_s,
            "config": dataclasses.asdict(config)}


def fit(name: str, prepared, config=None, key=None, *, checkpoint_dir=None, resume: bool = False,
        progress: bool = False, plan: dict | None = None):
    """Fit model ``name`` to ``prepared``: ``-> (params, FitReport)``.

    ``config`` is the model's config class (:mod:`helijax.configs`; None:
    :func:`default_config`). Trained models write resumable checkpoints to
    ``checkpoint_dir`` when given; ``resume`` continues the run found there.
    ``plan``: relu-net and relu-net-ms replay this recorded plan of an earlier fit
    (:mod:`.relu_budget`) instead of planning.
    """
    spec = models.get(name)
    config = default_config(name) if config is None else config
    if not isinstance(config, spec.config_class):
        raise HelijaxError(f"{name} takes a {spec.config_class.__name__}, not a {type(config).__name__}")
    key = jax.random.PRNGKey(0) if key is None else key
    if name in models.CLOSED_FORM:
        return linear.fit(prepared, config, model=name), FitReport(config, [], [], [], None)
    config = config.validate()
    checkpoints = None
    if checkpoint_dir is not None:
        checkpoints = Checkpoints(checkpoint_dir, run_identity(name, prepared, config),
                                  max_to_keep=config.max_to_keep, resume=resume)
    fitters = {"relu-net": relu_fit.fit, "relu-net-ms": fit_relu_ms, "relu-deep": relu_deep.fit, "mlp": mlp.fit}
    if name not in fitters:
        raise HelijaxError(f"no trainer for model '{name}'")
    if plan is not None and name not in ("relu-net", "relu-net-ms"):
        raise HelijaxError(f"a recorded plan replays a relu-net fit, not {name}")
    extra = {} if plan is None else {"plan": plan}
    try:
        return fitters[name](prepared, config, key, checkpoints=checkpoints, progress=progress, **extra)
    finally:
        if checkpoints is not None:
            checkpoints.close()


def fit_relu_ms(prepared, config: ReluMultistepRecipe, key, *, checkpoints=None, progress=False, plan=None):
    """``relu-net-ms``: relu-net one step ahead (checkpointed, resumable), then the K-step fine-tune of its η.

    ``-> (params, FitReport)``; the report is the fine-tune's, its history led by the one-step fit's best
    validation RMS.
    """
    k_fit, k_tune = jax.random.split(key)
    params, one_step = relu_fit.fit(prepared, config.recipe, k_fit, checkpoints=checkpoints, progress=progress,
                                    plan=plan)
    tuned, report = multistep.fine_tune_relu(params, prepared, config.multistep, k_tune, progress=progress)
    report.config = config
    report.history.insert(0, {"one_step_best_val": one_step.best_val, "one_step_best_step": one_step.best_step})
    return tuned, report
