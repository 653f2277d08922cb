"""The plant adapter: the embedded simulator as the vehicle a controller flies, one control interval at a time.

This is the only place MPC touches the simulator's physics and sensors (``helijax.sim.vehicle``,
``aero``, ``analysis``, ``sensors``, ``estimator``, ``pilot``), so re-pointing MPC at an
upgraded simulator means editing this file alone. The plant is the *true* simulator: Eq. 1
rigid body plus every hidden state (servos, flapping, inflow, rpm, gyro), Ornstein–Uhlenbeck
gusts and rotor vibration, *and* the data generator's measurement chain: the simulated IMU,
vision and magnetometer feed the onboard error-state EKF (:mod:`helijax.sim.estimator`)
every 10 ms, exactly as in ``helijax.sim.generate``. The controller never reads
:class:`Plant` directly; it gets :func:`observe`, the EKF's causal estimate of
``s = [r q v ω]`` (what the pilot of the data flies on), except the ideal controller of
:class:`SimulatorDynamics`, which is also handed the true hidden states and gust on purpose
(an oracle, labelled as such in every table). Tracking is scored on :func:`truth`.

One control interval (``1 / rate`` of the model, 20 ms at 50 Hz) is ``intervals``
simulator intervals (10 ms, the simulator's log rate, so gusts and the filter update
exactly as in the data), each integrated on the data generator's IMU-aligned RK4 grid
(:func:`helijax.sim.sensors.step_sizes`: four steps ending on the 1000/3 Hz IMU clock),
sticks held.

Axis legend: T horizon steps, C = 4 sticks, I plant intervals per control step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from helijax import dynamics, rotations
from helijax.sim import aero, analysis, estimator, generate, pilot, sensors, vehicle
from helijax.sim.params import SensorParams, VehicleParams

LOG_DT = 0.01  # s, the simulator's log interval: the sensor grid and the filter need exactly this


@struct.dataclass
class Onboard:
    """The onboard measurement chain between two log intervals (as ``helijax.sim.generate`` carries it)."""

    imu: sensors.ImuState  # biases, dropout and vision-view processes
    x: estimator.Nominal  # the EKF's nominal state
    cov: jnp.ndarray  # [15, 15] its error covariance
    last: jnp.ndarray  # [6] last received gyro and accelerometer sample (held through dropouts)
    vision_phase: jnp.ndarray  # [] int, vision is due at log intervals n with (n + phase) % period == 0


@struct.dataclass
class Plant:
    """The simulated vehicle between two control steps (everything the real helicopter would hide, too)."""

    y: vehicle.VehicleState  # Eq. 1 state s [13] and the hidden states
    wind: jnp.ndarray  # [3] m/s, world NED gust velocity now
    vib_phases: jnp.ndarray  # [3] rad, rotor-imbalance phases of this flight (fixed)
    wake: jnp.ndarray  # [] unit-variance wake fluctuation now (vehicle.Environment.wake)
    onboard: Onboard  # sensors and the EKF
    n: jnp.ndarray  # [] int, log intervals flown (the IMU grid repeats every 3)


@dataclasses.dataclass(frozen=True)
class PlantTiming:
    """How one control interval is simulated (static: it shapes the compiled loop)."""

    control_dt: float  # s, the controller's interval (the model's sample interval)
    intervals: int  # simulator log intervals (10 ms) per control interval (gust and filter updates)
    substeps: int = sensors.STEPS_PER_INTERVAL  # RK4 steps per interval (the ideal model's own grid: equal steps)

    @property
    def interval_dt(self) -> float:
        return self.control_dt / self.intervals


def timing(control_rate_hz: float) -> PlantTiming:
    """The plant's 10 ms log intervals inside one control interval (the control rate must divide 100 Hz)."""
    ratio = 1.0 / (LOG_DT * control_rate_hz)
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(f"the plant's 100 Hz log rate is not a whole multiple of the control rate "
                         f"{control_rate_hz} Hz")
    return PlantTiming(control_dt=1.0 / control_rate_hz, intervals=int(round(ratio)))


def vehicle_params(gust_sigma_m_s=None) -> VehicleParams:
    """The simulator's vehicle, with the gust σ [m/s] overridden when given."""
    vp = VehicleParams()
    return vp if gust_sigma_m_s is None else vp.replace(gust_sigma=gust_sigma_m_s)


def sensor_params() -> SensorParams:
    """The measurement chain of the data (the n9's Stanford-like sensors)."""
    return SensorParams()


