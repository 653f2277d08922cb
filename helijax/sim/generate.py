"""Run the simulator: parts in parallel (``vmap``), time by ``lax.scan``, output as :class:`Parts`.

Axis legend: P parts (C in one chunk), N simulated log steps (warm-up + logged + 1),
T logged samples, S = 4 RK4 steps per log interval (they end on the IMU's 3 ms clock).
Every part is a pure function of its key: the same seed gives bit-identical arrays.
"""

from __future__ import annotations

import functools
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from helijax import dynamics, rotations
from helijax.data.dataset import Parts
from helijax.errors import HelijaxError
from helijax.sim import aero, estimator, maneuvers, pilot, sensors, vehicle
from helijax.sim.params import Airframe, SensorParams, VehicleParams, get_airframe
from helijax.sim.presets import SimPreset, get_preset

ENVELOPE = {  # departure from controlled flight: the part is discarded and regenerated
    "ground_clearance_m": 0.0,  # the skids touch the ground (CG height < the airframe's skid height)
    "speed_max_m_s": 40.0,
    "rate_max_rad_s": 15.0,
    "rotor_speed_range": (0.6, 1.3),  # × nominal
}
VISION_VARIANCE_OUT_OF_VIEW = 1000.0  # m², what the Stanford logs write when the cameras lose the vehicle


def _part_setup(key, pp, length_scale=1.0):
    """Per-part random draws: maneuver parameters, base (altitude, heading), pilot style.

    The start altitude (30–45 m for the N9) grows with an airframe's length scale: a larger copy
    of a flip needs a larger copy of the height it is flown at.
    """
    k_prm, k_alt, k_yaw, k_style = jax.random.split(key, 4)
    prm = jax.random.uniform(k_prm, (maneuvers.NUM_PRM,))
    alt = max(1.0, length_scale)
    base = jnp.stack([jax.random.uniform(k_alt, (), minval=30.0 * alt, maxval=45.0 * alt),
                      jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)])
    style = jax.random.uniform(k_style, (4,), minval=0.8, maxval=1.25)
    pp = pp.replace(kp_pos=pp.kp_pos * style[0], kd_vel=pp.kd_vel * style[1], k_att=pp.k_att * style[2],
                    k_rate=pp.k_rate * style[3])
    return prm, base, pp


def _initial_state(ref, azimuth, vp):
    """Start on the reference: its position, velocity and attitude, hidden states near trim."""
    f_world = ref.acc - jnp.array([0.0, 0.0, dynamics.GRAVITY])
    q = pilot.attitude_target(ref, f_world)
    v = rotations.rotate_inverse(q, ref.vel)
    z_body = rotations.rotate(q, jnp.array([0.0, 0.0, 1.0]))
    thrust = -vp.mass * jnp.dot(f_world, z_body)
    s = dynamics.join_state(ref.pos, q, v, jnp.zeros(3))
    return vehicle.VehicleState(s=s, hidden=vehicle.trim_hidden(thrust, azimuth, vp))


def _estimate_state(x, last_gyro):
    """The Eq. 1 state the onboard filter reports: position, attitude, body velocity, and the latest
    received gyro sample less the estimated bias."""
    return dynamics.join_state(x.p, x.q, rotations.rotate_inverse(x.q, x.v), last_gyro - x.bg)


def _log_step(carry, xs, dt, measured, vp, pp, sp):
    """One 100 Hz interval: pilot update (on the filter's estimate, or on the truth), integration
    over the four IMU-aligned RK4 steps, and (``measured``) the sensors and the onboard filter."""
    y, pc, wind, wake, est = carry
    ref, stick_noise, wind_noise, wake_noise, vib_phases, h_S, flag_S, vision_due, sn = xs
    if measured:
        imu, x_f, cov_f, last = est
        s_pilot = _estimate_state(x_f, last[:3])
    else:
        s_pilot = y.s
    u, pc = pilot.pilot_step(ref, s_pilot, pc, stick_noise, dt, pp, vp)
    env = vehicle.Environment(wind=wind, vib_phases=vib_phases, wake=wake)
    y_next, f, samples = vehicle.integrate_interval(y, u, env, h_S, vp)
    diag = vehicle.diagnostics(y.s, y.hidden, env, vp)
    out = dict(s=y.s, hidden=y.hidden, u=u, f=f, wind=wind, wake=wake, diag=diag)
    wind = aero.gust_step(wind, wind_noise, dt, vp)
    a = jnp.exp(-dt * vp.omega_nom / (2.0 * jnp.pi * vp.wake_revs))
    wake = a * wake + jnp.sqrt(1.0 - a**2) * wake_noise
    if measured:
        out.update(x_f=x_f, cov_f=cov_f)
        imu, gyro, accel, valid = sensors.measure_interval(imu, samples, h_S, flag_S, sn, vp, sp, dt)
        g_h, a_h, last = estimator.hold_samples(last, gyro, accel, valid)
        x_p, cov_p, f_mat = estimator.predict(x_f, cov_f, g_h, a_h, h_S, dt, sp)
        r_next, q_next, _, _ = dynamics.split_state(y_next.s)
        vision, vision_ok, mag = sensors.aiding(r_next, q_next, imu.in_view, vision_due, sn["vision"], sn["mag"], sp)
        x_f, cov_f = estimator.aid(x_p, cov_p, vision, vision_ok, mag, sp)
        out.update(x_p=x_p, f_mat=f_mat, gyro=gyro, valid=valid, vision_ok=vision_ok, in_view=imu.in_view)
        est = (imu, x_f, cov_f, last)
    return (y_next, pc, wind, wake, est), out


