"""Main rotor: blade-element/momentum thrust, Pitt–Peters dynamic inflow, flapping, torque.

Conventions: body axes x forward, y right, z down. Thrust ``T`` acts along −z
(``T < 0`` is inverted thrust, negative collective). ``v_air`` is the body's
velocity relative to the air (gusts removed). Non-dimensional quantities use the
tip speed ΩR: advance ratio μ, axial ratio μ_z = w/ΩR (+ descending), induced
inflow λ_i (+ down through the disc for positive thrust), total λ = λ_i − μ_z.
"""

from __future__ import annotations

import jax.numpy as jnp

THREE_PI_OVER_8 = 3.0 * jnp.pi / 8.0  # inverse Pitt–Peters apparent-mass term, 8/(3π)


def advance_ratios(v_air, omega, p):
    """``(μ, μ_x, μ_y, μ_z)`` of the air-relative body velocity at rotor speed ``omega``."""
    tip = omega * p.radius
    mu_x, mu_y, mu_z = v_air[0] / tip, v_air[1] / tip, v_air[2] / tip
    # The tiny floor keeps the derivative finite in exact hover (used by the trim's Newton solve).
    return jnp.sqrt(mu_x**2 + mu_y**2 + 1e-12), mu_x, mu_y, mu_z


def thrust_coefficient(theta0, lam_i, mu, mu_z, p):
    """Blade-element C_T = aσ/2 [θ0 (1/3 + μ²/2) − λ/2] with a soft stall limit [J].

    The limit (tanh at ``ct_sigma_max``·σ) models blade stall at full collective.
    """
    ct = 0.5 * p.lift_slope * p.solidity * (theta0 * (1.0 / 3.0 + 0.5 * mu**2) - 0.5 * (lam_i - mu_z))
    ct_max = p.ct_sigma_max * p.solidity
    return ct_max * jnp.tanh(ct / ct_max)


def inflow_derivative(lam_i, ct, mu, mu_z, omega, p):
    """Pitt–Peters uniform dynamic inflow: (8/3π) λ̇_i/Ω = C_T − 2 λ_i V_T [J].

    At equilibrium this is momentum theory, C_T = 2 λ_i √(μ² + λ²); the inflow
    lags changes of collective, climb rate and rotor speed by tens of ms.
    """
    lam = lam_i - mu_z
    v_t = jnp.sqrt(mu**2 + lam**2 + p.inflow_floor**2)
    return THREE_PI_OVER_8 * omega * (ct - 2.0 * lam_i * v_t)


def thrust(ct, omega, p):
    """Thrust [N] from C_T at rotor speed ``omega`` (∝ Ω², so rpm droop costs thrust)."""
    return ct * p.rho * p.disc_area * (omega * p.radius) ** 2


def torque(ct, lam_i, mu, mu_z, omega, p):
    """Shaft torque [N m]: induced + climb power C_T λ plus profile power σ C_D0/8 (1 + K μ²) [G, J].

    In descent (λ < 0) the induced term is negative: the air drives the rotor (autorotation).
    """
    cq = ct * (lam_i - mu_z) + p.solidity * p.cd0 / 8.0 * (1.0 + p.profile_mu_factor * mu**2)
    return cq * p.rho * p.disc_area * (omega * p.radius) ** 2 * p.radius


def flapping_derivative(a1, b1, pq, theta_cyc, theta0, lam, mu_xy, omega, p):
    """Tip-path-plane tilt with the flybar-damped first-order lag of [G].

    ``ȧ1 = −q − a1/τ + (A θ_lon + ∂a1/∂μ μ_x)/τ``, ``ḃ1 = −p − b1/τ + (B θ_lat − ∂a1/∂μ μ_y)/τ``,
    ``∂a1/∂μ = 2 K_μ (4θ0/3 − λ)`` (blow-back: the disc tilts away from the relative wind).
    ``a1 > 0`` tilts the disc aft (nose-up moment), ``b1 > 0`` to the right (roll right).
    """
    tau = p.flap_tau(omega)
    da_dmu = 2.0 * p.blowback_k * (4.0 * theta0 / 3.0 - lam)
    a1_dot = -pq[1] + (-a1 + p.cyclic_gain_lon * theta_cyc[1] + da_dmu * mu_xy[0]) / tau
    b1_dot = -pq[0] + (-b1 + p.cyclic_gain_lat * theta_cyc[0] - da_dmu * mu_xy[1]) / tau
    return a1_dot, b1_dot


def forces_moments(thrust_n, a1, b1, p):
    """Body force [N] and moment [N m] of the tilted thrust and hub spring (small tilt) [G]."""
    force = jnp.stack([-thrust_n * a1, thrust_n * b1, -thrust_n])
    k = p.hub_stiffness + thrust_n * p.hub_height  # spring + thrust-vector tilt about the CG
    moment = jnp.stack([k * b1, k * a1, jnp.zeros_like(a1)])
    return force, moment