def _onboard_start(key, s0, sp: SensorParams) -> Onboard:
    """The filter handed the start state (as the data generator's ground initialisation), IMU errors drawn."""
    k_imu, k_vis = jax.random.split(key)
    r0, q0, v0, _ = dynamics.split_state(s0)
    x0, cov0 = estimator.initial(r0, q0, rotations.rotate(q0, v0), sp)
    last0 = jnp.concatenate([s0[10:13], -dynamics.gravity_body(q0)])
    return Onboard(imu=sensors.imu_init(k_imu, sp), x=x0, cov=cov0, last=last0,
                   vision_phase=jax.random.randint(k_vis, (), 0, sp.vision_period))


def _plant(y, wind, vib_phases, key, sp):
    return Plant(y=y, wind=wind, vib_phases=vib_phases, wake=jnp.zeros(()), onboard=_onboard_start(key, y.s, sp),
                 n=jnp.zeros((), jnp.int32))


@jax.jit
def hover_trim(vp: VehicleParams):
    """Exact hover trim in still air (:func:`helijax.sim.analysis.hover_trim`): ``(plant, u_trim [4], roll [rad])``.

    The trim roll (≈ 9° left-skid-low, from the tail rotor's side force) is the
    hold task's reference attitude. The plant is the trim itself (calm air, zero
    vibration phases, a filter started on the truth).
    """
    y, u, _ = analysis.hover_trim(vp)
    roll, _, _ = rotations.to_euler(y.s[3:7])
    return _plant(y, jnp.zeros(3), jnp.zeros(3), jax.random.PRNGKey(0), sensor_params()), u, roll


def quiet(vp: VehicleParams) -> VehicleParams:
    """``vp`` without gusts and vibration (the trim check)."""
    return analysis.quiet(vp)


def start(y0: vehicle.VehicleState, key, vp: VehicleParams, gust_scale=1.0) -> Plant:
    """A plant in state ``y0`` (rigid body and hidden states), its gust, vibration and sensor errors drawn from ``key``.

    The initial gust is stationary (``gust_scale`` × σ per axis); the filter starts on
    the true state with the generator's initial uncertainty.
    """
    k_vib, k_wind, k_sensor = jax.random.split(key, 3)
    phases = jax.random.uniform(k_vib, (3,), maxval=2.0 * jnp.pi)
    wind = gust_scale * vp.gust_sigma * jax.random.normal(k_wind, (3,))
    return _plant(y0, wind, phases, k_sensor, sensor_params())


def substeps(tm: PlantTiming) -> tuple[float, ...]:
    """Equal RK4 step sizes of one interval of ``tm`` (the ideal controller's model grid)."""
    return (tm.interval_dt / tm.substeps,) * tm.substeps


def noise_shapes(intervals: int) -> dict:
    """Per-control-step standard normals / uniforms of the plant: gust (3) and wake (1), and the sensors'."""
    return {"env": (intervals, 4), **sensors.noise_shapes(intervals)}


def draw_noise(key, steps: int, intervals: int) -> dict:
    """Every random draw of ``steps`` control steps: arrays ``[steps, intervals, ...]``."""
    k_env, k_sensor = jax.random.split(key)
    out = {k: v.reshape(steps, intervals, *v.shape[1:]) for k, v in sensors.draw_noise(k_sensor,
                                                                                       steps * intervals).items()}
    out["env"] = jax.random.normal(k_env, (steps, intervals, 4))
    return out


_GRID_H = jnp.asarray(sensors.IMU_PATTERN_MS * 1e-3, jnp.float32)  # [3, 4] s, RK4 steps of interval n (n mod 3)
_GRID_FLAG = jnp.asarray(sensors.IMU_PATTERN_FLAG)  # [3, 4] IMU instants


def _onboard_step(ob: Onboard, y_next, samples, h_S, flag_S, n, sn, vp, sp):
    """Sensors of one log interval and the EKF's predict + aid (``helijax.sim.generate._log_step``, measured)."""
    imu, gyro, accel, valid = sensors.measure_interval(ob.imu, samples, h_S, flag_S, sn, vp, sp, LOG_DT)
    g_h, a_h, last = estimator.hold_samples(ob.last, gyro, accel, valid)
    x_p, cov_p, _ = estimator.predict(ob.x, ob.cov, g_h, a_h, h_S, LOG_DT, sp)
    r_next, q_next, _, _ = dynamics.split_state(y_next.s)
    due = (n + ob.vision_phase) % sp.vision_period == 0
    vision, vision_ok, mag = sensors.aiding(r_next, q_next, imu.in_view, due, sn["vision"], sn["mag"], sp)
    x_f, cov_f = estimator.aid(x_p, cov_p, vision, vision_ok, mag, sp)
    return ob.replace(imu=imu, x=x_f, cov=cov_f, last=last)


