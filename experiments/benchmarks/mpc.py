"""Benchmark: the MPC controller's time per control step, per model, for one vehicle (the real-time question).

The controller replans every ``1 / replan_hz`` s with a warm-started solve of
``iterations`` Adam steps over the horizon (``Mpc.act``), flying the plan's next
controls in between. Timed (medians, compile excluded): one solve and its parts,
one forward rollout of the horizon and one gradient of the plan cost. The ms per
control step is a solve's time spread over the control intervals it serves
(``solve × replan_hz / rate``); real time at the models' 50 Hz is < 20 ms per
control step, i.e. a solve that ends before the next replan. ``solve_50hz`` is the
same solve replanning at 50 Hz, every control step, with the Adam steps per
second kept (:meth:`~helijax.configs.MpcSolver.at_rate`: 2 per solve): real
time there is a solve under 20 ms. A solve is about
``iterations`` gradients, so the gradient (a forward and a reverse pass
through every predicted sample) is what dominates; for relu-net that is
streaming its six heads' first-layer W (6 × 390 × 2500) twice per sample.

Timing depends on a model's shape, not its weights, except for the compressed
relu-net, whose shape (units kept, rank) is chosen from trained weights on
data: the closed-form models are fitted on the simulator's cached ``paper``
preset (``tiny`` with ``--quick``), relu-deep and the MLP initialised at their
default sizes, and relu-net is the fitted run of :mod:`.relu_compress` (the
same model uncompressed and compressed). relu-net uncompressed is timed in fp32
(the faster of its two copies for one vehicle: at batch 1 the step is a
matrix-vector product bound by streaming W, and XLA's CPU bf16 matvec does not
reach fp32's speed) and with the bf16 copy the report's 30 flights use.

Every row is timed in one process, side by side, in ``ROUNDS`` interleaved
rounds (each round times every row once, ``repeats`` calls each), so a change
of load during the run hits all rows alike; the medians over all calls are
reported, with the load average before and after.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import time

import jax
import jax.numpy as jnp

from experiments.benchmarks import relu_compress
from helijax import configs, mpc, training
from helijax.data import pipeline
from helijax.models import CLOSED_FORM, deep, get, mlp
from helijax.mpc import closed_loop, controller, plant, tasks
from helijax.sim import cache


def _prepared(quick: bool):
    parts, _ = cache.load_or_simulate("tiny" if quick else "paper", 0, progress=False)
    p = configs.PROTOCOL
    return pipeline.prepare(parts, p.rate_hz, p.horizon_s, 0, p.split)


def _fitted(prepared, quick: bool, relu_run) -> tuple[dict, dict]:
    """``({name: (spec, params)}, {name: Model})``: every registry model (the networks at their default sizes),
    and relu-net fitted, uncompressed and compressed (:mod:`.relu_compress`)."""
    out = {name: (get(name), training.fit(name, prepared)[0]) for name in CLOSED_FORM}
    base = out["quadratic-lag"][1]
    cfg = configs.tiny_deep() if quick else configs.DeepConfig()
    out["relu-deep"] = (get("relu-deep"), deep.init_params(prepared, cfg, jax.random.PRNGKey(0), _f32(base)))
    mcfg = configs.tiny_mlp() if quick else configs.MLPConfig()
    out["mlp"] = (get("mlp"), mlp.init_params(prepared, mcfg, jax.random.PRNGKey(0)))
    relu_net, compressed, *_ = relu_compress.relu_pair(quick, relu_run)
    return out, {"relu-net (fp32)": relu_net, "relu-net (bf16 copy)": controller.controller_model(relu_net, "bfloat16"),
                 "relu-net compressed": controller.controller_model(compressed)}


def _f32(base):
    return dataclasses.replace(base, coef=jnp.asarray(base.coef, jnp.float32))


def _times_ms(fn, *args, repeats: int) -> list[float]:
    """Wall times of ``repeats`` calls [ms] (the caller has compiled ``fn`` already)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(1e3 * (time.perf_counter() - t0))
    return times


def _hover(dt: float, horizon: int):
    """One vehicle hovering at trim: its plant, observed state, reference and trim sticks."""
    vp = plant.vehicle_params()
    pl, u_trim, roll = plant.hover_trim(vp)
    tr, _ = tasks.task_tracks([configs.MpcTask("hover", "hold")], [jax.random.PRNGKey(0)], 1, horizon + 1, 1.0 / dt,
                              0.0, vp)
    ref = jax.tree.map(lambda a: a[0, 1:], tr)
    return pl, plant.observe(pl), ref, u_trim


