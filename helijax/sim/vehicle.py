"""The simulated helicopter as one ODE: Eq. 1 rigid body plus hidden rotor/engine/gyro states.

``ẏ = vehicle_derivative(y, u, env, params)`` for ``y = VehicleState(s, hidden)``:
``s`` is the 13-entry state of :mod:`helijax.dynamics` and evolves exactly by
Eq. 1 with ``f = (F/m, J⁻¹(M − ω × Jω))`` from :func:`true_accelerations`.
The hidden states never appear in the logged state; they are what a model of the
current (s, u) alone cannot see.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from helijax import dynamics, rotations
from helijax.sim import aero, powertrain, rotor, tail

HIDDEN_UNITS = {  # name -> unit, for the data spec and hidden.npz
    "servo": "normalised stick units (lateral, longitudinal, collective)",
    "tail_pitch": "rad",
    "flapping": "rad (a1 aft, b1 right)",
    "inflow": "- (λ_i, induced inflow / ΩR)",
    "rotor_speed": "rad/s",
    "engine_power": "W",
    "governor_int": "- (throttle)",
    "gyro_int": "rad (tail pitch)",
    "rotor_azimuth": "rad (mod 2π)",
}


@struct.dataclass
class Hidden:
    """Hidden (unlogged) states; see :data:`HIDDEN_UNITS`."""

    servo: jnp.ndarray  # [3] lateral cyclic, longitudinal cyclic, collective (normalised)
    tail_pitch: jnp.ndarray  # [] tail blade pitch after the tail servo, rad
    flapping: jnp.ndarray  # [2] a1, b1 tip-path-plane tilt, rad
    inflow: jnp.ndarray  # [] λ_i
    rotor_speed: jnp.ndarray  # [] Ω, rad/s
    engine_power: jnp.ndarray  # [] W
    governor_int: jnp.ndarray  # [] throttle
    gyro_int: jnp.ndarray  # [] rad
    rotor_azimuth: jnp.ndarray  # [] rad


@struct.dataclass
class VehicleState:
    """Augmented state: Eq. 1 state ``s[13]`` plus :class:`Hidden`."""

    s: jnp.ndarray
    hidden: Hidden


@struct.dataclass
class Environment:
    """Exogenous inputs held over one log interval: wind (world, m/s) and vibration phases (rad)."""

    wind: jnp.ndarray  # [3]
    vib_phases: jnp.ndarray  # [3]


def calm(dtype=jnp.float32):
    """No wind, zero vibration phases."""
    return Environment(wind=jnp.zeros(3, dtype), vib_phases=jnp.zeros(3, dtype))


def _rotor_state(s, h, env, p):
    """Air-relative velocity and the main-rotor quantities shared by loads and derivatives."""
    _, q, v, w = dynamics.split_state(s)
    v_air = v - rotations.rotate_inverse(q, env.wind)
    mu, mu_x, mu_y, mu_z = rotor.advance_ratios(v_air, h.rotor_speed, p)
    theta0 = h.servo[2] * p.collective_max
    ct = rotor.thrust_coefficient(theta0, h.inflow, mu, mu_z, p)
    return dict(v_air=v_air, w=w, mu=mu, mu_xy=(mu_x, mu_y), mu_z=mu_z, theta0=theta0, ct=ct)

def _loads(s, h, env, p):
    """Body force [N], moment [N m] and torques (main, tail, engine) [N m]."""
    rs = _rotor_state(s, h, env, p)
    omega = h.rotor_speed
    t_mr = rotor.thrust(rs["ct"], omega, p)
    f_mr, m_mr = rotor.forces_moments(t_mr, h.flapping[0], h.flapping[1], p)
    t_tr, q_tr = tail.tail_thrust_torque(h.tail_pitch, tail.tail_hub_axial_speed(rs["v_air"], rs["w"], p), omega, p)
    f_tr, m_tr = tail.tail_forces_moments(t_tr, p)
    f_st, m_st = aero.stabiliser_forces_moments(rs["v_air"], rs["w"], p)
    f_fus = aero.fuselage_force(rs["v_air"], h.inflow * omega * p.radius, p)
    q_mr = rotor.torque(rs["ct"], h.inflow, rs["mu"], rs["mu_z"], omega, p)
    q_e = powertrain.engine_torque(h.engine_power, omega)
    # The fuselage feels the engine's reaction torque (nose left for a clockwise rotor).
    m_eng = jnp.stack([0.0 * q_e, 0.0 * q_e, -q_e])
    force = f_mr + f_tr + f_st + f_fus
    moment = m_mr + m_tr + m_st + m_eng
    return force, moment, (q_mr, q_tr, q_e), rs


def _inertia(p):
    return jnp.stack([p.ixx, p.iyy, p.izz])


def _f_from_loads(force, moment, w, h, env, p):
    """Eq. 1's f = (F/m, J⁻¹(M − ω × Jω)) plus rotor vibration."""
    j = _inertia(p)
    fv_vib, fw_vib = aero.vibration(h.rotor_azimuth, h.rotor_speed, env.vib_phases, p)
    fv = force / p.mass + fv_vib
    fw = (moment - jnp.cross(w, j * w)) / j + fw_vib
    return jnp.concatenate([fv, fw])


