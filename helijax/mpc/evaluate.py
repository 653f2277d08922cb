"""The MPC table: every controller (model) flies every task over the same seeds; scores, intervals, table, figure.

Rows: the open-loop baselines (zero stick, hover-trim sticks), MPC with each
learned model, and the ideal controller (MPC with the simulator as its model,
oracle hidden states and gust). Every row flies the *same* flights — seed s of
task k draws the same maneuver, start, gusts, vibration and sensor errors for every
row (common random numbers), so rows differ only in the controller, and two rows
are compared seed by seed (paired differences).

Every controller sees the onboard EKF's estimate of the state, not the truth
(:func:`helijax.mpc.plant.observe`). The ideal row sees the same estimate and,
besides it, the true hidden states and gust: its edge over a model is then the
model alone (dynamics and hidden states), not a better sensor.

Scores per flight, on the *true* state and over the whole task (a flight that left
the envelope counts with its frozen state for the rest, so it scores badly instead
of dropping out), then per (row, task) the mean over seeds and its two-sided
Student-t interval (``MpcConfig.confidence``):

  cost           mean_t of the controller's state terms (MpcCost scales: 1 m, 2 m/s, 15°, 2 rad/s)
  position RMS   sqrt(mean_t |r − r*|²)                       m
  attitude RMS   sqrt(mean_t θ²), θ the angle to q*            deg
  left           flights that left the envelope
  effort RMS     sqrt(mean_t |u − u_trim|²)                    stick units (flights inside)
  solve          ms per solve of one vehicle (batch 1), median, compile excluded
  u̇ outside      share of control steps with a stick rate outside the model's training range
                 (rows whose data is known; :mod:`helijax.mpc.diagnosis`)

Axis legend: E flights (tasks × seeds), N control steps, C controls.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats
from tqdm.auto import tqdm

from helijax import outputs, text
from helijax.configs import MpcConfig
from helijax.errors import HelijaxError
from helijax.fitted import Model
from helijax.mpc import closed_loop, controller, diagnosis, guards, plant, tasks

IDEAL = "simulator (ideal)"
NUM_STICKS = 4  # the simulator's aileron, elevator, rudder, collective
BASELINE_LA = "linear-accel"  # the floor of the gap-closed figure


@dataclasses.dataclass(frozen=True)
class Batch:
    """The flights every row flies: references, starts and noise of each (task, seed)."""

    task_E: np.ndarray  # [E] task index of each flight
    track: tasks.Track  # [E, N + T + 1, ...]
    plant0: plant.Plant  # [E] start of each flight
    noise: dict  # leaves [E, N, I, ...]: gust, wake and sensor draws
    gust_scale: jnp.ndarray  # [E] × the simulator's gust σ
    setup: closed_loop.Setup
    u_trim: jnp.ndarray  # [C] hover-trim sticks
    vp: object  # VehicleParams of the plant


def _steps(seconds: float, rate_hz: float) -> int:
    return int(round(seconds * rate_hz))


def replan_steps(config: MpcConfig, rate_hz: float) -> int:
    """Control steps per solve: the model rate over the replanning rate (which must divide it)."""
    ratio = rate_hz / config.solver.replan_hz
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
        raise HelijaxError(f"MPC replanning rate {config.solver.replan_hz} Hz must divide the model rate {rate_hz} Hz")
    return int(round(ratio))


def make_batch(config: MpcConfig, rate_hz: float, seed: int, task_names=None) -> tuple[Batch, list[str]]:
    """The flights of ``config``'s tasks (or ``task_names``), ``config.seeds`` each, drawn from ``seed``."""
    chosen = [config.task(n) for n in task_names] if task_names else list(config.tasks)
    lengths = {t.seconds for t in chosen}
    if len(lengths) != 1:
        raise HelijaxError(f"MPC tasks flown together need one length; got {sorted(lengths)} s")
    replan = replan_steps(config, rate_hz)
    steps = replan * max(1, int(round(_steps(chosen[0].seconds, rate_hz) / replan)))
    horizon = _steps(config.solver.horizon_s, rate_hz)
    vp = plant.vehicle_params()
    _, u_trim, _ = plant.hover_trim(vp)
    tm = plant.timing(rate_hz)
    root = jax.random.PRNGKey(seed)
    # fold in the task's position in the config, so a task's flights do not depend on which others are flown
    keys = [jax.random.split(jax.random.fold_in(root, config.tasks.index(t)), 3) for t in chosen]
    track, y0 = tasks.task_tracks(chosen, [k[0] for k in keys], config.seeds, steps + horizon + 1, rate_hz,
                                  config.warmup_s, vp)
    k_plant = jnp.concatenate([jax.random.split(k[1], config.seeds) for k in keys])
    k_noise = jnp.concatenate([jax.random.split(k[2], config.seeds) for k in keys])
    gust = jnp.asarray(np.repeat([t.gust_scale for t in chosen], config.seeds), jnp.float32)
    plant0 = jax.vmap(lambda y, kk, g: plant.start(y, kk, vp, g))(y0, k_plant, gust)
    noise = jax.vmap(lambda kk: plant.draw_noise(kk, steps, tm.intervals))(k_noise)
    task_E = np.repeat(np.arange(len(chosen)), config.seeds)
    setup = closed_loop.Setup(steps=steps, horizon=horizon, replan=replan, timing=tm, envelope=config.envelope,
                              estimate=config.observe == "estimate")
    return Batch(task_E=task_E, track=track, plant0=plant0, noise=noise, gust_scale=gust, setup=setup, u_trim=u_trim,
                 vp=vp), [t.name for t in chosen]


