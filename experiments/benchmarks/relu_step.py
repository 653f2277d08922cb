"""Benchmark: the six-head ReLU training step at the paper's shapes, next to a plain matmul roofline.

Shapes (Section V-B/D): B = 100 per head, N = 2500, D = (25 + 1) · 15 = 390, six heads.
Work counted per step (what is really done): per head forward 2·B·D·N, weight
gradient 2·B·D·N, output layer forward + its two gradients 3 · 2·B·N. The input
gradient is never formed (p is data). FLOP/s = that work / measured step time;
"% of roofline" divides by a jitted fp32 2048³ matmul measured in the same run.

Rows (each a full step: batch draw, forward, backward, optimiser update), all
:func:`helijax.training.relu_step.advance` as ``helijax fit`` runs it:
  library_paper          the paper recipe (SGD momentum), bf16 matmul operands, fp32 accumulation;
                         "% of roofline paired" divides each timed call by a roofline sample
                         taken just before it
  library_paper_float32  the same with fp32 matmuls
  library_fast(_bfloat16) the fast recipe (Adam), fp32 (its own) and bf16
model_shape_matmuls gives the two matmuls alone at these shapes: the step's ceiling.

Whole-schedule wall times are extrapolated from measured steps/s (stated as such).
Peak memory is the process's max RSS after a short ``paper``-recipe fit on a
paper-size synthetic data set (318 train parts × 951 samples ≈ 294 k examples).
Device-agnostic: runs on whatever ``jax.devices()[0]`` is. Measured numbers live
in ``bench/bench.json`` and the README, not here.
"""

from __future__ import annotations

import dataclasses
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from helijax import configs, features, training
from helijax.data import pipeline
from helijax.models import relu
from helijax.training import relu_data, relu_step

H = relu.NUM_HEADS
F = features.row_size(4)  # a helicopter's feature row: 7 + 2 · 4


def _flop_per_step(B, D, N):
    return H * (4 * B * D * N + 6 * B * N)


def roofline(n: int, reps: int) -> float:
    """GF/s of a jitted fp32 ``n × n @ n × n`` matmul (median of ``reps``)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n))
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n))
    return 2 * n**3 / _median_call_s(jax.jit(jnp.matmul), (a, b), reps) / 1e9


def _median_call_s(f, args, reps: int) -> float:
    """Median seconds of ``f(*args)`` over ``reps`` calls, after one warm-up (compile) call."""
    f(*args).block_until_ready()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        f(*args).block_until_ready()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _time_calls(run, carry, steps_per_call, reps, roof=None):
    """Seconds per step of each of ``reps`` calls; with ``roof`` (a no-argument GF/s probe) also a roofline
    sample taken just before each call, so that ratios pair measurements seconds apart."""
    carry = run(carry, jax.random.PRNGKey(0))  # compile + warm
    jax.block_until_ready(carry)
    ts, roofs = [], []
    for i in range(reps):
        if roof is not None:
            roofs.append(roof())
        t = time.perf_counter()
        carry = run(carry, jax.random.PRNGKey(i + 1))
        jax.block_until_ready(carry)
        ts.append((time.perf_counter() - t) / steps_per_call)
    return (ts, roofs) if roof is not None else ts


def _row(name, ts, B, D, N, **extra):
    t = statistics.median(ts)
    return {"variant": name, "ms_per_step": 1e3 * t, "ms_per_step_min": 1e3 * min(ts), "steps_per_s": 1.0 / t,
            "gflop_per_s": _flop_per_step(B, D, N) / t / 1e9, **extra}


def synthetic_split(num_parts, length, num_lags, seed=0):
    """A paper-size stand-in for a Split: smooth random per-sample features and targets (no physics)."""
    rng = np.random.default_rng(seed)
    t = np.arange(length)[None, :, None] / 50.0
    freq = rng.uniform(0.1, 2.0, (num_parts, 1, F))
    xy = np.sin(2 * np.pi * freq * t + rng.uniform(0, 6.3, (num_parts, 1, F))) * rng.uniform(0.2, 5, (1, 1, F))
    xy[..., 6] = 1.0  # the constant of x_t
    f = np.tanh(xy[..., :6]) * 3 + 0.1 * rng.standard_normal((num_parts, length, 6))
    index = features.example_index(np.full(num_parts, length), num_lags)
    return pipeline.Split(xy=jnp.asarray(xy, jnp.float32), f=jnp.asarray(f, jnp.float32), index=index,
                          num_lags=num_lags, parts=None)


def model_shape_matmuls(B, D, N, reps):
    """GF/s of the step's two matmuls alone (forward ``x W``, weight gradient ``xᵀ δ``), fp32 and bf16 operands."""
    out = {}
    key = jax.random.PRNGKey(0)
    for dtype in ("float32", "bfloat16"):
        x = jax.random.normal(key, (H, B, D)).astype(dtype)
        W = jax.random.normal(key, (H, D, N)).astype(dtype)
        dz = jax.random.normal(key, (H, B, N)).astype(dtype)
        xT = jnp.asarray(jnp.swapaxes(x, 1, 2))
        fwd = jax.jit(lambda a, b: jnp.einsum("hbd,hdn->hbn", a, b, preferred_element_type=jnp.float32))
        bwd = jax.jit(lambda a, b: jnp.einsum("hdb,hbn->hdn", a, b, preferred_element_type=jnp.float32))
        for name, f, args in (("forward", fwd, (x, W)), ("weight_grad", bwd, (xT, dz))):
            out[f"{name}_{dtype}_gflop_per_s"] = 2 * H * B * D * N / _median_call_s(f, args, reps) / 1e9
    return out