def true_accelerations(s, hidden, u, params, env=None):
    """The true body accelerations f = (f_v, f_ω) of Eq. 1 [m/s², rad/s²].

    Args:
      s: Eq. 1 state ``[13]``; hidden: :class:`Hidden`; u: sticks ``[4]`` (unused by f
        itself — sticks act only through the servo, flapping and gyro states — but kept
        in the signature so callers need not know that); params: :class:`VehicleParams`;
      env: :class:`Environment` (default: calm air, zero vibration phases).
    """
    del u
    env = calm(s.dtype) if env is None else env
    force, moment, _, _ = _loads(s, hidden, env, params)
    return _f_from_loads(force, moment, s[10:13], hidden, env, params)


def _servo_rate(target, current, tau, rate_max):
    return jnp.clip((target - current) / tau, -rate_max, rate_max)


def _hidden_derivative(s, h, u, rs, torques, p):
    q_mr, q_tr, q_e = torques
    omega = h.rotor_speed
    r_set = u[2] * p.gyro_rate_max
    servo_target = jnp.stack([u[0], u[1], u[3]])
    tail_target = tail.gyro_command(r_set, s[12], h.gyro_int, p)
    theta_cyc = h.servo[:2] * p.cyclic_max
    lam = h.inflow - rs["mu_z"]
    a1_dot, b1_dot = rotor.flapping_derivative(
        h.flapping[0], h.flapping[1], s[10:12], theta_cyc, rs["theta0"], lam, rs["mu_xy"], omega, p
    )
    throttle = powertrain.governor_throttle(omega, h.governor_int, p)
    return Hidden(
        servo=_servo_rate(servo_target, h.servo, p.servo_tau, p.servo_rate),
        tail_pitch=_servo_rate(tail_target, h.tail_pitch, p.tail_servo_tau, p.tail_servo_rate),
        flapping=jnp.stack([a1_dot, b1_dot]),
        inflow=rotor.inflow_derivative(h.inflow, rs["ct"], rs["mu"], rs["mu_z"], omega, p),
        rotor_speed=powertrain.rotor_speed_derivative(q_e, q_mr, q_tr, p),
        engine_power=powertrain.engine_power_derivative(h.engine_power, throttle, omega, p),
        governor_int=powertrain.governor_int_derivative(omega, h.governor_int, p),
        gyro_int=tail.gyro_int_derivative(r_set, s[12], h.gyro_int, p),
        rotor_azimuth=omega,
    )


def _derivative_and_f(y, u, env, p):
    force, moment, torques, rs = _loads(y.s, y.hidden, env, p)
    f = _f_from_loads(force, moment, rs["w"], y.hidden, env, p)
    s_dot = dynamics.state_derivative(y.s, f)
    return VehicleState(s=s_dot, hidden=_hidden_derivative(y.s, y.hidden, u, rs, torques, p)), f


def vehicle_derivative(y, u, env, p):
    """``ẏ`` of the augmented state: Eq. 1 for ``s`` (with the true f) and the hidden dynamics."""
    return _derivative_and_f(y, u, env, p)[0]


def _finalize(y, p):
    """Project back onto the state's domain: unit q, integrators inside their stops, azimuth mod 2π."""
    h = y.hidden
    return VehicleState(
        s=dynamics.renormalize(y.s),
        hidden=h.replace(
            governor_int=jnp.clip(h.governor_int, 0.0, 1.0),
            gyro_int=jnp.clip(h.gyro_int, -p.tail_pitch_max, p.tail_pitch_max),
            rotor_azimuth=jnp.mod(h.rotor_azimuth, 2.0 * jnp.pi),
        ),
    )


