"""Tail rotor and the heading-hold yaw gyro (GY611 class).

The pilot's rudder stick u₃ is a yaw-rate set-point ``u₃ · gyro_rate_max``; the
gyro's PI loop (its integrator is a hidden state: it remembers the tail pitch
that trims the main-rotor torque) drives the tail servo. So u₃ behaves like a
first-order yaw-rate command, not a torque — the paper's remark on u̇₃ (Sec. III).

Tail thrust is positive to the *left* (−y), balancing the reaction torque of a
rotor turning clockwise seen from above; it yaws the nose right (+r).
"""

from __future__ import annotations

import jax.numpy as jnp


def gyro_command(r_set, r, gyro_int, p):
    """Tail pitch demand [rad] from the gyro's PI law on the yaw-rate error."""
    return jnp.clip(gyro_int + p.gyro_kp * (r_set - r), -p.tail_pitch_max, p.tail_pitch_max)


def gyro_int_derivative(r_set, r, gyro_int, p):
    """Heading-hold integrator rate; frozen at the pitch stops (anti-wind-up)."""
    rate = p.gyro_ki * (r_set - r)
    stuck = ((gyro_int >= p.tail_pitch_max) & (rate > 0)) | ((gyro_int <= -p.tail_pitch_max) & (rate < 0))
    return jnp.where(stuck, 0.0, rate)


def tail_thrust_torque(pitch, axial_speed, omega_main, p):
    """Tail thrust [N] (+ left) and tail shaft torque [N m] with quasi-steady momentum inflow.

    ``axial_speed`` is the hub's speed along the thrust axis (+ left) [m/s]; moving
    into the thrust direction lowers the blade angle of attack (yaw damping).
    Blade element C_T = k (θ/3 − λ/2), k = aσ/2, with hover inflow λ_i = sgn √(|C_T|/2)
    solved in closed form; the axial flow enters as an equivalent pitch change.
    """
    tip = omega_main * p.tail_gear * p.tail_radius
    k = 0.5 * p.tail_lift_slope * p.tail_solidity
    theta_eff = pitch - 1.5 * axial_speed / tip
    s = jnp.sign(theta_eff)
    # 2x² + (k/2) x − kθ/3 = 0 for x = √(|C_T|/2), θ = |θ_eff|
    x = (-0.5 * k + jnp.sqrt(0.25 * k**2 + 8.0 * k * jnp.abs(theta_eff) / 3.0)) / 4.0
    ct = s * 2.0 * x**2
    rho_a_v2 = p.rho * jnp.pi * p.tail_radius**2 * tip**2
    cq = jnp.abs(ct) * x + p.tail_solidity * p.cd0 / 8.0
    return ct * rho_a_v2, cq * rho_a_v2 * p.tail_radius


def tail_hub_axial_speed(v_air, w, p):
    """Speed of the tail hub along +thrust (−y): −(v − r l_tr + p h_tr) [m/s]."""
    return -(v_air[1] - w[2] * p.tail_arm + w[0] * p.tail_height)


def tail_forces_moments(t_tr, p):
    """Body force [N] and moment [N m] of tail thrust at (−l_tr, 0, −h_tr)."""
    force = jnp.stack([jnp.zeros_like(t_tr), -t_tr, jnp.zeros_like(t_tr)])
    moment = jnp.stack([-p.tail_height * t_tr, jnp.zeros_like(t_tr), p.tail_arm * t_tr])
    return force, moment
