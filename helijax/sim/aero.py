"""Fuselage and stabiliser aerodynamics, turbulence gusts and rotor vibration.

Drag is quadratic with direction-dependent flat-plate areas (forward ≠ back,
up ≠ down) — the asymmetry the paper's β features are meant to catch (Sec. III).
"""

from __future__ import annotations

import jax.numpy as jnp


def _quad_drag(speed, area_pos, area_neg, rho):
    """−½ ρ S v|v| with the area chosen by the direction of motion [N]."""
    area = jnp.where(speed > 0, area_pos, area_neg)
    return -0.5 * rho * area * speed * jnp.abs(speed)


def fuselage_force(v_air, v_induced, p):
    """Fuselage drag [N], body axes, including rotor downwash on the fuselage at low speed.

    The downwash ``v_induced`` (= λ_i ΩR, + down) only reaches the fuselage when the
    wake is not swept back, weighted by v_i² / (v_i² + u_h²) [G].
    """
    u_h2 = v_air[0] ** 2 + v_air[1] ** 2
    wash = v_induced * v_induced**2 / (v_induced**2 + u_h2 + 1e-3)
    fx = _quad_drag(v_air[0], p.fus_area_fwd, p.fus_area_back, p.rho)
    fy = _quad_drag(v_air[1], p.fus_area_side, p.fus_area_side, p.rho)
    fz = _quad_drag(v_air[2] - wash, p.fus_area_down, p.fus_area_up, p.rho)
    return jnp.stack([fx, fy, fz])


def _plate_lift(area, along, normal, p):
    """Lift of a low-aspect-ratio surface normal to the local flow: −½ρ S a V_n √(V_a² + V_n²)."""
    return -0.5 * p.rho * area * p.plate_lift_slope * normal * jnp.sqrt(along**2 + normal**2 + 1e-6)


def stabiliser_forces_moments(v_air, w, p):
    """Horizontal stabiliser and vertical fin: force [N] and moment [N m] (pitch/yaw damping)."""
    w_ht = v_air[2] + w[1] * p.stab_arm  # local normal speed at (−l_ht, 0, 0)
    z_ht = _plate_lift(p.stab_area, v_air[0], w_ht, p)
    v_vf = v_air[1] - w[2] * p.fin_arm + w[0] * p.fin_height  # at (−l_vf, 0, −h_vf)
    y_vf = _plate_lift(p.fin_area, v_air[0], v_vf, p)
    force = jnp.stack([jnp.zeros_like(z_ht), y_vf, z_ht])
    moment = jnp.stack([p.fin_height * y_vf, p.stab_arm * z_ht, -p.fin_arm * y_vf])
    return force, moment


def gust_step(wind, noise, dt, p):
    """Exact AR(1) update of the coloured (Ornstein–Uhlenbeck) gust, world frame [m/s].

    ``noise`` is a standard normal ``[3]`` drawn by the caller from an explicit key.
    """
    a = jnp.exp(-dt / p.gust_tau)
    return a * wind + p.gust_sigma * jnp.sqrt(1.0 - a**2) * noise


def vibration(psi, omega, phases, p):
    """Rotor vibration at 1/rev (in-plane force, roll/pitch moment) and 2/rev (vertical).

    Returns body specific force [m/s²] and angular acceleration [rad/s²]; amplitudes
    scale with (Ω/Ω_nom)², phases are fixed per part (the head's imbalance).
    """
    s = (omega / p.omega_nom) ** 2
    fv = jnp.stack([
        p.vib_force * jnp.sin(psi + phases[0]),
        p.vib_force * jnp.cos(psi + phases[0]),
        p.vib_force_2rev * jnp.sin(2.0 * psi + phases[1]),
    ])
    fw = jnp.stack([
        p.vib_moment * jnp.sin(psi + phases[2]),
        p.vib_moment * jnp.cos(psi + phases[2]),
        jnp.zeros_like(psi),
    ])
    return s * fv, s * fw