def policies(models: dict, config: MpcConfig, batch: Batch, ideal: bool | None = None, ranges=None) -> dict:
    """Row name -> policy: the baselines, MPC with each model, and (if asked) the ideal controller.

    ``ranges`` maps a model's row to its training data's :class:`~helijax.mpc.guards.DataRange`, which
    ``config.guard`` needs (the plain controller does not)."""
    dt = batch.setup.timing.control_dt
    out = {}
    for name in config.baselines:
        out[name] = closed_loop.FixedSticks(u=jnp.zeros(NUM_STICKS) if name == "zero-stick" else batch.u_trim)
    for name, model in models.items():
        copy, bounds = guards.guarded(controller.controller_model(model, config.relu_matmul_dtype),
                                      (ranges or {}).get(name), config.guard)
        out[name] = closed_loop.Mpc(dyn=controller.LearnedDynamics(copy), u_trim=batch.u_trim, dt=dt,
                                    cost=config.cost, solver=config.solver, bounds=bounds)
    if config.ideal if ideal is None else ideal:
        ideal_dyn = plant.simulator_dynamics(dt, config.ideal_substeps)
        out[IDEAL] = closed_loop.Mpc(dyn=ideal_dyn, u_trim=batch.u_trim, dt=dt, cost=config.cost, solver=config.solver)
    return out


def fly(policy, batch: Batch) -> closed_loop.Flights:
    """Every flight of ``batch`` with one policy, as NumPy (timed, compile included)."""
    t0 = time.perf_counter()
    s, u, alive, j = closed_loop.fly_batch(policy, batch.plant0, batch.track, batch.noise, batch.gust_scale,
                                           batch.u_trim, batch.vp, batch.setup)
    s = np.asarray(jax.block_until_ready(s))
    return closed_loop.Flights(states=s, sticks=np.asarray(u), alive=np.asarray(alive), plan_cost=np.asarray(j),
                               track=jax.tree.map(np.asarray, batch.track), dt=batch.setup.timing.control_dt,
                               wall_s=time.perf_counter() - t0)


def solve_ms(policy, batch: Batch, repeats: int) -> float | None:
    """Median wall time [ms] of one solve for one vehicle (the first flight's start), compile excluded."""
    if not isinstance(policy, closed_loop.Mpc):
        return None
    pl0 = jax.tree.map(lambda a: a[0], batch.plant0)
    tr = jax.tree.map(lambda a: a[0, 1:1 + batch.setup.horizon], batch.track)
    s0 = plant.observe(pl0)
    pstate = policy.init(pl0, s0, batch.u_trim, batch.setup.horizon)
    act = jax.jit(lambda ps, s: policy.act(ps, s, tr, False)[0])
    jax.block_until_ready(act(pstate, s0))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(act(pstate, s0))
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def flight_scores(flights: closed_loop.Flights, cost) -> dict:
    """Per-flight scores ``[E]`` on the true state over the whole task (frozen after leaving the envelope)."""
    n = flights.states.shape[1]
    ref = jax.tree.map(lambda a: jnp.asarray(a[:, :n]), flights.track)
    stage = jax.vmap(lambda s, r: controller.state_cost(s, r, cost))(jnp.asarray(flights.states), ref)
    pos, att = flights.errors()
    return {"cost": np.asarray(jnp.mean(stage, axis=1)), "position_rms_m": np.sqrt(np.mean(pos**2, axis=1)),
            "attitude_rms_deg": np.sqrt(np.mean(att**2, axis=1)), "left": ~np.all(flights.alive, axis=1)}


