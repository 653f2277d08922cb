"""Eq. 1 with a model's f in the loop: one sample of a simulated trajectory.

The one integrator every closed-loop use shares (rollout evaluation, K-step
fine-tuning, the exported controller model, MPC): the model maps its window
``[W, F]`` to f, Eq. 1 advances the state over one sample with f held
(:func:`helijax.dynamics.step_constant_f`, RK4), and the window shifts by one
row whose ``x = [v ω 1]`` comes from the *predicted* state and whose
``y = [u u̇]`` is the new sample's control features.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from helijax import dynamics, features, rotations

# a blown-up rollout's error, so that a score over rollouts stays finite and never prefers it
ERROR_CAP = {"position": 1000.0, "v": 100.0, "attitude": 180.0, "w": 100.0}  # m, m/s, deg, rad/s


def step(predict_window_fn, params, s, win_WxF, y, dt):
    """One sample: ``(s [13], window [W, F], y [2 C]) -> (s', window', f [6])``; pure, jit/vmap/grad-able."""
    f = predict_window_fn(params, win_WxF[None])[0]
    s_next = dynamics.step_constant_f(s, f, dt)
    return s_next, features.shift_window(win_WxF, s_next, y), f


def logged_states(parts, starts_Rx2, num_steps: int) -> np.ndarray:
    """Logged ``[r q v ω]`` from each start ``(part, t0)`` over ``S + 1`` samples: ``[R, S + 1, 13]``."""
    t_RxS1 = starts_Rx2[:, 1:2] + np.arange(num_steps + 1)[None]
    return parts.states()[starts_Rx2[:, :1], t_RxS1]


def logged_inputs(split, starts_Rx2, num_steps: int):
    """Logged initial state, initial window and future control features of rollouts from ``starts (part, t0)``.

    Returns ``(s0 [R, 13], win0 [R, W, F], y_next [R, S, Y], true [R, S + 1, 13])``;
    ``y_next[:, n]`` is the control row of sample ``t0 + n + 1``, ``true`` the logged states.
    """
    true = logged_states(split.parts, starts_Rx2, num_steps)
    t_RxS1 = starts_Rx2[:, 1:2] + np.arange(num_steps + 1)[None]
    xy = np.asarray(split.xy)
    win0 = np.asarray(features.window(xy, starts_Rx2, split.num_lags))
    y_next = xy[starts_Rx2[:, :1], t_RxS1[:, 1:], features.X_SIZE:]
    return jnp.asarray(true[:, 0]), jnp.asarray(win0), jnp.asarray(y_next), true


@functools.partial(jax.jit, static_argnames="predict_window_fn")
def free_run(predict_window_fn, params, s0_R, win0_R, y_next_RxSxY, dt):
    """:func:`step` from each start over the given controls, no envelope: states ``[R, S + 1, 13]`` (s0 first).

    A rollout that blows up carries on (inf or NaN); callers that score it cap its error.
    """
    def one(s0, win0, y_SxY):
        def body(carry, y):
            s, win, _ = step(predict_window_fn, params, *carry, y, dt)
            return (s, win), s

        return jnp.concatenate([s0[None], jax.lax.scan(body, (s0, win0), y_SxY)[1]])

    return jax.vmap(one)(s0_R, win0_R, y_next_RxSxY)


def state_errors(pred, true) -> dict:
    """Per-step error magnitudes ``[..., S + 1]``: position [m], v [m/s], attitude [deg], ω [rad/s]."""
    rp, qp, vp, wp = dynamics.split_state(pred)
    rt, qt, vt, wt = dynamics.split_state(true)
    return {"position": jnp.linalg.norm(rp - rt, axis=-1), "v": jnp.linalg.norm(vp - vt, axis=-1),
            "attitude": jnp.degrees(rotations.angle_between(qp, qt)), "w": jnp.linalg.norm(wp - wt, axis=-1)}


def capped_rms(errs: dict, axis: int = 0) -> dict:
    """RMS of each error over ``axis`` with a non-finite or huge error counted as :data:`ERROR_CAP`.

    NumPy arrays in, NumPy out (in their own precision); traced or JAX arrays in, JAX out (jit-able).
    """
    def one(e, cap):
        xp = np if isinstance(e, np.ndarray) else jnp
        return xp.sqrt(xp.mean(xp.where(xp.isfinite(e), xp.minimum(e, cap), cap) ** 2, axis=axis))

    return {k: one(e, ERROR_CAP[k]) for k, e in errs.items()}
