"""Vehicle physics of the simulator: trim, step-response time constants, hidden states matter."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import dynamics, rotations
from helijax.sim import VehicleParams, analysis, true_accelerations, vehicle

DT = 0.001  # s, 1 kHz sampling of the open-loop responses (time constants of 20-110 ms)
N = 800  # samples, 0.8 s; one length for every response so open_loop compiles once
f_at = jax.jit(true_accelerations)


@pytest.fixture(scope="module")
def params():
    return analysis.quiet(VehicleParams())


@pytest.fixture(scope="module")
def trim(params):
    return analysis.hover_trim(params)


def _step(trim, params, channel, size):
    y, u, _ = trim
    u_N = jnp.broadcast_to(u, (N, 4)).at[:, channel].add(size)
    return [np.asarray(a) if not hasattr(a, "servo") else a for a in analysis.open_loop(y, u_N, params)]


RISE = 1.0 - np.exp(-1.0)  # 63 % of the final value: one time constant of a first-order lag


def _rise_time(x, frac=RISE):
    """First time [s] the response ``x`` (from x[0]) reaches ``frac`` of its final value."""
    x = (x - x[0]) / (x[-1] - x[0])
    return np.argmax(x >= frac) * DT


def _mean_delay(x):
    """∫(1 − x/x∞) dt of a step response: the sum of the time constants of first-order lags in series."""
    x = (x - x[0]) / (x[-1] - x[0])
    return float(np.sum(1.0 - x) * DT)


def test_hover_trim_exists_at_plausible_sticks(trim, params):
    y, u, res = trim
    assert np.max(np.abs(np.asarray(res))) < 1e-3  # all derivatives vanish: a true equilibrium
    u = np.asarray(u)
    assert 0.1 < u[3] < 0.5, f"hover collective {u[3]:.2f} (stick units) is implausible"
    assert np.all(np.abs(u[:2]) < 0.1) and u[2] == 0.0  # cyclic near centre; the gyro trims the tail
    roll, pitch, _ = (float(a) for a in rotations.to_euler(y.s[3:7]))
    assert 0.0 < roll < np.radians(12.0) and abs(pitch) < np.radians(3.0)  # tail-rotor thrust tilts left-skid-low
    assert 0.5 * params.engine_power_max < float(y.hidden.engine_power) < 0.8 * params.engine_power_max
    # f balances gravity exactly: f_v = −C12ᵀ g, f_ω = 0 (Eq. 1 with v = ω = 0)
    f = np.asarray(f_at(y.s, y.hidden, u, params))
    np.testing.assert_allclose(f[:3], -np.asarray(dynamics.gravity_body(y.s[3:7])), atol=1e-3)
    np.testing.assert_allclose(f[3:], 0.0, atol=1e-3)


def test_servo_lag_matches_configured_time_constant(trim, params):
    _, h, _ = _step(trim, params, 0, 0.1)
    tau = _rise_time(np.asarray(h.servo[:, 0]))
    assert abs(tau - params.servo_tau) < 0.1 * params.servo_tau + DT


def test_servo_slew_limit(trim, params):
    _, h, _ = _step(trim, params, 3, 0.7)  # 0.7 / 30 ms = 23/s demanded > 9.5/s limit
    slope = np.max(np.diff(np.asarray(h.servo[:, 2]))) / DT
    assert slope == pytest.approx(params.servo_rate, rel=0.02)


def test_flapping_lag_matches_configured_time_constant(trim, params):
    # Freeze the body (huge inertia) so the tip-path plane is a pure first-order lag behind the servo.
    stiff = params.replace(ixx=1e6, iyy=1e6)
    _, h, _ = _step(trim, stiff, 0, 0.1)
    tau_f = _mean_delay(np.asarray(h.flapping[:, 1])) - _mean_delay(np.asarray(h.servo[:, 0]))
    want = float(params.flap_tau(params.omega_nom))
    assert abs(tau_f - want) < 0.1 * want, f"measured {tau_f * 1e3:.0f} ms, configured {want * 1e3:.0f} ms"


def test_gyro_makes_rudder_a_first_order_yaw_rate_command(trim, params):
    y, _, _ = trim
    s, _, f = _step(trim, params, 2, 0.1)  # set-point 0.1 · 10 rad/s = 1 rad/s
    r = s[:, 12]
    r_set = 0.1 * params.gyro_rate_max
    tau = analysis.yaw_rate_time_constant(params, y.hidden.tail_pitch) + params.tail_servo_tau
    assert abs(_rise_time(np.concatenate([r, [r_set]])) - tau) < 0.35 * tau
    assert abs(r[-1] - r_set) < 0.1 * r_set  # heading hold: the integrator removes the offset
    # Like a first-order system: yaw acceleration peaks at once, then decays (not a torque step).
    assert np.argmax(f[:, 5]) * DT < 2 * tau and f[-1, 5] < 0.2 * f[:, 5].max()


def test_hidden_states_change_f(trim, params):
    y, u, _ = trim
    f0 = np.asarray(f_at(y.s, y.hidden, u, params))
    h = y.hidden
    droop = np.asarray(f_at(y.s, h.replace(rotor_speed=0.9 * h.rotor_speed), u, params))
    inflow = np.asarray(f_at(y.s, h.replace(inflow=1.3 * h.inflow), u, params))
    flap = np.asarray(f_at(y.s, h.replace(flapping=h.flapping + 0.02), u, params))
    assert droop[2] - f0[2] > 1.5  # 10 % rpm droop costs ~19 % thrust (∝ Ω²): > 1.5 m/s² less lift
    assert inflow[2] - f0[2] > 1.0  # more inflow, lower blade angle of attack, less thrust
    assert np.min(np.abs(flap[3:5] - f0[3:5])) > 3.0  # tilted disc: roll and pitch acceleration
    # The gyro integrator reaches f through the tail servo within tens of ms.
    u_N = jnp.broadcast_to(u, (N, 4))
    _, _, fa = analysis.open_loop(y, u_N, params)
    _, _, fb = analysis.open_loop(y.replace(hidden=h.replace(gyro_int=h.gyro_int + 0.05)), u_N, params)
    assert abs(float(fb[50, 5] - fa[50, 5])) > 5.0  # 50 ms later


def test_staged_rk4_equals_dynamics_rk4_step(trim, params):
    """integrate_interval (one loop over RK4 stages) is the classical scheme of dynamics.rk4_step."""
    y, u, _ = trim
    y = y.replace(s=y.s.at[7:13].set(jnp.array([3.0, -1.0, 0.5, 0.4, -0.3, 0.8])))  # off trim
    u = u + jnp.array([0.2, -0.1, 0.3, 0.1])
    env = vehicle.Environment(wind=jnp.array([1.0, -0.5, 0.3]), vib_phases=jnp.array([0.1, 0.2, 0.3]))
    loud = VehicleParams()  # with vibration: the azimuth state matters too
    staged, _ = jax.jit(lambda yy: vehicle.integrate_interval(yy, u, env, 0.005, 1, loud))(y)
    ref = jax.jit(lambda yy: vehicle.step(yy, u, env, 0.005, loud))(y)
    for a, b in zip(jax.tree.leaves(staged), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
