"""The plant adapter: the embedded simulator as the vehicle a controller flies, one control interval at a time.

This is the only place MPC touches the simulator's physics (``helijax.sim.vehicle``,
``aero``, ``analysis``), so re-pointing MPC at an upgraded simulator means
editing this file alone. The plant is the *true* simulator: Eq. 1 rigid body plus
every hidden state (servos, flapping, inflow, rpm, gyro), Ornstein–Uhlenbeck gusts
and rotor vibration. The controller never reads :class:`Plant` directly; it gets
:func:`observe` (the logged-style state ``s = [r q v ω]``), except the ideal
controller of :class:`SimulatorDynamics`, which is handed the hidden states on
purpose (an oracle, labelled as such in every table).

One control interval (``1 / rate`` of the model, 20 ms at 50 Hz) is
``intervals`` simulator intervals (10 ms, the simulator's log rate, so gusts
update exactly as in the data) of ``substeps`` RK4 steps each, sticks held.

Axis legend: T horizon steps, C = 4 sticks, I plant intervals per control step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from helijax import dynamics, rotations
from helijax.sim import aero, analysis, vehicle
from helijax.sim.params import VehicleParams


@struct.dataclass
class Plant:
    """The simulated vehicle between two control steps (everything the real helicopter would hide, too)."""

    y: vehicle.VehicleState  # Eq. 1 state s [13] and the hidden states
    wind: jnp.ndarray  # [3] m/s, world NED gust velocity now
    vib_phases: jnp.ndarray  # [3] rad, rotor-imbalance phases of this flight (fixed)
    wake: jnp.ndarray = 0.0  # [] unit-variance wake fluctuation now (vehicle.Environment.wake)


@dataclasses.dataclass(frozen=True)
class PlantTiming:
    """How one control interval is simulated (static: it shapes the compiled loop)."""

    control_dt: float  # s, the controller's interval (the model's sample interval)
    intervals: int  # simulator intervals per control interval (gust updates)
    substeps: int  # RK4 steps per simulator interval

    @property
    def interval_dt(self) -> float:
        return self.control_dt / self.intervals


def timing(control_rate_hz: float, plant_rate_hz: float, substeps: int) -> PlantTiming:
    """The plant's intervals inside one control interval; the plant rate must be a multiple of the control rate."""
    ratio = plant_rate_hz / control_rate_hz
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(f"plant rate {plant_rate_hz} Hz is not a whole multiple of the control rate "
                         f"{control_rate_hz} Hz")
    return PlantTiming(control_dt=1.0 / control_rate_hz, intervals=int(round(ratio)), substeps=int(substeps))


def vehicle_params(gust_sigma_m_s=None) -> VehicleParams:
    """The simulator's vehicle, with the gust σ [m/s] overridden when given."""
    vp = VehicleParams()
    return vp if gust_sigma_m_s is None else vp.replace(gust_sigma=gust_sigma_m_s)


@jax.jit
def hover_trim(vp: VehicleParams):
    """Exact hover trim in still air (:func:`helijax.sim.analysis.hover_trim`): ``(plant, u_trim [4], roll [rad])``.

    The trim roll (≈ 9° left-skid-low, from the tail rotor's side force) is what
    a reference attitude built from the thrust direction alone leaves out. The
    plant is the trim itself (calm air, zero vibration phases).
    """
    y, u, _ = analysis.hover_trim(vp)
    roll, _, _ = rotations.to_euler(y.s[3:7])
    return Plant(y=y, wind=jnp.zeros(3), vib_phases=jnp.zeros(3), wake=jnp.zeros(())), u, roll


def quiet(vp: VehicleParams) -> VehicleParams:
    """``vp`` without gusts and vibration (the trim check)."""
    return analysis.quiet(vp)


def start(s0, thrust_n, key, vp: VehicleParams, gust_scale=1.0) -> Plant:
    """A plant at state ``s0`` [13] with hidden states near trim for ``thrust_n`` [N] (:func:`vehicle.trim_hidden`).

    Draws the rotor azimuth, the vibration phases and the initial gust
    (stationary: ``gust_scale`` × σ per axis) from ``key``.
    """
    k_vib, k_wind = jax.random.split(key)
    phases = jax.random.uniform(k_vib, (4,), maxval=2.0 * jnp.pi)
    hidden = vehicle.trim_hidden(thrust_n, phases[3], vp)
    wind = gust_scale * vp.gust_sigma * jax.random.normal(k_wind, (3,))
    return Plant(y=vehicle.VehicleState(s=s0, hidden=hidden), wind=wind, vib_phases=phases[:3], wake=jnp.zeros(()))


def substeps(tm: PlantTiming) -> tuple[float, ...]:
    """The RK4 step sizes of one simulator interval (``vehicle.integrate_interval``'s static ``hs``)."""
    return (tm.interval_dt / tm.substeps,) * tm.substeps


def step(plant: Plant, u_C, noise_Ix4, vp: VehicleParams, tm: PlantTiming, gust_scale=1.0) -> Plant:
    """Fly one control interval with sticks ``u_C`` held: ``I`` simulator intervals, gusts and wake stepped after each.

    ``noise_Ix4``: standard normals drawn by the caller, three for the gust AR(1)
    (:func:`aero.gust_step`; ``gust_scale`` × them is exactly a gust σ that many times
    larger, since the AR(1) is linear) and one for the wake fluctuation, as the data
    generator steps them (``helijax.sim.generate``).
    """
    decay = jnp.exp(-tm.interval_dt * vp.omega_nom / (2.0 * jnp.pi * vp.wake_revs))

    def interval(carry, noise_4):
        y, wind, wake = carry
        env = vehicle.Environment(wind=wind, vib_phases=plant.vib_phases, wake=wake)
        y, _, _ = vehicle.integrate_interval(y, u_C, env, substeps(tm), vp)
        wind = aero.gust_step(wind, gust_scale * noise_4[:3], tm.interval_dt, vp)
        return (y, wind, decay * wake + jnp.sqrt(1.0 - decay**2) * noise_4[3]), None

    (y, wind, wake), _ = jax.lax.scan(interval, (plant.y, plant.wind, plant.wake), noise_Ix4)
    return plant.replace(y=y, wind=wind, wake=wake)


def observe(plant: Plant):
    """What a controller measures: the logged-style state ``s = [r q v ω]`` [13] (exact, for now)."""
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
