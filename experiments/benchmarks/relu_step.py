"""Benchmark: the six-head ReLU training step at the paper's shapes, next to a plain matmul roofline.

Shapes (Section V-B/D): B = 100 per head, N = 2500, D = (25 + 1) · 15 = 390, six heads.
Work counted per step (what is really done): per head forward 2·B·D·N, weight
gradient 2·B·D·N, output layer forward + its two gradients 3 · 2·B·N. The input
gradient is never formed (p is data). FLOP/s = that work / measured step time;
"% of roofline" divides by a jitted fp32 2048³ matmul measured in the same run.

Variants (each a full step: batch draw, forward, backward, optimiser update):
  library_paper      helijax.training.train_chunk as ``helijax fit --recipe paper`` runs it (the
                     production path): minibatches of 100 steps drawn by one jitted call in both
                     layouts x [H,B,D] and xT [H,D,B], hand-written gradient, bf16 matmul operands
                     with fp32 accumulation, SGD momentum, lax.scan; "% of roofline paired" divides
                     each timed call by a roofline sample taken just before it
  library_paper_float32  the same with fp32 matmuls
  library_fast(_float32) the same with the fast recipe's Adam
  vmap_HDN           the previous production step: in-graph batch gather, jax.grad, optax; heads
                     stacked W [H, D, N] (what vmap lowers to)
  layout_HND         W stored [H, N, D]
  layout_DHN         W stored [D, H, N]
  shared_batch       one minibatch for all six heads (statistically the same per head; different matmuls)
  bf16_matmul        bf16 operands, fp32 accumulation, on the vmap_HDN graph (XLA upcasts the
                     transposed weight-gradient dot back to fp32 here; the library avoids that)
  bf16_momentum      fp32 matmuls, momentum buffer in bf16 (less memory traffic in the update)
  adam               the fast recipe's optimiser on the vmap_HDN graph
  scan_1             ``scan = 1``: one step per jitted call, with and without buffer donation
model_shape_matmuls gives the two matmuls alone at these shapes: the step's ceiling.

Whole-schedule wall times are extrapolated from measured steps/s (stated as such).
Peak memory is the process's max RSS after a short ``paper``-recipe fit on a
paper-size synthetic data set (318 train parts × 951 samples ≈ 294 k examples).
Device-agnostic: runs on whatever ``jax.devices()[0]`` is.

Recorded on the 2-core CPU, 2026-12-14 (ms/step medians; % of the fp32 2048³ roofline):
  make bench 04:10 UTC, quiet machine, roofline 270 GF/s, library still carrying a bf16
    copy of W: library_paper 11.3 (77 %), library_paper_float32 19.2 (45 %),
    library_fast 15.1, vmap_HDN (the session-1 production graph) 20.3, bf16_matmul 12.9.
  alternating runs 04:37 UTC, roofline 255–265, W cast at the top of the step (the
    final code): library_paper 10.1–10.3 (87–90 %), library_fast 13.1.
  make bench 05:23 UTC, final code, while the machine slowed (roofline 245 before, 153
    after): library_paper 12.1, paired 79 % (76–88 %); library_paper_float32 18.8 (53 %);
    library_fast 15.7; model_shape_matmuls fwd/grad fp32 176/169 GF/s, bf16 615/493.
  The step at the start of the session: 22.1 (40 %).
End-to-end ``helijax fit relu-net --recipe paper`` on the paper preset (not part of
make bench: 40 minutes): 41.4 min (bf16 copy of W) and 42.8 min (final code, machine
slowed from 98 to 64–74 steps/s mid-run), validation and checkpoints included; max RSS
2.08 / 1.89 GB. ``--recipe fast``: 5.1 min, max RSS 2.27 GB.
"""

from __future__ import annotations

import functools
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

H = 6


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


def _eta(p, x, layout, shared, dtype):
    spec = {"HDN": "hdn", "HND": "hnd", "DHN": "dhn"}[layout]
    eq = ("bd," if shared else "hbd,") + spec + "->hbn"
    z = jnp.einsum(eq, x.astype(dtype), p["W"].astype(dtype), preferred_element_type=jnp.float32)
    return jnp.einsum("hbn,hn->hb", jnp.maximum(z + p["B"][:, None, :], 0.0), p["w"]) + p["b"][:, None]


