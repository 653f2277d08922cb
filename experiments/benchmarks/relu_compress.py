"""Benchmark: relu-net compressed for the controller against the uncompressed model — what was kept, and accuracy.

The compression (:func:`helijax.fitted.compress`) reads the training split for
unit activity and E[p pᵀ] and chooses its rank on the validation split. Its
accuracy depends on trained weights, so this uses a *fitted* relu-net: the run
given to ``make bench RELU_RUN=...`` (``--relu-run``; default: the relu-net of
the ``make reproduce`` report, if there is one), prepared from the dataset the
run records, exactly as it was fitted. Without a run, a short ``fast`` fit on
the simulator's cached ``paper`` preset is made here (stated in the JSON).

Reported, uncompressed vs compressed: one-step RMS per component on the
validation and test splits, and the 2 s rollout errors (position, velocity,
attitude; :func:`helijax.evaluation.rollout_metrics`) on both, with the
largest relative change and whether it is within ``TOLERANCE`` (the issue's 1 %).
"""

from __future__ import annotations

import functools
import time

import jax
import numpy as np

from helijax import configs, evaluation, fitted, rollout, runs, training
from helijax.data import load_dataset, pipeline
from helijax.dynamics import F_NAMES
from helijax.fitted import Model
from helijax.models import one_step_rms, relu
from helijax.sim import cache

TOLERANCE = 0.01  # relative change allowed on every reported figure (issue 21 §3)
FIT_STEPS = 2000  # fast-recipe steps of the fallback fit (every head below the paper schedule's best by then)
ROLLOUT_ERRORS = ("position", "v", "attitude")


def _run_prepared(run_dir):
    """The data a run was fitted on, prepared as its ``model.json`` says."""
    meta = runs.read_meta(run_dir)
    prep = meta["prepare"]
    return pipeline.prepare(load_dataset(meta["data"]["path"]), float(prep["rate_hz"]), float(prep["horizon_s"]),
                            int(prep["seed"]), tuple(prep["split"]))


@functools.lru_cache(maxsize=4)
def relu_pair(quick: bool, relu_run: str | None):
    """``(model, compressed model, choice, prepared, source)`` of the fitted relu-net the benchmarks time."""
    if relu_run:
        model, prepared, source = fitted.load_model(relu_run), _run_prepared(relu_run), relu_run
    else:
        parts, _ = cache.load_or_simulate("tiny" if quick else "paper", 0, progress=False)
        p = configs.PROTOCOL
        prepared = pipeline.prepare(parts, p.rate_hz, p.horizon_s, 0, p.split)
        recipe = configs.tiny_recipe() if quick else configs.fast_recipe(steps=FIT_STEPS, work_budget=None)
        params, _ = training.fit("relu-net", prepared, recipe, jax.random.PRNGKey(0))
        model = Model(params=params, name="relu-net", rate_hz=prepared.rate_hz, window_len=prepared.num_lags + 1,
                      controls=tuple(prepared.control_names), predict_window=relu.predict_window)
        source = f"fitted here: {recipe.name} recipe, {recipe.steps} steps, {'tiny' if quick else 'paper'} preset"
    t0 = time.perf_counter()
    cmodel, choice = fitted.compress(model, prepared)
    return model, cmodel, choice, prepared, source, time.perf_counter() - t0


def _rollout_2s(model: Model, split, maneuver_names, train_split) -> dict:
    """The 2 s row of the rollout evaluation (every 2 s of each part of ``split``): RMS errors, counts."""
    cfg = rollout.with_envelope(configs.ROLLOUT, train_split)
    ro = rollout.rollout_parts(model.predict_window, model.params, split, cfg)
    h = evaluation.rollout_metrics(ro, maneuver_names, cfg)["horizons"]["2"]
    return {k: h[k] for k in (*ROLLOUT_ERRORS, "n", "diverged")}


def _rel(new, old) -> float:
    return float((new - old) / old) if old else 0.0


def run(quick: bool, relu_run: str | None = None) -> dict:
    model, cmodel, choice, prepared, source, compress_s = relu_pair(quick, relu_run)
    heads = model.params["heads"]
    H, D, N = heads["W"].shape
    out = {"relu_net": source, "tolerance": TOLERANCE, "compress_s": round(compress_s, 2),
           "choice": choice.as_json(), "hidden_units": int(N), "window_width": int(D),
           "first_layer_floats": {"uncompressed": int(H * D * N),
                                  "compressed": int(np.size(cmodel.params["P"]) + np.size(cmodel.params["V"]))}}
    worst = 0.0
    for split_name in ("val", "test"):
        split = prepared.splits[split_name]
        a = one_step_rms(model.predict_window, model.params, split)
        b = one_step_rms(cmodel.predict_window, cmodel.params, split)
        rel = [_rel(y, x) for x, y in zip(a, b, strict=True)]
        out[f"one_step_rms_{split_name}"] = {"uncompressed": dict(zip(F_NAMES, map(float, a), strict=True)),
                                             "compressed": dict(zip(F_NAMES, map(float, b), strict=True)),
                                             "relative_change": dict(zip(F_NAMES, rel, strict=True))}
        ra, rb = (_rollout_2s(m, split, prepared.maneuver_names, prepared.splits["train"]) for m in (model, cmodel))
        rrel = {k: _rel(rb[k], ra[k]) for k in ROLLOUT_ERRORS}
        out[f"rollout_2s_{split_name}"] = {"uncompressed": ra, "compressed": rb, "relative_change": rrel}
        worst = max(worst, max(rel), max(rrel.values()))
    out["worst_relative_increase"] = worst
    out["within_tolerance"] = bool(worst <= TOLERANCE)
    return out