def _departed(s_N, h_N, vp):
    """True where the run left controlled flight (ground, envelope, rotor speed, NaN)."""
    r, _, v, w = dynamics.split_state(s_N)
    lo, hi = ENVELOPE["rotor_speed_range"]
    omega = h_N.rotor_speed / vp.omega_nom
    bad = (
        jnp.any(-r[:, 2] - vp.skid_height < ENVELOPE["ground_clearance_m"])
        | jnp.any(jnp.linalg.norm(v, axis=-1) > ENVELOPE["speed_max_m_s"])
        | jnp.any(jnp.linalg.norm(w, axis=-1) > ENVELOPE["rate_max_rad_s"])
        | jnp.any((omega < lo) | (omega > hi))
    )
    return bad | ~jnp.all(jnp.isfinite(s_N))


def _prepare_part(key, maneuver, n_warm, n_log, dt, measured, scale, vp, pp, sp):
    """Per-part draws and the inputs of the time loop: ``(carry0, xs, pilot params)``."""
    prm, base, pp = _part_setup(jax.random.fold_in(key, 0), pp, scale[1])
    k_noise, k_wind0, k_wind, k_vib = jax.random.split(jax.random.fold_in(key, 1), 4)
    k_wake, k_sensor, k_imu, k_vis = jax.random.split(jax.random.fold_in(key, 2), 4)
    n = n_warm + n_log + 1
    t_N = (jnp.arange(n) - n_warm) * dt
    ref_N = maneuvers.references(maneuver, t_N, prm, base, scale, (vp.radius, vp.hub_height))
    ref0 = jax.tree.map(lambda a: a[0], ref_N)
    vib = jax.random.uniform(k_vib, (4,), maxval=2 * jnp.pi)
    y0 = _initial_state(ref0, vib[3], vp)
    # Sticks start at the trim servo positions (rudder centred); the warm-up settles the rest.
    servo = y0.hidden.servo
    pc0 = (jnp.stack([servo[0], servo[1], 0.0 * servo[0], servo[2]]), jnp.zeros(4), jnp.zeros(()))
    wind0 = vp.gust_sigma * jax.random.normal(k_wind0, (3,))
    h_NS, flag_NS, _ = sensors.step_sizes(n, dt)
    phase = jax.random.randint(k_vis, (), 0, sp.vision_period)
    vision_due = (jnp.arange(n) + phase) % sp.vision_period == 0
    noise = sensors.draw_noise(k_sensor, n) if measured else {}
    xs = (ref_N, jax.random.normal(k_noise, (n, 4)), jax.random.normal(k_wind, (n, 3)),
          jax.random.normal(k_wake, (n,)), jnp.broadcast_to(vib[:3], (n, 3)), jnp.asarray(h_NS, jnp.float32),
          jnp.asarray(flag_NS), vision_due, noise)
    est = ()
    if measured:
        r0, q0, v0, _ = dynamics.split_state(y0.s)
        x0, cov0 = estimator.initial(r0, q0, rotations.rotate(q0, v0), sp)
        last0 = jnp.concatenate([jnp.zeros(3), -dynamics.gravity_body(q0)])
        est = (sensors.imu_init(k_imu, sp), x0, cov0, last0)
    return (y0, pc0, wind0, jnp.zeros(()), est), xs, pp


