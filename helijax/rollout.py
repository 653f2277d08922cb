"""Multi-step (simulation) evaluation: roll Eq. 1 forward with a model's f in the loop.

The paper scores one-step acceleration error (Eq. 2); a dynamics model is used
by simulating it, so here every model is also scored on its own rollouts
(issue 8). For each start ``(p, t0)`` of a split:

* the state ``s_{t0}`` and the window of per-sample features ``[t0 − K, t0]``
  are the logged ones (the H warm-up, so every model starts from the same
  history);
* at each step the model maps its window ``[K + 1, 15]`` to ``f`` (the
  ``predict_window`` contract), Eq. 1 is integrated over one sample with f held
  (:func:`helijax.dynamics.step_constant_f`, RK4), and the window is shifted by
  one sample: the new row's ``x = [v ω 1]`` comes from the *predicted* state,
  its ``y = [u u̇]`` from the *logged* controls (u̇ is a backward difference of
  logged u, so it is exactly the logged feature);
* a rollout whose state leaves :class:`Envelope` (or turns non-finite) is
  stopped there: its state is frozen, it is counted as diverged, and it drops
  out of the RMS at every later horizon. No NaN reaches a table.

Starts: t0 = K in every part, then every ``start_stride_s`` while a whole
``horizon_s`` still fits (default 2 s apart, so 10 s parts at 50 Hz give 4
non-overlapping rollouts each). All rollouts run as one jitted ``vmap`` over
starts of a ``lax.scan`` over time.

Errors at horizon h are the state errors exactly h seconds after t0: norm of
the body velocity error [m/s], norm of the body rate error [rad/s], angle of
the error rotation between predicted and logged attitude [deg], norm of the
world position error [m]. RMS is over surviving rollouts.

Axis legend: R rollouts (part, start) pairs, N steps, K lags, S = 13 state entries.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from helijax import dynamics, features, rotations
from helijax.errors import HelijaxError

# s; Abbeel et al. 2005; Mohajerin & Waslander 2019 (1.9 s); temporal-convolution quadrotor work (0.9 s)
REPORT_HORIZONS_S = (0.5, 1.0, 2.0)
ERROR_NAMES = ("v", "w", "attitude", "position")
ERROR_UNITS = {"v": "m/s", "w": "rad/s", "attitude": "deg", "position": "m"}


@dataclasses.dataclass(frozen=True)
class Envelope:
    """States a rollout may reach before it is stopped and counted as diverged.

    Generous for an aerobatic model helicopter: the Stanford logs stay well
    inside 40 m/s and 10 rad/s, so a rollout outside has blown up, not flown.
    """

    max_speed: float = 60.0  # m/s, |v| (body frame)
    max_rate: float = 20.0  # rad/s, |ω| (body frame)


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """What to simulate and where to score it."""

    horizon_s: float = 2.0  # s, length of each rollout (the longest reported horizon)
    start_stride_s: float | None = 2.0  # s between start points in a part; None: only t0 = K
    report_horizons_s: tuple[float, ...] = REPORT_HORIZONS_S  # s, horizons in the tables
    curve_every_s: float = 0.1  # s, resolution of the error-against-horizon curve
    envelope: Envelope = Envelope()


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Simulated and logged states of R rollouts, aligned step by step."""

    pred: np.ndarray  # [R, N + 1, 13] simulated states (frozen after divergence)
    true: np.ndarray  # [R, N + 1, 13] logged states
    alive: np.ndarray  # [R, N + 1] bool, still inside the envelope at that step
    starts: np.ndarray  # [R, 2] int (part, t0)
    maneuver: np.ndarray  # [R] int, maneuver id of the rollout's part
    dt: float  # s, sample interval
    wall_s: float  # s, wall time of the jitted simulation (compile included)


def start_index(length_P, num_lags: int, num_steps: int, stride: int | None) -> np.ndarray:
    """Start points ``[R, 2]`` (part, t0): t0 = K, K + stride, … while t0 + N < length."""
    rows = []
    for p, n in enumerate(np.asarray(length_P)):
        last = int(n) - 1 - num_steps
        if last < num_lags:
            continue
        t0s = [num_lags] if stride is None else range(num_lags, last + 1, stride)
        rows.extend((p, t) for t in t0s)
    return np.asarray(rows, np.int32).reshape(-1, 2)