def step(plant: Plant, u_C, noise, vp: VehicleParams, tm: PlantTiming, gust_scale=1.0) -> Plant:
    """Fly one control interval with sticks ``u_C`` held: ``I`` log intervals, gusts, wake, sensors and filter
    stepped after each, as the data generator steps them (``helijax.sim.generate``).

    ``noise``: :func:`draw_noise`'s draws of this control step (leaves ``[I, ...]``);
    ``gust_scale`` × the gust normals is exactly a gust σ that many times larger
    (the AR(1) is linear).
    """
    decay = jnp.exp(-LOG_DT * vp.omega_nom / (2.0 * jnp.pi * vp.wake_revs))
    sp = sensor_params()

    def interval(carry, nz):
        y, wind, wake, ob, n = carry
        env = vehicle.Environment(wind=wind, vib_phases=plant.vib_phases, wake=wake)
        h_S, flag_S = _GRID_H[n % 3], _GRID_FLAG[n % 3]
        y_next, _, samples = vehicle.integrate_interval(y, u_C, env, h_S, vp)
        ob = _onboard_step(ob, y_next, samples, h_S, flag_S, n, {k: v for k, v in nz.items() if k != "env"}, vp, sp)
        wind = aero.gust_step(wind, gust_scale * nz["env"][:3], LOG_DT, vp)
        return (y_next, wind, decay * wake + jnp.sqrt(1.0 - decay**2) * nz["env"][3], ob, n + 1), None

    (y, wind, wake, ob, n), _ = jax.lax.scan(interval, (plant.y, plant.wind, plant.wake, plant.onboard, plant.n),
                                             noise)
    return plant.replace(y=y, wind=wind, wake=wake, onboard=ob, n=n)


def observe(plant: Plant):
    """What the controller sees: the onboard EKF's estimate of ``s = [r q v ω]`` [13].

    As the data generator's pilot reads it: filter position, attitude and body
    velocity, and the latest received gyro sample less the estimated bias.
    """
    x = plant.onboard.x
    return dynamics.join_state(x.p, x.q, rotations.rotate_inverse(x.q, x.v), plant.onboard.last[:3] - x.bg)


def truth(plant: Plant):
    """The true state ``s = [r q v ω]`` [13]: what tracking is scored on and the envelope checks."""
    return plant.y.s


def rotor_speed_ratio(plant: Plant, vp: VehicleParams):
    """Rotor speed over nominal (the envelope reads it; no controller does)."""
    return plant.y.hidden.rotor_speed / vp.omega_nom


# ----------------------------------------------------------------------------- the ideal controller's model


@struct.dataclass
class SimulatorDynamics:
    """The simulator as the controller's model: the ideal controller (an oracle, not a deployable one).

    Its context is the plant's *true* hidden states and current gust, copied in
    at every control step; over the horizon the gust is held at its current
    value (future gusts are unknown) and vibration is left out (zero amplitude),
    so the only model error left is the gusts' change and the vibration.
    """

    vp: VehicleParams  # the vehicle, vibration switched off
    tm: PlantTiming = struct.field(pytree_node=False)

    def init_context(self, s, u_trim_C, plant0: Plant):
        """The plant's true hidden states and gust (the oracle's privilege)."""
        del s, u_trim_C
        return (plant0.y.hidden, plant0.wind, plant0.wake)

    def observe(self, ctx, s, u_C, plant_next: Plant):
        del ctx, s, u_C
        return (plant_next.y.hidden, plant_next.wind, plant_next.wake)

    def rollout(self, ctx, s, u_TxC):
        """States ``[T, 13]`` after each of the controls ``u_TxC`` (the first acts from now)."""
        hidden, wind, wake = ctx
        env = vehicle.Environment(wind=wind, vib_phases=jnp.zeros(3), wake=wake)
        hs = substeps(self.tm)

        def body(y, u):
            y = jax.lax.fori_loop(0, self.tm.intervals,
                                  lambda _, yy: vehicle.integrate_interval(yy, u, env, hs, self.vp)[0], y)
            return y, y.s

        _, s_TxS = jax.lax.scan(body, vehicle.VehicleState(s=s, hidden=hidden), u_TxC)
        return s_TxS