def interval(x: np.ndarray, confidence: float) -> list[float]:
    """``[mean, low, high]``: the mean over seeds and its two-sided Student-t interval."""
    x = np.asarray(x, np.float64)
    m = float(np.mean(x))
    if x.size < 2:
        return [m, m, m]
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2.0, x.size - 1) * np.std(x, ddof=1) / np.sqrt(x.size))
    return [m, m - half, m + half]


def task_scores(flights: closed_loop.Flights, sel: np.ndarray, u_trim_C: np.ndarray, per: dict,
                confidence: float) -> dict:
    """The scores (module docstring) of the flights ``sel`` of one task."""
    alive = flights.alive[sel]
    kept = np.all(alive, axis=1)
    u = flights.sticks[sel][kept]
    steps_inside = diagnosis.inside_steps(alive)
    out = {"flights": int(sel.sum()), "left_envelope": int((~kept).sum()),
           "effort_rms": _rms(np.linalg.norm(u - u_trim_C, axis=-1)),
           "stick_rate_rms_per_s": _rms(np.linalg.norm(diagnosis.stick_rates(u, u_trim_C, flights.dt), axis=-1)),
           "time_inside_s": float(np.mean(steps_inside) * flights.dt)}
    for k in ("cost", "position_rms_m", "attitude_rms_deg"):
        out[k] = interval(per[k][sel], confidence)
        out[f"{k}_per_flight"] = [float(v) for v in per[k][sel]]
    out["left_per_flight"] = [bool(v) for v in per["left"][sel]]
    return out


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def check_models(models: dict) -> float:
    """All models must share one rate (the control rate) and fly the simulator's four sticks; returns the rate."""
    if not models:
        raise HelijaxError("MPC needs at least one fitted model")
    rates = {m.rate_hz for m in models.values()}
    if len(rates) != 1:
        raise HelijaxError(f"models flown together need one sample rate; got {sorted(rates)} Hz")
    for name, m in models.items():
        if m.num_controls != NUM_STICKS:
            raise HelijaxError(f"{name} takes {m.num_controls} controls; the simulator flies {NUM_STICKS} sticks")
    return rates.pop()


def evaluate_models(models: dict[str, Model], config: MpcConfig, *, seed: int = 0, task_names=None,
                    ideal: bool | None = None, progress: bool = False, ranges=None) -> tuple[dict, dict]:
    """Fly every row on every task: ``(block, flights)`` (``ranges``: see :func:`policies`).

    ``block`` is JSON-able (``mpc.json``'s ``results``): per row, per task, the
    scores of :func:`task_scores`, each row's wall time, ms per solve and all-task
    cost, and the ranking summary of :func:`ranking`. ``flights`` maps row ->
    :class:`~helijax.mpc.closed_loop.Flights` (for the figure).
    """
    config = config.validate()
    rate = check_models(models)
    t0 = time.perf_counter()
    batch, names = make_batch(config, rate, seed, task_names)
    setup_s = time.perf_counter() - t0
    rows = policies(models, config, batch, ideal, ranges)
    block = {"tasks": names, "rate_hz": rate, "replan_hz": config.solver.replan_hz, "seed": seed,
             "seeds": config.seeds, "confidence": config.confidence, "seconds": batch.setup.steps / rate,
             "u_trim": np.asarray(batch.u_trim).tolist(), "setup_s": setup_s, "rows": {}}
    flights = {}
    u_trim = np.asarray(batch.u_trim)
    for name, policy in tqdm(rows.items(), desc="mpc", unit="row", disable=not progress):
        fl = fly(policy, batch)
        flights[name] = fl
        per = flight_scores(fl, config.cost)
        block["rows"][name] = {
            "kind": "baseline" if isinstance(policy, closed_loop.FixedSticks) else (
                "ideal" if name == IDEAL else "model"),
            "model": models[name].name if name in models else None,
            "wall_s": fl.wall_s,
            "solve_ms": solve_ms(policy, batch, config.timing_repeats),
            "tasks": {t: task_scores(fl, batch.task_E == k, u_trim, per, config.confidence)
                      for k, t in enumerate(names)},
        }
        if name in (ranges or {}):  # where the controller took the model, against the model's data
            block["rows"][name]["outside_data"] = diagnosis.outside_data(fl, u_trim, ranges[name])
    return outputs.jsonable(summarize(block)), flights