def _fly_part(carry0, xs, pp, n_warm, n_log, dt, measured, vp, sp):
    """The time loop and the logged outputs of one part, with its departure flag."""
    body = functools.partial(_log_step, dt=dt, measured=measured, vp=vp, pp=pp, sp=sp)
    _, o = jax.lax.scan(body, carry0, xs)
    s_N, h_N = o["s"], o["hidden"]
    win = slice(n_warm - 1, n_warm + n_log + 1)  # one sample either side: f̃ is a central difference
    log = slice(n_warm, n_warm + n_log)
    r_t, q_t, v_t, w_t = dynamics.split_state(s_N[win])
    if measured:
        # The smoother runs back from the last sample to the logged window only (the warm-up's
        # early samples are never logged); every stored filter result is causal, so this is exact.
        # (One interval more at the front, so the gyro interpolation at the window's first instant has
        # a sample before it.)
        back = slice(n_warm - 2, n_warm + n_log + 1)
        sub = jax.tree.map(lambda a: a[back], {k: o[k] for k in ("x_f", "cov_f", "x_p", "f_mat", "gyro", "valid")})
        offsets = jnp.asarray(sensors.step_sizes(s_N.shape[0], dt)[2][back], jnp.float32)
        x_b = estimator.smooth(sub["x_f"], sub["cov_f"], sub["x_p"], sub["f_mat"], sp, dt)
        w = estimator.rates_at_log_instants(sub["gyro"], sub["valid"], offsets, x_b.bg, dt)[1:]
        x_w = jax.tree.map(lambda a: a[1:], x_b)
        r, q = x_w.p, x_w.q
        v = rotations.rotate_inverse(q, x_w.v)
    else:
        r, q, v, w = r_t, q_t, v_t, w_t
    f_obs = dynamics.observed_accelerations(q, v, w, dt)[1:-1]
    hidden = vehicle.hidden_dict(jax.tree.map(lambda a: a[log], h_N))
    hidden.update({k: a[log, None] for k, a in o["diag"].items()})
    hidden["wind"] = o["wind"][log]
    hidden["wake"] = o["wake"][log, None]
    hidden.update(true_r=r_t[1:-1], true_q=q_t[1:-1], true_v=v_t[1:-1], true_w=w_t[1:-1])
    if measured:
        x_fw = jax.tree.map(lambda a: a[log], o["x_f"])
        hidden.update(filter_r=x_fw.p, filter_q=x_fw.q, filter_v=rotations.rotate_inverse(x_fw.q, x_fw.v))
        hidden["imu_samples"] = jnp.sum(o["valid"][log], axis=-1, keepdims=True).astype(jnp.float32)
        hidden["vision_variance"] = jnp.where(o["in_view"][log], sp.vision_sigma**2,
                                              VISION_VARIANCE_OUT_OF_VIEW)[:, None]
    out = dict(r=r[1:-1], q=q[1:-1], v=v[1:-1], w=w[1:-1], u=o["u"][log], f_obs=f_obs, f_true=o["f"][log],
               hidden=hidden)
    return out, _departed(s_N, h_N, vp)


# Two jitted stages rather than one: XLA compiles them in ~2/3 of the fused time.
@functools.partial(jax.jit, static_argnames=("n_warm", "n_log", "dt", "measured", "scale"))
def _prepare_chunk(keys_C, maneuver_C, n_warm, n_log, dt, measured, scale, vp, pp, sp):
    run = functools.partial(_prepare_part, n_warm=n_warm, n_log=n_log, dt=dt, measured=measured, scale=scale,
                            vp=vp, pp=pp, sp=sp)
    return jax.vmap(run)(keys_C, maneuver_C)


@functools.partial(jax.jit, static_argnames=("n_warm", "n_log", "dt", "measured"))
def _fly_chunk(carry0_C, xs_C, pp_C, n_warm, n_log, dt, measured, vp, sp):
    run = functools.partial(_fly_part, n_warm=n_warm, n_log=n_log, dt=dt, measured=measured, vp=vp, sp=sp)
    return jax.vmap(run)(carry0_C, xs_C, pp_C)


_PREPARE_COMPILED = {}  # signature -> executable of _prepare_chunk


def _prepare(keys_C, maneuver_C, n_warm, n_log, dt, measured, scale, vp, pp, sp):
    """:func:`_prepare_chunk`, compiled without XLA's backend optimisations.

    The preparation is a few cheap vectorised passes (0.1 s per chunk either way), but
    optimising its large graph (19 maneuver branches) took ~60 % of its compile time.
    """
    args = (keys_C, maneuver_C, vp, pp, sp)
    sig = (n_warm, n_log, dt, measured, scale, jax.tree.structure(args),
           tuple((np.shape(x), jnp.asarray(x).dtype) for x in jax.tree.leaves(args)))
    if sig not in _PREPARE_COMPILED:
        lowered = _prepare_chunk.lower(keys_C, maneuver_C, n_warm=n_warm, n_log=n_log, dt=dt, measured=measured,
                                       scale=scale, vp=vp, pp=pp, sp=sp)
        _PREPARE_COMPILED[sig] = lowered.compile(compiler_options={"xla_backend_optimization_level": 0})
    return _PREPARE_COMPILED[sig](keys_C, maneuver_C, vp=vp, pp=pp, sp=sp)