def _logged_states(parts, starts_R2, num_steps: int) -> np.ndarray:
    """Logged ``[r q v ω]`` from each start over ``N + 1`` samples: ``[R, N + 1, 13]``."""
    s_PT = np.concatenate([parts.r, parts.q, parts.v, parts.w], axis=-1)
    t_RN = starts_R2[:, 1:2] + np.arange(num_steps + 1)[None]
    return s_PT[starts_R2[:, :1], t_RN].astype(np.float32)


def rollout_inputs(split, starts_R2, num_steps: int):
    """Logged initial state, initial window and future control features of each rollout.

    Returns ``(s0 [R, 13], win0 [R, K + 1, 15], y_next [R, N, 8], true [R, N + 1, 13])``;
    ``y_next[:, n]`` is the control row of sample ``t0 + n + 1``.
    """
    K = split.num_lags
    true = _logged_states(split.parts, starts_R2, num_steps)
    xy = np.asarray(split.xy)
    win0 = np.asarray(features.window(xy, starts_R2, K))
    t_RN = starts_R2[:, 1:2] + 1 + np.arange(num_steps)[None]
    y_next = xy[starts_R2[:, :1], t_RN, features.X_SIZE:]
    return jnp.asarray(true[:, 0]), jnp.asarray(win0), jnp.asarray(y_next), true


def inside(s, envelope: Envelope):
    """True where the state ``s[..., 13]`` is finite and inside ``envelope``."""
    _, _, v, w = dynamics.split_state(s)
    finite = jnp.all(jnp.isfinite(s), axis=-1)
    speed_ok = jnp.linalg.norm(v, axis=-1) <= envelope.max_speed
    rate_ok = jnp.linalg.norm(w, axis=-1) <= envelope.max_rate
    return finite & speed_ok & rate_ok


def shift_window(win, s, y):
    """Drop the oldest row of ``win [K + 1, 15]`` and append ``[x(s), y]`` (x from the state)."""
    _, _, v, w = dynamics.split_state(s)
    row = jnp.concatenate([features.state_features(v, w), y], axis=-1)
    return jnp.concatenate([win[1:], row[None]], axis=0)


def _one_rollout(predict_window_fn, params, s0, win0, y_next_N8, dt, envelope):
    """Eq. 1 with the model in the loop for one start; returns states ``[N, 13]`` and alive ``[N]``."""

    def body(carry, y):
        s, win, alive = carry
        f = predict_window_fn(params, win[None])[0]
        s_new = dynamics.step_constant_f(s, f, dt)
        ok = alive & inside(s_new, envelope)
        # Frozen, not NaN: a diverged rollout keeps its last good state and window.
        s = jnp.where(ok, s_new, s)
        win = jnp.where(ok, shift_window(win, s_new, y), win)
        return (s, win, ok), (s, ok)

    _, (s_N, alive_N) = jax.lax.scan(body, (s0, win0, jnp.asarray(True)), y_next_N8)
    return s_N, alive_N


@functools.partial(jax.jit, static_argnames=("predict_window_fn", "envelope"))
def simulate(predict_window_fn, params, s0_R, win0_R, y_next_RN8, dt, envelope: Envelope = Envelope()):
    """All rollouts at once: ``vmap`` over R of a ``lax.scan`` over N steps (Eq. 1, f held per sample).

    Args:
      predict_window_fn: ``(params, win [E, K + 1, 15]) -> f [E, 6]``, pure.
      s0_R: logged start states ``[R, 13]``; win0_R: logged windows ``[R, K + 1, 15]``.
      y_next_RN8: logged control features of the samples after each start ``[R, N, 8]``.
      dt: sample interval [s] (traced: one compile serves every rate).
      envelope: where rollouts stop (see :class:`Envelope`).
    Returns:
      states ``[R, N + 1, 13]`` (starting with ``s0``) and alive ``[R, N + 1]``.
    """
    one = functools.partial(_one_rollout, predict_window_fn, params, dt=dt, envelope=envelope)
    s_RN, alive_RN = jax.vmap(one)(s0_R, win0_R, y_next_RN8)
    s = jnp.concatenate([s0_R[:, None], s_RN], axis=1)
    alive = jnp.concatenate([jnp.ones_like(alive_RN[:, :1]), alive_RN], axis=1)
    return s, alive


