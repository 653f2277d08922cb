"""Two-stroke engine with throttle lag and a GV1-class PI rpm governor; rotor-speed dynamics.

The governor cannot hold rpm instantly: under a collective step the load rises
within the inflow lag, the engine answers after ``engine_tau`` and the PI loop
after a few tenths of a second, so rpm (and thrust ∝ Ω²) droops for a while — a
hidden state that a model of the current sample alone cannot see.
"""

from __future__ import annotations

import jax.numpy as jnp


def governor_throttle(omega, gov_int, p):
    """Throttle in [0, 1] from the PI governor on the relative rpm error."""
    err = (p.omega_nom - omega) / p.omega_nom
    return jnp.clip(gov_int + p.governor_kp * err, 0.0, 1.0)


def governor_int_derivative(omega, gov_int, p):
    """Integrator rate, frozen while it sits at a throttle stop (anti-wind-up)."""
    rate = p.governor_ki * (p.omega_nom - omega) / p.omega_nom
    stuck = ((gov_int >= 1.0) & (rate > 0)) | ((gov_int <= 0.0) & (rate < 0))
    return jnp.where(stuck, 0.0, rate)


def engine_power_derivative(power, throttle, omega, p):
    """First-order lag of shaft power towards throttle × available power (∝ engine speed) [W/s]."""
    available = p.engine_power_max * throttle * jnp.clip(omega / p.omega_nom, 0.0, 1.2)
    return (available - power) / p.engine_tau


def engine_torque(power, omega):
    """Engine torque at the main-rotor shaft [N m] (the gear ratio is folded into Ω)."""
    return power / jnp.maximum(omega, 1.0)


def rotor_speed_derivative(q_engine, q_main, q_tail, p):
    """``I Ω̇ = Q_e − Q_mr − n_tr Q_tr`` (the tail torque reflected through its gearing) [G]."""
    return (q_engine - q_main - p.tail_gear * q_tail) / p.rotor_inertia