def _variant_step(layout="HDN", shared=False, dtype=jnp.float32, acc_dtype=None, opt="momentum",
                  X_ExD=None, R_ExH=None, B=100):
    tx = optax.sgd(1e-6, momentum=0.95, accumulator_dtype=acc_dtype) if opt == "momentum" else optax.adam(1e-4)
    E = X_ExD.shape[0]

    def loss(p, x, r):
        return jnp.sum(jnp.mean((_eta(p, x, layout, shared, dtype) - r) ** 2, -1))

    def step(carry, key):
        p, s = carry
        if shared:
            i = jax.random.randint(key, (B,), 0, E)
            x, r = X_ExD[i], R_ExH[i].T
        else:
            i = jax.random.randint(key, (H, B), 0, E)
            x, r = X_ExD[i], jnp.take_along_axis(R_ExH[i], jnp.arange(H)[:, None, None], -1)[..., 0]
        g = jax.grad(loss)(p, x, r)
        u, s = tx.update(g, s, p)
        return (optax.apply_updates(p, u), s), None

    return step, tx


def _init(layout, D, N):
    key = jax.random.PRNGKey(0)
    W = jax.random.normal(key, (H, D, N)) * 0.05
    W = {"HDN": W, "HND": jnp.swapaxes(W, 1, 2), "DHN": jnp.transpose(W, (1, 0, 2))}[layout]
    return {"W": W, "B": jnp.zeros((H, N)), "w": jnp.full((H, N), 0.01), "b": jnp.zeros(H)}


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


def _scan_runner(step, scan, donate=True):
    if scan == 1:
        return jax.jit(lambda c, k: step(c, k)[0], donate_argnums=(0,) if donate else ())

    @functools.partial(jax.jit, donate_argnums=(0,) if donate else ())
    def run(carry, key):
        return jax.lax.scan(step, carry, jax.random.split(key, scan))[0]

    return run


def time_variant(name, B, D, N, scan, reps, X_ExD, R_ExH, donate=True, **kw):
    layout = kw.get("layout", "HDN")
    step, tx = _variant_step(X_ExD=X_ExD, R_ExH=R_ExH, B=B, **kw)
    p = _init(layout, D, N)
    ts = _time_calls(_scan_runner(step, scan, donate), (p, tx.init(p)), scan, reps)
    return _row(name, ts, B, D, N, scan=scan, donate=donate)


def _row(name, ts, B, D, N, **extra):
    t = statistics.median(ts)
    return {"variant": name, "ms_per_step": 1e3 * t, "ms_per_step_min": 1e3 * min(ts), "steps_per_s": 1.0 / t,
            "gflop_per_s": _flop_per_step(B, D, N) / t / 1e9, **extra}


def synthetic_split(num_parts, length, num_lags, seed=0):
    """A paper-size stand-in for a Split: smooth random per-sample features and targets (no physics)."""
    from helijax import features
    from helijax.data import pipeline

    rng = np.random.default_rng(seed)
    t = np.arange(length)[None, :, None] / 50.0
    freq = rng.uniform(0.1, 2.0, (num_parts, 1, 15))
    xy = np.sin(2 * np.pi * freq * t + rng.uniform(0, 6.3, (num_parts, 1, 15))) * rng.uniform(0.2, 5, (1, 1, 15))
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
    """helijax.training.train_chunk on a synthetic data set (draws its own minibatches), as ``helijax fit`` runs it."""
    from helijax import training
    from helijax.models import relu

    num_lags = D // 15 - 1
    split = synthetic_split(40, 400, num_lags)
    recipe = training.Recipe.named(recipe_name, hidden_units=N, batch_size=B, chunk=scan)
    if matmul_dtype is not None:
        recipe = training.dataclasses.replace(recipe, matmul_dtype=matmul_dtype)
    D_ = (num_lags + 1) * 15
    data = training.TrainData(xy=split.xy, index=jnp.asarray(split.index), residual=jnp.asarray(
        np.asarray(split.f)[split.index[:, 0], split.index[:, 1]]), mean_D=jnp.zeros(D_), inv_std_D=jnp.ones(D_),
        target_std_H=jnp.ones(6), num_lags=num_lags)
    state = training.init_state(relu.init_gaussian(jax.random.PRNGKey(0), D_, N, 0.01), recipe)
    run = lambda s, k: training.train_chunk(s, data, k, recipe, scan)[0]  # noqa: E731
    name = f"library_{recipe_name}" + ("" if matmul_dtype is None else f"_{matmul_dtype}")
    ts, roofs = _time_calls(run, state, scan, reps, roof=lambda: roofline(2048, 3))
    ratios = [_flop_per_step(B, D, N) / t / 1e9 / r for t, r in zip(ts, roofs, strict=True)]
    return _row(name, ts, B, D, N, scan=scan, matmul_dtype=recipe.matmul_dtype,
                pct_of_roofline_paired=100.0 * statistics.median(ratios),
                pct_of_roofline_paired_range=[100.0 * min(ratios), 100.0 * max(ratios)])


