"""Rigid-body dynamics of Eq. 1 (Punjani & Abbeel 2015) and its inverse.

State layout (a flat vector of 13, trailing axis; see ``STATE_SLICES``)::

    s = [r (3, world NED, m), q (4, scalar-first, body->world),
         v (3, body, m/s), ω (3, body, rad/s)]

Eq. 1::

    ṙ = C12 v,   q̇ = ½ Ω(ω) q,   v̇ = C12ᵀ g − ω × v + f_v,   ω̇ = f_ω

with g = [0, 0, +g] in the NED world frame (gravity points down, +z).
``f = (f_v, f_ω)`` are the body-frame accelerations that models learn; the
observed f̃ inverts Eq. 1 on a logged trajectory (:func:`observed_accelerations`).

Axis legend: T time samples, S = 13 state entries.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from helijax import rotations

GRAVITY = 9.81  # m/s², standard value used throughout (NED: +z is down)

STATE_SLICES = {
    "r": slice(0, 3),
    "q": slice(3, 7),
    "v": slice(7, 10),
    "w": slice(10, 13),
}
STATE_SIZE = 13
F_NAMES = ("fv_x", "fv_y", "fv_z", "fw_x", "fw_y", "fw_z")  # body axes, z down


def split_state(s):
    """Split ``s[..., 13]`` into ``(r, q, v, ω)``."""
    return tuple(s[..., STATE_SLICES[k]] for k in ("r", "q", "v", "w"))


def join_state(r, q, v, w):
    """Inverse of :func:`split_state`."""
    return jnp.concatenate([r, q, v, w], axis=-1)


def gravity_body(q, g=GRAVITY):
    """``C12ᵀ g``: gravity's acceleration in body axes for attitude ``q``."""
    g_world = jnp.zeros(q.shape[:-1] + (3,), q.dtype).at[..., 2].set(g)
    return rotations.rotate_inverse(q, g_world)


def state_derivative(s, f, g=GRAVITY):
    """Eq. 1: ``ṡ`` for state ``s[..., 13]`` and body accelerations ``f[..., 6]``.

    Args:
      s: state ``[r, q, v, ω]`` (see module docstring).
      f: ``[f_v, f_ω]``, body-frame linear [m/s²] and angular [rad/s²] acceleration.
      g: gravitational acceleration [m/s²], positive down.
    Returns:
      ``ṡ`` with the same layout as ``s``.
    """
    _, q, v, w = split_state(s)
    r_dot = rotations.rotate(q, v)
    q_dot = rotations.quaternion_derivative(q, w)
    v_dot = gravity_body(q, g) - jnp.cross(w, v) + f[..., :3]
    w_dot = f[..., 3:]
    return join_state(r_dot, q_dot, v_dot, w_dot)


def central_difference(x_T, dt):
    """Second-order derivative estimate along axis 0.

    Centred ``(x[t+1] − x[t−1]) / 2dt`` inside, second-order one-sided at both
    ends, so the error is O(dt²) everywhere and the output has the input's length.
    """
    x_T = jnp.asarray(x_T)
    inner = (x_T[2:] - x_T[:-2]) / (2.0 * dt)
    first = (-3.0 * x_T[0] + 4.0 * x_T[1] - x_T[2]) / (2.0 * dt)
    last = (3.0 * x_T[-1] - 4.0 * x_T[-2] + x_T[-3]) / (2.0 * dt)
    return jnp.concatenate([first[None], inner, last[None]], axis=0)


def observed_accelerations(q_T, v_T, w_T, dt, g=GRAVITY):
    """Observed f̃ by inverting Eq. 1 on a sampled trajectory.

    ``f̃_v = v̇ + ω × v − C12ᵀ g`` and ``f̃_ω = ω̇``, with v̇, ω̇ from
    :func:`central_difference` (O(dt²); the targets may look one sample ahead,
    features never do).

    Args:
      q_T: attitudes ``[T, 4]``; v_T, w_T: body velocities ``[T, 3]``.
      dt: sample interval [s]; needs ``T >= 3``.
    Returns:
      ``f̃[T, 6]`` ordered as :data:`F_NAMES`.
    """
    v_T, w_T, q_T = jnp.asarray(v_T), jnp.asarray(w_T), jnp.asarray(q_T)
    fv = central_difference(v_T, dt) + jnp.cross(w_T, v_T) - gravity_body(q_T, g)
    fw = central_difference(w_T, dt)
    return jnp.concatenate([fv, fw], axis=-1)


def rk4_step(deriv, y, dt):
    """One classical Runge–Kutta step of ``ẏ = deriv(y)`` for any pytree ``y``."""

    def axpy(a, dx, x):
        return jax.tree.map(lambda xi, di: xi + a * di, x, dx)

    k1 = deriv(y)
    k2 = deriv(axpy(0.5 * dt, k1, y))
    k3 = deriv(axpy(0.5 * dt, k2, y))
    k4 = deriv(axpy(dt, k3, y))
    return jax.tree.map(
        lambda yi, a, b, c, d: yi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4
    )


def renormalize(s):
    """Project the quaternion part of ``s`` back onto the unit sphere."""
    r, q, v, w = split_state(s)
    return join_state(r, rotations.normalize(q), v, w)


def step_constant_f(s, f, dt, g=GRAVITY):
    """Advance Eq. 1 by ``dt`` with ``f`` held constant over the step (RK4 + renormalise)."""
    return renormalize(rk4_step(lambda y: state_derivative(y, f, g), s, dt))


def integrate(accel_fn, s0, inputs_T, dt, carry0=None, g=GRAVITY):
    """Roll Eq. 1 forward with a learned or true acceleration model.

    ``accel_fn(s, input_t, carry) -> (f, carry)`` may keep any history in
    ``carry`` (a pytree); ``f`` is held constant across each step (zero-order
    hold, the way a model evaluated at the sample rate is used in simulation).

    Returns:
      states ``[T + 1, 13]`` (starting with ``s0``) and the ``f`` used ``[T, 6]``.
    """

    def body(c, u):
        s, m = c
        f, m = accel_fn(s, u, m)
        s_next = step_constant_f(s, f, dt, g)
        return (s_next, m), (s_next, f)

    _, (s_T, f_T) = jax.lax.scan(body, (s0, carry0), inputs_T)
    return jnp.concatenate([s0[None], s_T], axis=0), f_T