def rollout_parts(predict_window_fn: Callable, params, split, config: RolloutConfig = RolloutConfig()) -> Rollout:
    """Simulate every start of ``split`` (a :class:`~helijax.data.pipeline.Split`) with a model.

    ``predict_window_fn(params, win [E, K + 1, 15]) -> f [E, 6]`` is a registry
    model's ``predict_window``. The split's window length K is the model's.
    """
    dt = float(split.parts.dt)
    num_steps = features.lags_for(config.horizon_s, split.parts.rate_hz)
    stride = None if config.start_stride_s is None else features.lags_for(config.start_stride_s, split.parts.rate_hz)
    starts = start_index(split.parts.length, split.num_lags, num_steps, stride)
    if starts.shape[0] == 0:
        raise HelijaxError(f"no part is long enough for a {config.horizon_s} s rollout after {split.num_lags} lags")
    s0, win0, y_next, true = rollout_inputs(split, starts, num_steps)
    t0 = time.perf_counter()
    s, alive = simulate(predict_window_fn, params, s0, win0, y_next, dt, config.envelope)
    s = np.asarray(jax.block_until_ready(s))
    wall = time.perf_counter() - t0
    return Rollout(pred=s, true=true, alive=np.asarray(alive), starts=starts,
                   maneuver=np.asarray(split.parts.maneuver)[starts[:, 0]], dt=dt, wall_s=wall)


@jax.jit
def _replay(s0_R, f_RN6, dt):
    """Eq. 1 driven by given accelerations (f held per sample) from each start: ``-> [R, N + 1, 13]``."""
    one = lambda s0, f_N6: dynamics.integrate(lambda s, f, c: (f, c), s0, f_N6, dt)[0]
    return jax.vmap(one)(s0_R, f_RN6)


def replay_observed(split, config: RolloutConfig = RolloutConfig()) -> Rollout:
    """Reference rollout: Eq. 1 driven by the *logged* f̃ (an oracle of the training targets).

    Same starts and integrator as :func:`rollout_parts`. It is not a lower bound:
    f̃_t is a central difference, so holding it over [t, t + 1] integrates to
    ω̂_n − ω_n = ½(ω_{n−1} − ω_n) + ½(ω_{t0} − ω_{t0−1}) — a constant rate
    offset of half the start's last increment, which tilts the attitude and,
    through gravity, the velocity. On data with large sample-to-sample ω changes
    (vibration) this drift can exceed a learned model's.
    """
    dt = float(split.parts.dt)
    num_steps = features.lags_for(config.horizon_s, split.parts.rate_hz)
    stride = None if config.start_stride_s is None else features.lags_for(config.start_stride_s, split.parts.rate_hz)
    starts = start_index(split.parts.length, split.num_lags, num_steps, stride)
    true = _logged_states(split.parts, starts, num_steps)
    t_RN = starts[:, 1:2] + np.arange(num_steps)[None]
    f_RN6 = np.asarray(split.f)[starts[:, :1], t_RN]
    t0 = time.perf_counter()
    pred = np.asarray(jax.block_until_ready(_replay(jnp.asarray(true[:, 0]), jnp.asarray(f_RN6), dt)))
    alive = np.asarray(inside(jnp.asarray(pred), config.envelope))
    alive = np.logical_and.accumulate(alive, axis=1)
    return Rollout(pred=pred, true=true, alive=alive, starts=starts,
                   maneuver=np.asarray(split.parts.maneuver)[starts[:, 0]], dt=dt, wall_s=time.perf_counter() - t0)


def state_errors(pred, true) -> dict[str, np.ndarray]:
    """Per-step error magnitudes ``[..., N + 1]``: v [m/s], ω [rad/s], attitude [deg], position [m]."""
    rp, qp, vp, wp = dynamics.split_state(jnp.asarray(pred))
    rt, qt, vt, wt = dynamics.split_state(jnp.asarray(true))
    errs = {
        "v": jnp.linalg.norm(vp - vt, axis=-1),
        "w": jnp.linalg.norm(wp - wt, axis=-1),
        "attitude": jnp.degrees(rotations.angle_between(qp, qt)),
        "position": jnp.linalg.norm(rp - rt, axis=-1),
    }
    return {k: np.asarray(e, np.float64) for k, e in errs.items()}