ROUNDS = 3  # interleaved rounds over all rows (see the module docstring)
PARTS = ("solve", "solve_50hz", "forward_rollout", "gradient")
FAST_REPLAN_HZ = 50.0  # a solve every control step, its Adam steps scaled to the same number per second


def _timers(policy, pl, s, ref, u_trim, horizon: int) -> dict:
    """``{part: (jitted fn, args)}`` for one policy: a control step, a forward rollout, a plan-cost gradient."""
    pstate = policy.init(pl, s, u_trim, horizon)
    act = jax.jit(lambda p, st, ss, r: p.act(st, ss, r, False)[0])
    fast = policy.replace(solver=policy.solver.at_rate(FAST_REPLAN_HZ))
    dyn, ctx = policy.dyn, pstate[0]
    plan = pstate[1]
    fwd = jax.jit(lambda d, c, ss, u: d.rollout(c, ss, u))
    problem = controller.Problem(ctx=ctx, s=s, u_last=u_trim, ref=ref)
    grad = jax.jit(lambda d, pb, u: jax.grad(lambda uu: controller.plan_cost(
        d, pb.ctx, pb.s, uu, pb.u_last, u_trim, pb.ref, policy.dt, policy.cost))(u))
    return {"solve": (act, (policy, pstate, s, ref)), "solve_50hz": (act, (fast, pstate, s, ref)),
            "forward_rollout": (fwd, (dyn, ctx, s, plan)),
            "gradient": (grad, (dyn, problem, plan))}


def run(quick: bool, relu_run: str | None = None) -> dict:
    config = configs.MpcConfig()
    prepared = _prepared(quick)
    dt = 1.0 / prepared.rate_hz
    horizon = int(round(config.solver.horizon_s * prepared.rate_hz))
    pl, s, ref, u_trim = _hover(dt, horizon)
    fitted, relu_rows = _fitted(prepared, quick, relu_run)
    rows = mpc.models_from_fitted(fitted, prepared.rate_hz, prepared.num_lags, prepared.control_names)
    rows.update(relu_rows)
    result = {"horizon_steps": horizon, "iterations_per_solve": config.solver.iterations,
              "replan_hz": config.solver.replan_hz, "replan_hz_fast": FAST_REPLAN_HZ,
              "iterations_per_solve_fast": config.solver.at_rate(FAST_REPLAN_HZ).iterations,
              "real_time_budget_ms": 1e3 * dt, "relu_net": relu_compress.relu_pair(quick, relu_run)[4],
              "rounds": ROUNDS, "load_average_1min": os.getloadavg()[0]}
    policies = {name: closed_loop.Mpc(dyn=controller.LearnedDynamics(m), u_trim=u_trim, dt=dt, cost=config.cost,
                                      solver=config.solver) for name, m in rows.items()}
    policies[mpc.IDEAL] = closed_loop.Mpc(dyn=plant.simulator_dynamics(dt, config.ideal_substeps), u_trim=u_trim,
                                          dt=dt, cost=config.cost, solver=config.solver)
    timers = {name: _timers(pol, pl, s, ref, u_trim, horizon) for name, pol in policies.items()}
    for parts in timers.values():  # compile (and warm) everything before any timing
        for fn, args in parts.values():
            jax.block_until_ready(fn(*args))
    repeats = 2 if quick else 5
    times = {name: {part: [] for part in PARTS} for name in timers}
    for _ in range(ROUNDS):
        for name, parts in timers.items():
            for part, (fn, args) in parts.items():
                times[name][part] += _times_ms(fn, *args, repeats=repeats)
    per_step = config.solver.replan_hz * dt  # solves per control interval: a solve's cost spread over the steps
    # it serves (real time: a solve must end before the next replan, i.e. control_step_ms < the control interval)
    for name, parts in times.items():
        result[name] = {f"{part}_ms": round(statistics.median(t), 2) for part, t in parts.items()}
        result[name]["control_step_ms"] = round(per_step * statistics.median(parts["solve"]), 2)
        result[name]["control_step_ms_range"] = [round(per_step * min(parts["solve"]), 2),
                                                 round(per_step * max(parts["solve"]), 2)]
    ref_ms = result["relu-net (fp32)"]["control_step_ms"]
    result["speedup_vs_relu_net_fp32"] = {name: round(ref_ms / result[name]["control_step_ms"], 2) for name in times}
    result["real_time"] = {name: result[name]["control_step_ms"] < result["real_time_budget_ms"] for name in times}
    # at 50 Hz a solve serves one control step: real time is a solve inside one control interval
    result["real_time_50hz"] = {name: result[name]["solve_50hz_ms"] < result["real_time_budget_ms"] for name in times}
    result["load_average_1min_after"] = os.getloadavg()[0]
    return result
