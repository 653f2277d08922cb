"""A toy vehicle for fast tests: Eq. 1 driven by a lagged, mildly nonlinear f.

Not a helicopter; the embedded simulator (:mod:`helijax.sim`) is. This exists so
that unit tests of features, fits and training have a cheap data set with a
known hidden state (a first-order lag of the controls, τ = ``tau_s``), which a
model of the current sample alone cannot see and a lag model can.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from helijax import dynamics, rotations
from helijax.data.dataset import Parts

_A_V = jnp.array(  # body accelerations per unit lagged control, m/s²
    [[0.0, 3.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -12.0]]
)
_A_W = jnp.array(  # angular accelerations per unit lagged control, rad/s²
    [[20.0, 0.0, 0.0, 0.0], [0.0, 20.0, 0.0, 0.0], [0.0, 0.0, 10.0, 0.0]]
)


def _accel(v, w, z, cruise=0.0):
    """Toy f: lagged-control forcing, asymmetric quadratic drag, rate damping, hover trim.

    ``cruise`` [m/s]: the drag acts on the body velocity relative to ``(cruise, 0, 0)``, so the toy
    flies forward at about that speed (a fast vehicle; 0: it hovers).
    """
    v = v - jnp.array([cruise, 0.0, 0.0])
    drag = -0.3 * jnp.maximum(v, 0.0) ** 2 + 0.15 * jnp.minimum(v, 0.0) ** 2 - 0.2 * v
    fv = _A_V @ z + drag + jnp.array([0.0, 0.0, -dynamics.GRAVITY])
    fw = _A_W @ z - 2.0 * w
    return jnp.concatenate([fv, fw])


def _controls(key, num_steps, dt):
    """Smooth random sticks in [−1, 1]: a few random sinusoids per channel."""
    k1, k2, k3 = jax.random.split(key, 3)
    freq = jax.random.uniform(k1, (4, 3), minval=0.1, maxval=1.5)  # Hz
    phase = jax.random.uniform(k2, (4, 3), maxval=2 * jnp.pi)
    amp = jax.random.uniform(k3, (4, 3), minval=0.05, maxval=0.25)
    t = jnp.arange(num_steps) * dt
    u = jnp.sum(amp[None] * jnp.sin(2 * jnp.pi * freq[None] * t[:, None, None] + phase[None]), axis=-1)
    return jnp.clip(u, -1.0, 1.0)


def fly(u_T, dt, tau_s, substeps, cruise=0.0):
    """Eq. 1 driven by the toy's f with control lag ż = (u − z)/τ, u held per sample.

    ``substeps`` RK4 steps per sample of ``dt``; returns the logged states ``[T, 13]``,
    true f ``[T, 6]`` and lag states ``[T, 4]`` (each after applying ``u_t``). ``cruise``: see
    :func:`_accel`; the flight starts at that forward speed.
    """
    h = dt / substeps

    def deriv(y, u):
        s, z = y
        return dynamics.state_derivative(s, _accel(s[7:10], s[10:13], z, cruise)), (u - z) / tau_s

    def step(y, u):
        for _ in range(substeps):
            y = dynamics.rk4_step(lambda yy: deriv(yy, u), y, h)
        s, z = y
        return (dynamics.renormalize(s), z), (s, _accel(s[7:10], s[10:13], z, cruise), z)

    v0 = jnp.array([cruise, 0.0, 0.0])
    s0 = dynamics.join_state(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), v0, jnp.zeros(3))
    _, (s_T, f_T, z_T) = jax.lax.scan(step, (s0, jnp.zeros(4)), u_T)
    return s_T, f_T, z_T


def _one_part(key, num_steps, dt, tau_s, substeps, cruise):
    u_T = _controls(key, num_steps, dt)
    return (*fly(u_T, dt, tau_s, substeps, cruise), u_T)


def make_toy_parts(seed: int = 0, num_parts: int = 12, part_s: float = 4.0, rate_hz: float = 100.0,
                   tau_s: float = 0.1, substeps: int = 4, cruise_m_s: float = 0.0) -> Parts:
    """``num_parts`` toy parts of ``part_s`` seconds at ``rate_hz`` with f̃ and the true f (``cruise_m_s``: a
    forward-flying toy, see :func:`_accel`)."""
    dt = 1.0 / rate_hz
    n = int(round(part_s * rate_hz))
    keys = jax.random.split(jax.random.PRNGKey(seed), num_parts)
    run = jax.jit(jax.vmap(lambda k: _one_part(k, n, dt, tau_s, substeps, cruise_m_s)))
    s_PT, f_PT, z_PT, u_PT = (np.asarray(a) for a in run(keys))
    r, q, v, w = (s_PT[..., sl] for sl in dynamics.STATE_SLICES.values())
    f_obs = np.asarray(jax.vmap(lambda q_, v_, w_: dynamics.observed_accelerations(q_, v_, w_, dt))(q, v, w))
    names = ("toy_a", "toy_b", "toy_c")
    return Parts(
        rate_hz=rate_hz,
        t=np.broadcast_to(np.arange(n) * dt, (num_parts, n)).copy(),
        r=r, q=np.asarray(rotations.normalize(q)), v=v, w=w, u=u_PT, f_obs=f_obs,
        length=np.full(num_parts, n, np.int32),
        maneuver=(np.arange(num_parts) % len(names)).astype(np.int32),
        maneuver_names=names,
        source=tuple(f"toy/{i}" for i in range(num_parts)),
        f_true=f_PT,
        hidden={"control_lag": z_PT},
        meta={"generator": "helijax.data.toy", "seed": seed, "tau_s": tau_s, "cruise_m_s": cruise_m_s},
    )