def paper_fit_memory(N, steps, num_parts=318 + 152, length=951):
    """Max RSS of a ``paper``-recipe fit (``steps`` steps) on a paper-size synthetic Prepared."""
    from helijax import training
    from helijax.data import pipeline
    from helijax.models import relu

    def split(p0, n):
        s = synthetic_split(n, length, 25, seed=p0)
        return s

    prepared = pipeline.Prepared(splits={"train": split(0, 318), "val": split(1, 152), "test": split(2, 8)},
                                 rate_hz=50.0, horizon_s=0.5, num_lags=25, maneuver_names=(), dropped_parts=0)
    del num_parts
    recipe = training.Recipe.paper(hidden_units=N, steps=steps, chunk=steps, eval_every=steps,
                                   checkpoint_every=steps)
    t = time.perf_counter()
    _, report = training.fit(prepared, recipe, jax.random.PRNGKey(0), progress=False)
    wall = time.perf_counter() - t
    t = time.perf_counter()
    val = training.make_train_data(prepared.splits["val"], relu.base_fit(prepared), np.zeros(390, np.float32),
                                   np.ones(390, np.float32))
    t_prep = time.perf_counter() - t
    heads = relu.init_gaussian(jax.random.PRNGKey(0), 390, N, 0.01)
    val_s = {}
    for dtype in ("float32", recipe.matmul_dtype):
        training.residual_rms(heads, val, matmul_dtype=dtype).block_until_ready()
        t = time.perf_counter()
        training.residual_rms(heads, val, matmul_dtype=dtype).block_until_ready()
        val_s[dtype] = time.perf_counter() - t
    return {"train_examples": prepared.splits["train"].num_examples,
            "val_examples": prepared.splits["val"].num_examples, "fit_steps": steps, "fit_wall_s": wall,
            "val_eval_s": val_s[recipe.matmul_dtype], "val_eval_float32_s": val_s["float32"],
            "base_and_residual_prep_s": t_prep,
            "max_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}


def run(quick: bool) -> dict:
    B, D = 100, 390
    N = 256 if quick else 2500
    scan = 10 if quick else 100
    reps = 2 if quick else 5
    out = {"device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "B": B, "D": D, "N": N,
           "heads": H, "gflop_per_step": _flop_per_step(B, D, N) / 1e9,
           "note": "medians; the 2-core machine was shared with other jobs while measured -- compare ratios "
                   "within this file only"}
    out["roofline_gflop_per_s_before"] = roofline(1024 if quick else 2048, 3 if quick else 5)
    E = 20_000
    X_ExD = jax.random.normal(jax.random.PRNGKey(2), (E, D))
    R_ExH = jax.random.normal(jax.random.PRNGKey(3), (E, H))
    rows = [library_variant(B, D, N, scan, reps), library_variant(B, D, N, scan, reps, "paper", "float32")]
    if not quick:
        rows += [library_variant(B, D, N, scan, reps, "fast"), library_variant(B, D, N, scan, reps, "fast", "float32")]
        out["model_shape_matmuls"] = model_shape_matmuls(B, D, N, 20)
    specs = [("vmap_HDN", {}), ("layout_HND", {"layout": "HND"})]
    if not quick:
        specs += [("bf16_momentum", {"acc_dtype": jnp.bfloat16}), ("shared_batch", {"shared": True}),
                  ("layout_DHN", {"layout": "DHN"}), ("shared_batch_DHN", {"shared": True, "layout": "DHN"}),
                  ("bf16_matmul", {"dtype": jnp.bfloat16}), ("adam", {"opt": "adam"})]
    for name, kw in specs:
        rows.append(time_variant(name, B, D, N, scan, reps, X_ExD, R_ExH, **kw))
    for donate in (True, False):
        rows.append(time_variant("scan_1", B, D, N, 1, 10 if quick else 30, X_ExD, R_ExH, donate=donate))
    if not quick:
        rows.append(time_variant("vmap_HDN", B, D, N, 10, 10, X_ExD, R_ExH))
    out["roofline_gflop_per_s_after"] = roofline(1024 if quick else 2048, 3 if quick else 5)
    roof = max(out["roofline_gflop_per_s_before"], out["roofline_gflop_per_s_after"])
    for r in rows:
        r["pct_of_roofline"] = 100.0 * r["gflop_per_s"] / roof
    out["variants"] = rows
    lib = rows[0]
    from helijax import training

    paper, fast = training.Recipe.paper(), training.Recipe.fast()
    out["paper_schedule_wall_min_extrapolated"] = paper.steps / lib["steps_per_s"] / 60
    fast_row = next((r for r in rows if r["variant"] == "library_fast"), lib)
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