def library_variant(B, D, N, scan, reps, recipe_name="paper", matmul_dtype=None):
    """helijax.training.relu_step.advance on a synthetic data set (draws its own minibatches), as ``helijax fit``."""
    num_lags = D // F - 1
    split = synthetic_split(40, 400, num_lags)
    recipe = configs.relu_recipe(recipe_name, hidden_units=N, batch_size=B, chunk=scan)
    if matmul_dtype is not None:
        recipe = dataclasses.replace(recipe, matmul_dtype=matmul_dtype)
    D_ = (num_lags + 1) * F
    data = relu_step.TrainData(xy=split.xy, index=jnp.asarray(split.index), residual=jnp.asarray(
        np.asarray(split.f)[split.index[:, 0], split.index[:, 1]]), mean_D=jnp.zeros(D_), inv_std_D=jnp.ones(D_),
        target_std_H=jnp.ones(6), num_lags=num_lags)
    state = relu_step.init_state(relu.init_gaussian(jax.random.PRNGKey(0), D_, N, 0.01), recipe)
    run = lambda s, k: relu_step.advance(s, data, k, recipe, scan)[0]  # noqa: E731
    name = f"library_{recipe_name}" + ("" if matmul_dtype is None else f"_{matmul_dtype}")
    ts, roofs = _time_calls(run, state, scan, reps, roof=lambda: roofline(2048, 3))
    ratios = [_flop_per_step(B, D, N) / t / 1e9 / r for t, r in zip(ts, roofs, strict=True)]
    return _row(name, ts, B, D, N, scan=scan, matmul_dtype=recipe.matmul_dtype,
                pct_of_roofline_paired=100.0 * statistics.median(ratios),
                pct_of_roofline_paired_range=[100.0 * min(ratios), 100.0 * max(ratios)])