def _simulate_chunk(keys_C, maneuver_C, preset, airframe, vp, pp, sp):
    """Simulate a chunk of parts: ``(outputs, departed[C])`` as device arrays."""
    measured = preset.measurement == "smoother"
    dt = 1.0 / preset.rate_hz
    scale = (float(airframe.time_scale), float(airframe.length_scale))
    carry0, xs, pp_C = _prepare(keys_C, maneuver_C, preset.warmup_steps, preset.log_steps, dt, measured, scale,
                                vp, pp, sp)
    return _fly_chunk(carry0, xs, pp_C, preset.warmup_steps, preset.log_steps, dt, measured, vp, sp)


EXTRA_HIDDEN_UNITS = {
    "wind": "m/s, world NED gust velocity",
    "wake": "- (unit-variance wake fluctuation; thrust × (1 + wake_amplitude · wake))",
    "true_r": "m, true position (NED), what the logged r estimates",
    "true_q": "- true attitude quaternion (scalar-first, body -> world)",
    "true_v": "m/s, true body velocity",
    "true_w": "rad/s, true body angular rate",
    "filter_r": "m, the onboard (causal) filter's position, what the pilot flew on",
    "filter_q": "- the onboard filter's attitude",
    "filter_v": "m/s, the onboard filter's body velocity",
    "imu_samples": "count of IMU samples received in the 10 ms after the sample (0-4; 3.33 sent on average)",
    "vision_variance": "m², position variance of the vision system (1000 out of view, as logged)",
}


def run_config(preset, vehicle: str | Airframe = "n9", vehicle_params: VehicleParams | None = None,
               pilot_params: pilot.PilotParams | None = None, sensor_params: SensorParams | None = None):
    """``(preset, airframe, vehicle, pilot, sensor params)`` of a run, the pilot scaled to the airframe."""
    preset, airframe = get_preset(preset), get_airframe(vehicle)
    vp = airframe.vehicle if vehicle_params is None else vehicle_params
    pp = pilot.PilotParams() if pilot_params is None else pilot_params
    sp = SensorParams() if sensor_params is None else sensor_params
    return preset, airframe, vp, pilot.for_airframe(pp, airframe.time_scale, airframe.accel_scale), sp


def preset_hash(preset, vehicle: str | Airframe = "n9") -> str:
    """The ``config_hash`` that :func:`simulate` writes into ``meta`` for a preset and airframe (the cache key)."""
    return config_hash(*run_config(preset, vehicle))


def config_hash(preset: SimPreset, airframe: Airframe, vp: VehicleParams, pp: pilot.PilotParams,
                sp: SensorParams) -> str:
    """A short hash of everything that determines the data besides the seed (vehicle included)."""
    text = repr((preset, airframe.name, airframe.time_scale, airframe.length_scale, vp, pp, sp, ENVELOPE,
                 maneuvers.NAMES, maneuvers.NUM_PRM))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _run_parts(keys_P, man_P, cfg, bar):
    """Simulate the given parts in fixed-size chunks (the last one padded), as NumPy.

    ``cfg = (preset, airframe, vehicle params, pilot params, sensor params)``.
    """
    preset = cfg[0]
    c = preset.chunk_size
    outs = []
    for i in range(0, len(man_P), c):
        k, m = keys_P[i:i + c], man_P[i:i + c]
        pad = c - len(m)
        k = jnp.concatenate([k, jnp.repeat(k[-1:], pad, axis=0)]) if pad else k
        m = np.concatenate([m, np.repeat(m[-1:], pad)]) if pad else m
        out, bad = _simulate_chunk(k, jnp.asarray(m, jnp.int32), *cfg)
        keep = c - pad
        out, bad = jax.tree.map(lambda a, keep=keep: np.asarray(a)[:keep], (out, bad))
        outs.append((out, bad))
        if bar is not None:
            bar.update(1)
    return jax.tree.map(lambda *a: np.concatenate(a), *outs)


def part_parameters(seed, part, round_, pp=None):
    """The maneuver parameters ``prm`` that part ``part`` (regeneration round ``round_``) flew."""
    pp = pilot.PilotParams() if pp is None else pp
    key = _part_keys(seed, np.array([part]), round_)[0]
    return _part_setup(jax.random.fold_in(key, 0), pp)[0]


