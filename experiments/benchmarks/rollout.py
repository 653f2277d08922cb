"""Benchmark (issue 8): rollouts of every registry model over the test split, one jitted vmap/scan each.

Rollout cost depends on a model's shape, not its weights, so the closed-form
models are fitted (seconds) and the networks are initialised at their paper /
default sizes (relu-net: 6 × 2500 units on D = 390; relu-deep: the
DeepConfig default). Data: ``data/sim-paper-0`` if present, else the simulator's
``paper`` preset (``tiny`` with ``--quick``). Timed: the first call (compile
included) and a second, warm call; 2 s rollouts from every 2 s of each test
part. Target: all models' rollouts under a minute on the 2-core machine.
"""

from __future__ import annotations

import os
import time


def _prepared(quick: bool):
    from helijax.data import pipeline
    from helijax.data.dataset import load_dataset

    preset = "tiny" if quick else "paper"
    path = os.path.join("data", f"sim-{preset}-0")
    if os.path.isdir(path):
        parts = load_dataset(path)
    else:
        from helijax.sim import simulate

        parts = simulate(preset, seed=0, progress=False)
    return pipeline.prepare(parts, rate_hz=50.0, horizon_s=0.5, seed=0)


def _models(prepared, quick: bool) -> dict:
    """``{name: (predict_window, params)}`` for every model in the registry."""
    import jax

    from helijax import features, models
    from helijax.models import deep, linear, relu

    out = {}
    for name in models.MODEL_NAMES:
        spec = models.get(name)
        if spec.predict_window is linear.predict_window:
            out[name] = (spec.predict_window, spec.fit(prepared, None, None))
    base = out["quadratic-lag"][1]
    train = prepared.splits["train"]
    if "relu-net" in models.MODEL_NAMES:
        win = features.flat_window(train.xy, train.index[:20000], train.num_lags)
        heads = relu.init_exemplar(jax.random.PRNGKey(0), win, 64 if quick else 2500, unit_gain=True)
        out["relu-net"] = (relu.predict_window, {"base": base, "heads": heads})
    cfg = deep.DeepConfig.tiny() if quick else deep.DeepConfig()
    out["relu-deep"] = (deep.predict_window, deep.init_params(prepared, cfg, jax.random.PRNGKey(0), base))
    return out


def run(quick: bool) -> dict:
    from helijax import rollout

    prepared = _prepared(quick)
    test = prepared.splits["test"]
    cfg = rollout.RolloutConfig()
    result = {"test_parts": int(test.parts.num_parts)}
    first_total, warm_total = 0.0, 0.0
    for name, (fn, params) in _models(prepared, quick).items():
        t0 = time.perf_counter()
        ro = rollout.rollout_parts(fn, params, test, cfg)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        rollout.rollout_parts(fn, params, test, cfg)
        warm = time.perf_counter() - t0
        result[f"{name}_first_s"] = round(first, 3)
        result[f"{name}_warm_s"] = round(warm, 3)
        first_total, warm_total = first_total + first, warm_total + warm
        result["rollouts"] = int(ro.starts.shape[0])
        result["steps_per_rollout"] = int(ro.pred.shape[1] - 1)
    result["all_models_first_s"] = round(first_total, 3)
    result["all_models_warm_s"] = round(warm_total, 3)
    result["target_all_models_s"] = 60.0
    return result