def _per_seed_log_cost(row: dict, names) -> np.ndarray:
    """A row's log closed-loop cost per seed, averaged over the tasks: ``[seeds]``."""
    return np.mean([np.log(row["tasks"][t]["cost_per_flight"]) for t in names], axis=0)


def summarize(block: dict) -> dict:
    """Add each row's all-task cost and the :func:`ranking` to ``block`` (from its per-flight costs)."""
    names, conf = block["tasks"], block["confidence"]
    for row in block["rows"].values():
        row["all"] = [float(np.exp(v)) for v in interval(_per_seed_log_cost(row, names), conf)]
    block["ranking"] = ranking(block)
    return block


def ranking(block: dict) -> dict:
    """Models ranked by closed-loop cost (all tasks), each neighbour pair's paired interval, and the gap closed.

    The all-task cost of a seed is the geometric mean of its tasks' costs (the
    tasks' costs span decades; a lost flight must not drown every other task).
    Rows fly the same flights, so two rows are compared on their per-seed log-cost
    differences (paired Student-t interval), reported as a cost ratio: a pair is
    *separated* when the ratio's interval excludes 1. Gap closed = (log J_LA −
    log J_best) / (log J_LA − log J_ideal), J the all-task cost, best the best
    learned model (the share of the way from Linear Accel to the ideal, in decades).
    """
    names, conf = block["tasks"], block["confidence"]
    rows = block["rows"]
    models = sorted((r for r in rows if rows[r]["kind"] == "model"), key=lambda r: rows[r]["all"][0])
    pairs = []
    for a, b in zip(models[:-1], models[1:], strict=True):
        ci = interval(_per_seed_log_cost(rows[b], names) - _per_seed_log_cost(rows[a], names), conf)
        pairs.append({"better": a, "worse": b, "ratio": [float(np.exp(v)) for v in ci], "separated": bool(ci[1] > 0)})
    out = {"order": models, "pairs": pairs}
    if IDEAL in rows and models:
        out["ideal_is_ceiling"] = all(rows[IDEAL]["all"][0] <= rows[m]["all"][0] for m in models)
    # rows are named by run; the floor is the row that flies Linear Accel (an old block has no "model": its name)
    la_row = next((r for r in models if rows[r].get("model", r) == BASELINE_LA), None)
    if IDEAL in rows and la_row is not None:
        best = next((m for m in models if m != la_row), None)
        la, ideal = np.log(rows[la_row]["all"][0]), np.log(rows[IDEAL]["all"][0])
        if best is not None and la > ideal:
            out["best"] = best
            out["gap_closed"] = float((la - np.log(rows[best]["all"][0])) / (la - ideal))
    return out


def _ci(v, digits: int = 2) -> str:
    if v is None:
        return text.DASH
    m, lo, hi = v
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def mpc_table(block: dict) -> list[str]:
    """The MPC table as Markdown lines: one row per controller; per task cost, position and attitude with intervals."""
    names = block["tasks"]
    outside = any("outside_data" in r for r in block["rows"].values())
    head = ("| controller | " + " | ".join(f"{t}: cost | {t}: pos RMS [m] | {t}: att RMS [deg] | {t}: left"
                                          for t in names) + " | all tasks: cost | solve [ms] | wall [s] |"
            + (" u̇ outside its data |" if outside else ""))
    out = [head, "|---" * (4 + 4 * len(names) + outside) + "|"]
    for row, r in block["rows"].items():
        cells = []
        for t in names:
            s = r["tasks"][t]
            cells += [_ci(s["cost"]), _ci(s["position_rms_m"]), _ci(s["attitude_rms_deg"], 1),
                      f"{s['left_envelope']} / {s['flights']}"]
        ms = text.num(r.get("solve_ms"), 1)
        share = (r.get("outside_data") or {}).get("rate_outside_share")
        extra = f" {text.num(None if share is None else float(np.mean(share)), 0, ' %', 100)} |" if outside else ""
        out.append(f"| {row} | " + " | ".join(cells) + f" | {_ci(r['all'])} | {ms} | {r['wall_s']:.0f} |" + extra)
    return out