def _part_keys(seed, idx, round_):
    root = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(root, i), round_))(jnp.asarray(idx))


def _chunks(n, c):
    return -(-n // c)


def simulate(preset, seed: int, progress: bool = True, vehicle: str | Airframe = "n9",
             vehicle_params: VehicleParams | None = None, pilot_params: pilot.PilotParams | None = None,
             sensor_params: SensorParams | None = None) -> Parts:
    """Generate a data set: ``preset.num_parts`` parts of airframe ``vehicle`` at ``preset.rate_hz``.

    With ``preset.measurement == "smoother"`` (the default presets) the logged r, q, v, ω are the
    RTS smoother's estimates from the simulated IMU, vision and magnetometer, the pilot flies on
    the onboard filter, and ``f_obs`` is Eq. 1 inverted on the smoothed samples
    (:func:`dynamics.observed_accelerations`), as on the Stanford logs; with ``"exact"`` the true
    states are logged and flown on. ``f_true`` is the simulator's true f and ``hidden`` the
    unlogged states, true states included (analysis only). Parts that depart from controlled
    flight are regenerated with fresh keys, up to ``preset.max_rounds`` rounds;
    ``meta['discarded']`` counts them. ``vehicle_params`` overrides the airframe's physics.
    """
    cfg = run_config(preset, vehicle, vehicle_params, pilot_params, sensor_params)
    preset, airframe = cfg[0], cfg[1]
    man_P = np.repeat(np.arange(len(maneuvers.NAMES)), preset.parts_per_maneuver).astype(np.int32)
    idx_P = np.arange(len(man_P))
    bar = tqdm(total=_chunks(len(man_P), preset.chunk_size), desc=f"simulate {preset.name} {airframe.name}",
               unit="chunk", disable=not progress)
    out, bad = _run_parts(_part_keys(seed, idx_P, 0), man_P, cfg, bar)
    rounds = np.zeros(len(man_P), np.int32)
    discarded = 0
    for round_ in range(1, preset.max_rounds + 1):
        redo = np.flatnonzero(bad)
        if redo.size == 0:
            break
        discarded += int(redo.size)
        bar.total += _chunks(redo.size, preset.chunk_size)
        new, new_bad = _run_parts(_part_keys(seed, redo, round_), man_P[redo], cfg, bar)
        for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(new), strict=True):
            a[redo] = b
        bad[redo] = new_bad
        rounds[redo] = round_
    bar.close()
    if np.any(bad):
        raise HelijaxError(f"{int(bad.sum())} parts still left controlled flight after "
                           f"{preset.max_rounds} regeneration rounds (seed {seed}, vehicle {airframe.name})")
    return _to_parts(out, man_P, rounds, discarded, seed, cfg)


def _to_parts(out, man_P, rounds, discarded, seed, cfg) -> Parts:
    preset, airframe, vp, pp, sp = cfg
    n_p, n_t = out["u"].shape[:2]
    dt = 1.0 / preset.rate_hz
    t = preset.warmup_s + np.arange(n_t) * dt  # time since the simulated flight began
    names = maneuvers.NAMES
    tag = preset.name if airframe.name == "n9" else f"{preset.name}-{airframe.name}"
    units = {**vehicle.HIDDEN_UNITS, **vehicle.DIAGNOSTIC_UNITS, **EXTRA_HIDDEN_UNITS}
    return Parts(
        rate_hz=preset.rate_hz,
        t=np.broadcast_to(t, (n_p, n_t)).copy(),
        r=out["r"], q=out["q"], v=out["v"], w=out["w"], u=out["u"], f_obs=out["f_obs"], f_true=out["f_true"],
        length=np.full(n_p, n_t, np.int32),
        maneuver=man_P,
        maneuver_names=names,
        source=tuple(f"sim/{tag}/seed{seed}/part{p:04d}/{names[m]}/round{r}"
                     for p, (m, r) in enumerate(zip(man_P, rounds, strict=True))),
        hidden=out["hidden"],
        meta={
            "generator": "helijax.sim",
            "preset": preset.name,
            "vehicle": airframe.name,
            "measurement": preset.measurement,
            "seed": int(seed),
            "discarded": int(discarded),
            "config_hash": config_hash(preset, airframe, vp, pp, sp),
            "hidden_note": "simulator hidden and true states, for analysis only (never model inputs)",
            "hidden_units": {k: units[k] for k in out["hidden"]},
            "internal_rate_hz": sensors.IMU_RATE_HZ,
            "internal_steps": "RK4 at the IMU instants: steps of 1-3 ms, 4 per log interval",
            "warmup_s": preset.warmup_s,
        },
    )