def step(y, u, env, dt, p):
    """One RK4 step (:func:`helijax.dynamics.rk4_step`) of :func:`vehicle_derivative`, sticks held."""
    return _finalize(dynamics.rk4_step(lambda yy: vehicle_derivative(yy, u, env, p), y, dt), p)


_RK4_A = (0.0, 0.5, 0.5, 1.0)  # stage offsets of classical RK4
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)  # stage weights


def integrate_interval(y, u, env, dt, substeps, p):
    """``substeps`` classical RK4 steps over ``dt`` with sticks held; also f at the start.

    Numerically the same scheme as :func:`step` repeated, written as one loop over all
    ``4 · substeps`` stages so that XLA compiles the vehicle derivative once, not four
    times (compile time dominates the tests otherwise). Returns ``(y(t + dt), f(t))``.
    """
    h = dt / substeps
    a, b = jnp.asarray(_RK4_A, y.s.dtype), jnp.asarray(_RK4_B, y.s.dtype)
    zeros = jax.tree.map(jnp.zeros_like, y)

    def body(i, c):
        y_sub, k_prev, acc, f0 = c
        stage = i % 4
        y_in = jax.tree.map(lambda x, k: x + a[stage] * h * k, y_sub, k_prev)
        k, f = _derivative_and_f(y_in, u, env, p)
        acc = jax.tree.map(lambda s_, k_: s_ + b[stage] * k_, acc, k)
        f0 = jnp.where(i == 0, f, f0)
        done = stage == 3
        y_end = _finalize(jax.tree.map(lambda x, s_: x + h * s_, y_sub, acc), p)
        pick = lambda new, old: jnp.where(done, new, old)  # noqa: E731
        y_sub = jax.tree.map(pick, y_end, y_sub)
        acc = jax.tree.map(lambda z, s_: jnp.where(done, z, s_), zeros, acc)
        return y_sub, k, acc, f0

    y_next, _, _, f0 = jax.lax.fori_loop(0, 4 * substeps, body, (y, zeros, zeros, jnp.zeros(6, y.s.dtype)))
    return y_next, f0


def hidden_dict(h):
    """:class:`Hidden` as a name -> ``[..., k]`` dict (scalars get a trailing axis of 1)."""
    out = {}
    for name in HIDDEN_UNITS:
        a = getattr(h, name)
        out[name] = a if name in ("servo", "flapping") else a[..., None]
    return out


def trim_hidden(thrust_n, azimuth, p):
    """Approximate hover trim of the hidden states for thrust ``thrust_n`` [N] (negative: inverted).

    Closed-form momentum theory at nominal rpm; used to start each part close to
    equilibrium before the warm-up lets every state settle into the maneuver.
    """
    omega = p.omega_nom
    ct = thrust_n / (p.rho * p.disc_area * (omega * p.radius) ** 2)
    lam_i = jnp.sign(ct) * jnp.sqrt(jnp.abs(ct) / 2.0)
    theta0 = 3.0 * (2.0 * ct / (p.lift_slope * p.solidity) + 0.5 * lam_i)
    q_mr = rotor.torque(ct, lam_i, 0.0, 0.0, omega, p)
    tip = omega * p.tail_gear * p.tail_radius
    c_tr = q_mr / p.tail_arm / (p.rho * jnp.pi * p.tail_radius**2 * tip**2)
    x = jnp.sqrt(jnp.abs(c_tr) / 2.0)
    k = 0.5 * p.tail_lift_slope * p.tail_solidity
    pitch = jnp.clip(3.0 * (c_tr / k + 0.5 * x), -p.tail_pitch_max, p.tail_pitch_max)
    _, q_tr = tail.tail_thrust_torque(pitch, 0.0, omega, p)
    power = (q_mr + p.tail_gear * q_tr) * omega
    z = jnp.zeros_like(ct)
    return Hidden(
        servo=jnp.stack([z, z, jnp.clip(theta0 / p.collective_max, -1.0, 1.0)]),
        tail_pitch=pitch, flapping=jnp.stack([z, z]), inflow=lam_i, rotor_speed=z + omega,
        engine_power=power, governor_int=jnp.clip(power / p.engine_power_max, 0.0, 1.0), gyro_int=pitch,
        rotor_azimuth=z + azimuth,
    )