def ranking_lines(block: dict) -> list[str]:
    """The ranking summary as Markdown bullets (for the report and ``mpc.md``)."""
    rk = block.get("ranking") or {}
    if not rk.get("order"):
        return []
    out = [f"- Models by closed-loop cost (geometric mean over the tasks, {block['seeds']} seeds; paired "
           f"{block['confidence']:.0%} intervals of each neighbour's cost ratio): " + " < ".join(rk["order"])]
    for p in rk["pairs"]:
        d = p["ratio"]
        out.append(f"  - {p['worse']} / {p['better']}: {d[0]:.2f}× [{d[1]:.2f}, {d[2]:.2f}]"
                   f" ({'separated' if p['separated'] else 'not separated'})")
    if "ideal_is_ceiling" in rk:
        out.append(f"- Ideal controller at or below every model's cost: {'yes' if rk['ideal_is_ceiling'] else 'NO'}")
    if "gap_closed" in rk:
        out.append(f"- Gap closed by {rk['best']} from Linear Accel to the ideal (log cost): {rk['gap_closed']:.0%}")
    return out


def models_from_fitted(fitted: dict, rate_hz: float, num_lags: int, control_names) -> dict[str, Model]:
    """``{name: (spec, params)}`` (a study's fitted models) as :class:`~helijax.fitted.Model` objects."""
    return {name: Model(params=params, name=spec.name, rate_hz=float(rate_hz), window_len=num_lags + 1,
                        controls=tuple(control_names), predict_window=spec.predict_window)
            for name, (spec, params) in fitted.items()}


# ----------------------------------------------------------------------------- figure and files


def _projection(r_Nx3: np.ndarray):
    """A 2-D view of a reference path: side view (along-track, altitude) if it climbs > 1 m, else top view."""
    if np.ptp(r_Nx3[:, 2]) > 1.0:
        horiz = r_Nx3[:, :2] - r_Nx3[:1, :2]
        _, _, vt = np.linalg.svd(horiz - horiz.mean(0), full_matrices=False)
        along = vt[0]
        return (lambda r: np.stack([(r[..., :2] - r_Nx3[0, :2]) @ along, -r[..., 2]], -1)), \
            ("along track (m)", "altitude (m)")
    return (lambda r: np.stack([r[..., 1], r[..., 0]], -1) - r_Nx3[0, [1, 0]]), ("east (m)", "north (m)")


def figure_data(block: dict, flights: dict, flight: int = 0) -> dict:
    """Per task, flight ``flight``'s reference and each row's path (2-D view) and position error against time.

    Every row is cut where it left the envelope. Feeds :func:`helijax.plots.mpc_trajectories`.
    """
    first = next(iter(flights.values()))
    n = first.states.shape[1]
    task_E = np.repeat(np.arange(len(block["tasks"])), block["seeds"])
    panels = {}
    for k, name in enumerate(block["tasks"]):
        e = int(np.flatnonzero(task_E == k)[flight])
        ref = first.track.r[e, :n]
        view, labels = _projection(ref)
        paths, errors = {}, {}
        for row, fl in flights.items():
            last = int(np.cumprod(fl.alive[e]).sum())  # samples flown inside the envelope
            pos, _ = fl.errors()
            paths[row] = view(fl.states[e, :last, :3])
            errors[row] = pos[e, :last]
        panels[name] = {"labels": labels, "reference": view(ref), "paths": paths, "errors": errors,
                        "dt": first.dt}
    return panels


def payload(block: dict, config: MpcConfig, **extra) -> dict:
    """``mpc.json``: the results block, the config that made it and anything the caller adds."""
    return outputs.jsonable({"config": dataclasses.asdict(config), "results": block, **extra})
