"""Benchmark: rollouts of every registry model over the test split, one jitted vmap/scan each.

Rollout cost depends on a model's shape, not its weights, so the closed-form
models are fitted (seconds) and the networks are initialised at their paper /
default sizes (relu-net: 6 × 2500 units on D = 390; relu-deep: the
DeepConfig default). Data: the simulator's cached ``paper`` preset (``tiny`` with
``--quick``; generated if absent). Timed: the first call (compile included) and
a second, warm call; 2 s rollouts from every 2 s of each test part. Target: all
models' rollouts under a minute on the 2-core machine.
"""

from __future__ import annotations

import time

import jax

from helijax import configs, features, models, rollout, training
from helijax.data import pipeline
from helijax.models import deep, linear, relu
from helijax.sim import cache


def _prepared(quick: bool):
    parts, _ = cache.load_or_simulate("tiny" if quick else "paper", 0, progress=False)
    p = configs.PROTOCOL
    return pipeline.prepare(parts, p.rate_hz, p.horizon_s, 0, p.split)


def _models(prepared, quick: bool) -> dict:
    """``{name: (predict_window, params)}`` for every model in the registry."""
    out = {name: (linear.predict_window, training.fit(name, prepared)[0]) for name in models.CLOSED_FORM}
    base = out["quadratic-lag"][1]
    train = prepared.splits["train"]
    win = features.flat_window(train.xy, train.index[:20000], train.num_lags)
    N = 64 if quick else configs.PAPER_HIDDEN_UNITS
    out["relu-net"] = (relu.predict_window, {"base": base, "heads": relu.init_exemplar(jax.random.PRNGKey(0), win, N,
                                                                                        unit_gain=True)})
    cfg = configs.tiny_deep() if quick else configs.DeepConfig()
    out["relu-deep"] = (deep.predict_window, deep.init_params(prepared, cfg, jax.random.PRNGKey(0), base))
    return out


def run(quick: bool) -> dict:
    prepared = _prepared(quick)
    test = prepared.splits["test"]
    cfg = rollout.with_envelope(configs.ROLLOUT, prepared.splits["train"])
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
