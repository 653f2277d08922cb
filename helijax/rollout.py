"""Multi-step (simulation) evaluation: roll Eq. 1 forward with a model's f in the loop.

The paper scores one-step acceleration error (Eq. 2); a dynamics model is used
by simulating it, so here every model is also rolled out on its own predictions
(:func:`helijax.evaluation.rollout_metrics` scores them). For each start
``(p, t0)`` of a split:

* the state ``s_{t0}`` and the window of per-sample features ``[t0 − K, t0]``
  are the logged ones (the H warm-up, so every model starts from the same
  history);
* at each step :func:`helijax.models.stepping.step` maps the window to f,
  integrates Eq. 1 over one sample with f held (RK4) and shifts the window by
  one row: its ``x = [v ω 1]`` from the *predicted* state, its ``y = [u u̇]``
  from the *logged* controls (u̇ is a backward difference of logged u, so it is
  exactly the logged feature);
* a rollout whose state leaves the :class:`~helijax.configs.Envelope` (or turns
  non-finite) is stopped there: its state is frozen, it is counted as diverged,
  and it drops out of the RMS at every later horizon. No NaN reaches a table.
  The envelope comes from the data (:func:`data_envelope`, resolved by
  :func:`with_envelope` from the training split), so any vehicle gets scores.

Starts: t0 = K in every part, then every ``start_stride_s`` while a whole
``horizon_s`` still fits (default 2 s apart, so 10 s parts at 50 Hz give 4
non-overlapping rollouts each). All rollouts run as one jitted ``vmap`` over
starts of a ``lax.scan`` over time.

Axis legend: R rollouts (part, start) pairs, S steps, W window rows, F features
per row, Y = 2 C control features.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from helijax import dynamics, features
from helijax.configs import Envelope, RolloutConfig
from helijax.errors import HelijaxError
from helijax.models import stepping


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Simulated and logged states of R rollouts, aligned step by step."""

    pred: np.ndarray  # [R, S + 1, 13] simulated states (frozen after divergence)
    true: np.ndarray  # [R, S + 1, 13] logged states
    alive: np.ndarray  # [R, S + 1] bool, still inside the envelope at that step
    starts: np.ndarray  # [R, 2] int (part, t0)
    maneuver: np.ndarray  # [R] int, maneuver id of the rollout's part
    dt: float  # s, sample interval
    wall_s: float  # s, wall time of the jitted simulation (compile included)


rollout_inputs = stepping.logged_inputs  # (s0, win0, y_next, true) of each start: the one home is models.stepping


def data_envelope(train_split, multiple: float = 2.0, margin=(5.0, 2.0)) -> Envelope:
    """``multiple`` × the training split's largest |v| and |ω|, and at least ``margin`` (m/s, rad/s) above them.

    Past that a rollout has blown up rather than flown: the vehicle never did so
    in the data it was fitted on (the paper preset: 19.1 m/s and 13.8 rad/s, so
    38.3 m/s and 27.6 rad/s). The margin keeps a hover-only log's envelope from
    shrinking to its own noise.
    """
    vw = np.asarray(train_split.xy)[np.asarray(train_split.parts.valid_mask())][:, :6]
    vw = vw[np.all(np.isfinite(vw), axis=1)]
    if vw.shape[0] == 0:
        raise HelijaxError("the training split has no finite samples to set the rollout envelope from")
    top_v = float(np.max(np.linalg.norm(vw[:, :3], axis=1)))
    top_w = float(np.max(np.linalg.norm(vw[:, 3:6], axis=1)))
    return Envelope(max_speed=round(max(multiple * top_v, top_v + margin[0]), 4),
                    max_rate=round(max(multiple * top_w, top_w + margin[1]), 4))


def with_envelope(config: RolloutConfig, train_split) -> RolloutConfig:
    """``config`` with its envelope fixed: its own where it names one, else :func:`data_envelope` of ``train_split``."""
    if config.envelope is not None:
        return config
    config.validate()
    return dataclasses.replace(config, envelope=data_envelope(train_split, config.envelope_multiple,
                                                              config.envelope_margin))


def envelope_of(config: RolloutConfig) -> Envelope:
    """The envelope of a resolved config (:func:`with_envelope`); an unresolved one is a programming error."""
    if config.envelope is None:
        raise HelijaxError("the rollout envelope comes from the training data: resolve the config with "
                           "helijax.rollout.with_envelope(config, prepared.splits['train']) first")
    return config.envelope


def inside(s, envelope: Envelope):
    """True where the state ``s[..., 13]`` is finite and inside ``envelope``."""
    _, _, v, w = dynamics.split_state(s)
    finite = jnp.all(jnp.isfinite(s), axis=-1)
    speed_ok = jnp.linalg.norm(v, axis=-1) <= envelope.max_speed
    rate_ok = jnp.linalg.norm(w, axis=-1) <= envelope.max_rate
    return finite & speed_ok & rate_ok


