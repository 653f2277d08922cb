"""Why a controller loses a flight (issue 34): its model's inputs against the model's data, and its f along the flight.

For each flight flown with a learned model: the share of control steps whose
stick rate |u̇| lies outside the training split's range (the largest |u̇| the
pilot's data has, per stick), the largest |u̇| per stick, and the model's f on
windows of the *true* flight against f̃ of the true states (Eq. 1 inverted,
:func:`helijax.dynamics.observed_accelerations`). The true states carry the
rotor's vibration, which the logged (estimated) states a model is fitted on do
not, so f̃ here is rougher than the data's; compare models with each other, not
with their test RMS.

Axis legend: E flights, N control steps, C controls, T samples of a window series.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from helijax import dynamics, features
from helijax.fitted import Model
from helijax.mpc.closed_loop import Flights
from helijax.mpc.guards import DataRange


def stick_rates(sticks_ExNxC: np.ndarray, u_trim_C: np.ndarray, dt: float) -> np.ndarray:
    """u̇ of the flown sticks ``[E, N, C]``: the backward difference, from the trim sticks held before t = 0."""
    prev = np.concatenate([np.broadcast_to(u_trim_C, (sticks_ExNxC.shape[0], 1, sticks_ExNxC.shape[-1])),
                           sticks_ExNxC[:, :-1]], axis=1)
    return (sticks_ExNxC - prev) / dt


def inside_steps(alive_ExN1: np.ndarray) -> np.ndarray:
    """Control steps flown inside the envelope per flight ``[E]``."""
    return np.cumprod(alive_ExN1, axis=1).sum(axis=1) - 1


def data_rate(rng: DataRange) -> np.ndarray:
    """The largest |u̇| per stick in the model's training data ``[C]``."""
    C, X = rng.num_controls, features.X_SIZE
    return np.maximum(np.abs(rng.lo_F[X + C : X + 2 * C]), np.abs(rng.hi_F[X + C : X + 2 * C]))


def outside_data(flights: Flights, u_trim_C, rng: DataRange) -> dict:
    """Per flight: share of steps with some |u̇| beyond the data's largest, and the largest |u̇| per stick.

    Only the steps flown inside the envelope count.
    """
    du = np.abs(stick_rates(flights.sticks, np.asarray(u_trim_C), flights.dt))
    top = data_rate(rng)
    n = inside_steps(flights.alive)
    share, peak = [], []
    for e in range(du.shape[0]):
        d = du[e, : max(n[e], 1)]
        # a float32 stick limited to exactly the data's largest rate may land a rounding step above it
        share.append(float(np.mean(np.any(d > top * (1 + 1e-5), axis=-1))))
        peak.append(d.max(axis=0).tolist())
    return {"rate_outside_share": share, "max_abs_rate": peak, "data_max_abs_rate": top.tolist()}


def f_along(model: Model, states_Nx13: np.ndarray, sticks_NxC: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """``(t [T], f̂ [T, 6], f̃ [T, 6])``: the model on windows of a true flight, and f̃ of its true states."""
    n = min(sticks_NxC.shape[0], states_Nx13.shape[0] - 1)
    _, q, v, w = dynamics.split_state(jnp.asarray(states_Nx13[: n + 1]))
    f_true = np.asarray(dynamics.observed_accelerations(q, v, w, dt))[:n]
    rows = features.sample_features(v[:n], w[:n], jnp.asarray(sticks_NxC[:n], jnp.float32), dt)
    W = model.window_len
    if n < W:
        return np.zeros(0), np.zeros((0, 6)), np.zeros((0, 6))
    idx = np.arange(W - 1, n)
    wins = features.window(rows[None], np.stack([np.zeros_like(idx), idx], axis=1), W - 1)
    return idx * dt, np.asarray(model.predict(wins)), f_true[idx]