def paper_fit_memory(N, steps, length=951):
    """Max RSS of a ``paper``-recipe fit (``steps`` steps) on a paper-size synthetic Prepared."""
    p = configs.PROTOCOL
    num_lags = features.lags_for(p.horizon_s, p.rate_hz)
    splits = {"train": synthetic_split(p.split[0], length, num_lags, seed=0),
              "val": synthetic_split(p.split[1], length, num_lags, seed=1),
              "test": synthetic_split(8, length, num_lags, seed=2)}
    prepared = pipeline.Prepared(splits=splits, rate_hz=p.rate_hz, horizon_s=p.horizon_s, num_lags=num_lags,
                                 maneuver_names=(), dropped_parts=0)
    recipe = configs.paper_recipe(hidden_units=N, steps=steps, chunk=steps, eval_every=steps, checkpoint_every=steps)
    t = time.perf_counter()
    training.fit("relu-net", prepared, recipe, jax.random.PRNGKey(0))
    wall = time.perf_counter() - t
    t = time.perf_counter()
    D_ = (num_lags + 1) * F
    val = relu_data.make_train_data(prepared.splits["val"], relu.base_fit(prepared), np.zeros(D_, np.float32),
                                    np.ones(D_, np.float32))
    t_prep = time.perf_counter() - t
    heads = relu.init_gaussian(jax.random.PRNGKey(0), D_, N, 0.01)
    val_s = {}
    for dtype in ("float32", recipe.matmul_dtype):
        relu_step.residual_rms(heads, val, matmul_dtype=dtype).block_until_ready()
        t = time.perf_counter()
        relu_step.residual_rms(heads, val, matmul_dtype=dtype).block_until_ready()
        val_s[dtype] = time.perf_counter() - t
    return {"train_examples": prepared.splits["train"].num_examples,
            "val_examples": prepared.splits["val"].num_examples, "fit_steps": steps, "fit_wall_s": wall,
            "val_eval_s": val_s[recipe.matmul_dtype], "val_eval_float32_s": val_s["float32"],
            "base_and_residual_prep_s": t_prep,
            "max_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def run(quick: bool) -> dict:
    B, D = 100, (features.lags_for(configs.PROTOCOL.horizon_s, configs.PROTOCOL.rate_hz) + 1) * F
    N = 256 if quick else configs.PAPER_HIDDEN_UNITS
    scan = 10 if quick else 100
    reps = 2 if quick else 5
    out = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "B": B, "D": D, "N": N,
           "heads": H, "gflop_per_step": _flop_per_step(B, D, N) / 1e9,
           "note": "medians; compare ratios within this file only (the machine may be shared)"}
    out["roofline_gflop_per_s_before"] = roofline(1024 if quick else 2048, 3 if quick else 5)
    rows = [library_variant(B, D, N, scan, reps), library_variant(B, D, N, scan, reps, "paper", "float32")]
    if not quick:
        rows += [library_variant(B, D, N, scan, reps, "fast", "bfloat16"), library_variant(B, D, N, scan, reps, "fast")]
        out["model_shape_matmuls"] = model_shape_matmuls(B, D, N, 20)
    out["roofline_gflop_per_s_after"] = roofline(1024 if quick else 2048, 3 if quick else 5)
    roof = max(out["roofline_gflop_per_s_before"], out["roofline_gflop_per_s_after"])
    for r in rows:
        r["pct_of_roofline"] = 100.0 * r["gflop_per_s"] / roof
    out["variants"] = rows
    lib = rows[0]
    paper, fast = configs.paper_recipe(), configs.fast_recipe()
    out["paper_schedule_wall_min_extrapolated"] = paper.steps / lib["steps_per_s"] / 60
    fast_row = next((r for r in rows if r["variant"] == "library_fast"), lib)  # fast's own dtype (float32)
    out["fast_schedule_wall_min_extrapolated"] = fast.steps / fast_row["steps_per_s"] / 60
    if not quick:
        mem = paper_fit_memory(N, steps=200)
        out["paper_fit_memory"] = mem
        # validation passes add to the schedules: paper every 10 000 steps, fast every 2 000
        out["paper_schedule_wall_min_with_eval"] = (out["paper_schedule_wall_min_extrapolated"]
                                                    + (paper.steps // paper.eval_every) * mem["val_eval_s"] / 60)
        out["fast_schedule_wall_min_with_eval"] = (out["fast_schedule_wall_min_extrapolated"]
                                                   + (fast.steps // fast.eval_every) * mem["val_eval_s"] / 60)
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
