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

from helijax import dynamics, features


def step(predict_window_fn, params, s, win_WxF, y, dt):
    """One sample: ``(s [13], window [W, F], y [2 C]) -> (s', window', f [6])``; pure, jit/vmap/grad-able."""
    f = predict_window_fn(params, win_WxF[None])[0]
    s_next = dynamics.step_constant_f(s, f, dt)
    return s_next, features.shift_window(win_WxF, s_next, y), f


def logged_inputs(split, starts_Rx2, num_steps: int):
    """Logged initial state, initial window and future control features of rollouts from ``starts (part, t0)``.

    Returns ``(s0 [R, 13], win0 [R, W, F], y_next [R, S, Y], true [R, S + 1, 13])``;
    ``y_next[:, n]`` is the control row of sample ``t0 + n + 1``, ``true`` the logged states.
    """
    t_RxS1 = starts_Rx2[:, 1:2] + np.arange(num_steps + 1)[None]
    true = split.parts.states()[starts_Rx2[:, :1], t_RxS1]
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