def simulator_dynamics(control_dt: float, substeps: int) -> SimulatorDynamics:
    """The ideal controller's model for plants on :func:`vehicle_params`: vibration off, and each control
    interval one RK4 stretch of ``substeps`` steps (coarser than the plant's, the same equations).

    The servo deadbands and linkage backlash are left out of this model (the plant
    keeps them): inside a band the state does not depend on the sticks, so the
    gradient that gradient shooting follows is zero there and the plan stalls.
    """
    vp = VehicleParams()
    return SimulatorDynamics(vp=vp.replace(vib_force=0.0, vib_force_2rev=0.0, vib_moment=0.0, servo_deadband=0.0,
                                           linkage_backlash=0.0, tail_deadband=0.0, tail_backlash=0.0),
                             tm=PlantTiming(control_dt=control_dt, intervals=1, substeps=substeps))


def thrust_for(q, acc_world, vp: VehicleParams):
    """Rotor thrust [N] along −z body that gives the world acceleration ``acc_world`` at attitude ``q``."""
    f_world = acc_world - jnp.array([0.0, 0.0, dynamics.GRAVITY])
    z_body = rotations.rotate(q, jnp.array([0.0, 0.0, 1.0]))
    return -vp.mass * jnp.dot(f_world, z_body)


# ----------------------------------------------------------------------------- flyable references


def pilot_flight(ref_N, vp: VehicleParams, pp=None):
    """The data generator's pilot flying the maneuver reference ``ref_N`` (100 Hz) in calm air, on the true state.

    Starts on the reference with hidden states near trim (as a data part does) and
    flies every sample of ``ref_N`` (the caller puts a warm-up first). No stick
    noise, gusts or vibration: the result is a smooth trajectory the vehicle has
    *actually flown* — position, velocity, attitude, rates and hidden states
    consistent with the dynamics — which is what makes it a fair reference for a
    tracking controller. Returns ``(states [N, 13], hidden [N], sticks [N, 4])``.
    """
    pp = pilot.PilotParams() if pp is None else pp
    vq = analysis.quiet(vp)
    ref0 = jax.tree.map(lambda a: a[0], ref_N)
    f_world = ref0.acc - jnp.array([0.0, 0.0, dynamics.GRAVITY])
    q0 = pilot.attitude_target(ref0, f_world)
    s0 = dynamics.join_state(ref0.pos, q0, rotations.rotate_inverse(q0, ref0.vel), jnp.zeros(3))
    hidden0 = vehicle.trim_hidden(thrust_for(q0, ref0.acc, vq), 0.0, vq)
    y0 = vehicle.VehicleState(s=s0, hidden=hidden0)
    pc0 = (jnp.stack([hidden0.servo[0], hidden0.servo[1], 0.0, hidden0.servo[2]]), jnp.zeros(4), jnp.zeros(()))
    env = vehicle.Environment(wind=jnp.zeros(3), vib_phases=jnp.zeros(3), wake=jnp.zeros(()))
    n = ref_N.pos.shape[0]

    def body(carry, xs):
        y, pc = carry
        ref, k = xs
        u, pc = pilot.pilot_step(ref, y.s, pc, jnp.zeros(4), LOG_DT, pp, vq)
        y_next, _, _ = vehicle.integrate_interval(y, u, env, _GRID_H[k % 3], vq)
        return (y_next, pc), (y.s, y.hidden, u)

    _, (s_N, h_N, u_N) = jax.lax.scan(body, (y0, pc0), (ref_N, jnp.arange(n)))
    return s_N, h_N, u_N


def departed(s_N, hidden_N, vp: VehicleParams):
    """True where a flown reference left controlled flight (the data generator's ``ENVELOPE``; NaN included)."""
    env = generate.ENVELOPE
    _, _, v, w = dynamics.split_state(s_N)
    omega = hidden_N.rotor_speed / vp.omega_nom
    lo, hi = env["rotor_speed_range"]
    bad = (jnp.any(jnp.linalg.norm(v, axis=-1) > env["speed_max_m_s"])
           | jnp.any(jnp.linalg.norm(w, axis=-1) > env["rate_max_rad_s"]) | jnp.any((omega < lo) | (omega > hi))
           | jnp.any(-s_N[:, 2] - vp.skid_height < env["ground_clearance_m"]))
    return bad | ~jnp.all(jnp.isfinite(s_N))