def _one_rollout(predict_window_fn, params, s0, win0, y_next_SxY, dt, envelope):
    """Eq. 1 with the model in the loop for one start; returns states ``[S, 13]`` and alive ``[S]``."""

    def body(carry, y):
        s, win, alive = carry
        s_new, win_new, _ = stepping.step(predict_window_fn, params, s, win, y, dt)
        ok = alive & inside(s_new, envelope)
        # Frozen, not NaN: a diverged rollout keeps its last good state and window.
        s = jnp.where(ok, s_new, s)
        win = jnp.where(ok, win_new, win)
        return (s, win, ok), (s, ok)

    _, (s_S, alive_S) = jax.lax.scan(body, (s0, win0, jnp.asarray(True)), y_next_SxY)
    return s_S, alive_S


@functools.partial(jax.jit, static_argnames=("predict_window_fn", "envelope"))
def run_rollouts(predict_window_fn, params, s0_R, win0_R, y_next_RxSxY, dt, envelope: Envelope):
    """All rollouts at once: ``vmap`` over R of a ``lax.scan`` over S steps (Eq. 1, f held per sample).

    Args:
      predict_window_fn: ``(params, win [E, W, F]) -> f [E, 6]``, pure.
      s0_R: logged start states ``[R, 13]``; win0_R: logged windows ``[R, W, F]``.
      y_next_RxSxY: logged control features of the samples after each start ``[R, S, Y]``.
      dt: sample interval [s] (traced: one compile serves every rate).
      envelope: where rollouts stop.
    Returns:
      states ``[R, S + 1, 13]`` (starting with ``s0``) and alive ``[R, S + 1]``.
    """
    one = functools.partial(_one_rollout, predict_window_fn, params, dt=dt, envelope=envelope)
    s_RxS, alive_RxS = jax.vmap(one)(s0_R, win0_R, y_next_RxSxY)
    s = jnp.concatenate([s0_R[:, None], s_RxS], axis=1)
    alive = jnp.concatenate([jnp.ones_like(alive_RxS[:, :1]), alive_RxS], axis=1)
    return s, alive


def _starts(split, config: RolloutConfig) -> tuple[np.ndarray, int]:
    num_steps = features.lags_for(config.horizon_s, split.parts.rate_hz)
    stride = None if config.start_stride_s is None else features.lags_for(config.start_stride_s, split.parts.rate_hz)
    return features.rollout_starts(split.parts.length, split.num_lags, num_steps, stride), num_steps


def rollout_parts(predict_window_fn: Callable, params, split, config: RolloutConfig) -> Rollout:
    """Simulate every start of ``split`` (a :class:`~helijax.data.pipeline.Split`) with a model.

    ``predict_window_fn(params, win [E, W, F]) -> f [E, 6]`` is a registry
    model's ``predict_window``. The split's window length K is the model's.
    ``config``'s envelope must be resolved (:func:`with_envelope`).
    """
    dt = float(split.parts.dt)
    starts, num_steps = _starts(split, config)
    if starts.shape[0] == 0:
        raise HelijaxError(f"no part is long enough for a {config.horizon_s} s rollout after {split.num_lags} lags")
    s0, win0, y_next, true = rollout_inputs(split, starts, num_steps)
    t0 = time.perf_counter()
    s, alive = run_rollouts(predict_window_fn, params, s0, win0, y_next, dt, envelope_of(config))
    s = np.asarray(jax.block_until_ready(s))
    wall = time.perf_counter() - t0
    return Rollout(pred=s, true=true, alive=np.asarray(alive), starts=starts,
                   maneuver=np.asarray(split.parts.maneuver)[starts[:, 0]], dt=dt, wall_s=wall)


@jax.jit
def _replay(s0_R, f_RxSx6, dt):
    """Eq. 1 driven by given accelerations (f held per sample) from each start: ``-> [R, S + 1, 13]``."""
    one = lambda s0, f_Sx6: dynamics.integrate(lambda s, f, c: (f, c), s0, f_Sx6, dt)[0]  # noqa: E731
    return jax.vmap(one)(s0_R, f_RxSx6)


def replay_observed(split, config: RolloutConfig) -> Rollout:
    """Reference rollout: Eq. 1 driven by the *logged* f̃ (an oracle of the training targets).

    Same starts and integrator as :func:`rollout_parts`. It is not a lower bound:
    f̃_t is a central difference, so holding it over [t, t + 1] integrates to
    ω̂_n − ω_n = ½(ω_{n−1} − ω_n) + ½(ω_{t0} − ω_{t0−1}) — a constant rate
    offset of half the start's last increment, which tilts the attitude and,
    through gravity, the velocity. On data with large sample-to-sample ω changes
    (vibration) this drift can exceed a learned model's.
    """
    dt = float(split.parts.dt)
    starts, num_steps = _starts(split, config)
    true = stepping.logged_states(split.parts, starts, num_steps)
    t_RxS = starts[:, 1:2] + np.arange(num_steps)[None]
    f_RxSx6 = np.asarray(split.f)[starts[:, :1], t_RxS]
    t0 = time.perf_counter()
    pred = np.asarray(jax.block_until_ready(_replay(jnp.asarray(true[:, 0]), jnp.asarray(f_RxSx6), dt)))
    alive = np.asarray(inside(jnp.asarray(pred), envelope_of(config)))
    alive = np.logical_and.accumulate(alive, axis=1)
    return Rollout(pred=pred, true=true, alive=alive, starts=starts,
                   maneuver=np.asarray(split.parts.maneuver)[starts[:, 0]], dt=dt, wall_s=time.perf_counter() - t0)