def _rms_at(errs, alive, step: int) -> dict:
    """RMS of each error over the rollouts alive at ``step``; None (JSON null) when none survive."""
    keep = alive[:, step]
    out = {"n": int(keep.sum()), "diverged": int((~keep).sum())}
    for k, e in errs.items():
        out[k] = float(np.sqrt(np.mean(e[keep, step] ** 2))) if keep.any() else None
    return out


def _block(errs, alive, steps: dict[str, int]) -> dict:
    return {h: _rms_at(errs, alive, n) for h, n in steps.items()}


def rollout_metrics(rollout: Rollout, maneuver_names, config: RolloutConfig = RolloutConfig()) -> dict:
    """The ``rollout`` block of ``metrics.json`` for one model (JSON-ready, no NaN).

    Keys: ``units``; ``horizons`` {"0.5": {v, w, attitude, position, n, diverged}, …}
    over all rollouts; ``per_maneuver`` {name: same}; ``divergence`` (count,
    fraction, median time of divergence [s]); ``curve`` (RMS against horizon every
    ``curve_every_s``, for the figure); ``num_rollouts`` and ``wall_s``.
    """
    errs = state_errors(rollout.pred, rollout.true)
    rate = 1.0 / rollout.dt
    steps = {f"{h:g}": features.lags_for(h, rate) for h in config.report_horizons_s}
    per_man = {}
    for m in np.unique(rollout.maneuver):
        sel = rollout.maneuver == m
        per_man[str(maneuver_names[m])] = _block({k: e[sel] for k, e in errs.items()}, rollout.alive[sel], steps)
    diverged = ~rollout.alive[:, -1]
    first_bad = np.argmin(rollout.alive, axis=1) * rollout.dt
    every = max(1, int(round(config.curve_every_s * rate)))
    curve_steps = list(range(0, rollout.alive.shape[1], every))
    curve = {"t_s": [n * rollout.dt for n in curve_steps]}
    rows = [_rms_at(errs, rollout.alive, n) for n in curve_steps]
    curve.update({k: [r[k] for r in rows] for k in (*ERROR_NAMES, "n")})
    return {
        "units": dict(ERROR_UNITS),
        "num_rollouts": int(rollout.alive.shape[0]),
        "horizons": _block(errs, rollout.alive, steps),
        "per_maneuver": per_man,
        "divergence": {
            "count": int(diverged.sum()),
            "fraction": float(diverged.mean()),
            "median_time_s": float(np.median(first_bad[diverged])) if diverged.any() else None,
            "envelope": dataclasses.asdict(config.envelope),
        },
        "curve": curve,
        "wall_s": rollout.wall_s,
    }


def evaluate_models(models: dict, split, maneuver_names, config: RolloutConfig = RolloutConfig()) -> dict:
    """``{name: rollout_metrics}`` for ``models`` = ``{name: (predict_window_fn, params)}``, plus total wall time."""
    out, t0 = {}, time.perf_counter()
    for name, (fn, params) in models.items():
        out[name] = rollout_metrics(rollout_parts(fn, params, split, config), maneuver_names, config)
    return {"models": out, "config": _config_json(config), "total_wall_s": time.perf_counter() - t0}


def _config_json(config: RolloutConfig) -> dict:
    d = dataclasses.asdict(config)
    d["report_horizons_s"] = list(config.report_horizons_s)
    return d


def plot_error_curves(block: dict, path: str, title: str = "rollout error against horizon") -> None:
    """Figure: RMS of v, ω, attitude and position against horizon, one line per model.

    ``block`` is :func:`evaluate_models`' output (or its ``"models"`` dict).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = block.get("models", block)
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    for ax, k in zip(axes, ERROR_NAMES, strict=True):
        for name, m in models.items():
            t, e = m["curve"]["t_s"], m["curve"][k]
            pts = [(ti, ei) for ti, ei in zip(t, e, strict=True) if ei is not None and ti > 0]  # log axis
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=name)
        ax.set_xlabel("horizon [s]")
        ax.set_ylabel(f"RMS {k} error [{ERROR_UNITS[k]}]")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
