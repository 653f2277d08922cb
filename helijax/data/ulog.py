"""PX4 ULog logs (``.ulg``) -> :class:`~helijax.data.dataset.Parts` (``import-log --format ulog``).

A front end on :mod:`helijax.data.streams`; ``pyulog`` parses the file. The
topics (``data_specs/logs.md`` cites PX4's message definitions):

* ``vehicle_attitude``: ``q`` (w, x, y, z), body FRD -> NED;
* ``vehicle_local_position``: x, y, z [m] and vx, vy, vz [m/s], NED; samples
  whose ``xy_valid``, ``z_valid``, ``v_xy_valid`` or ``v_z_valid`` is false are
  invalid (they split the flight);
* ``vehicle_angular_velocity``: ``xyz`` [rad/s], body FRD, bias corrected;
* controls, by choice: ``manual_control_setpoint`` (sticks roll, pitch, yaw,
  throttle in [-1, 1]; in logs before PX4 v1.14, y, x, r and z in [0, 1],
  taken as 2 z − 1; samples whose ``valid`` is false are not held), or the
  controller's ``vehicle_torque_setpoint`` xyz and ``vehicle_thrust_setpoint``
  xyz (normalised, body), six channels.

States take ``timestamp_sample`` (when the sensor data was taken) where the
topic has it; controls take ``timestamp`` (when they were published), so a
control is never used before the autopilot had it. Multi-instance topics are
read at instance 0. A truncated file, file corruption pyulog reports, a missing
topic or field: one line naming the file and the topic. Logged dropouts are
reported as warnings; the gaps they leave split the flight.
"""

from __future__ import annotations

import io
import os
import struct

import numpy as np
from pyulog import ULog
from pyulog.core import ULogException

from helijax.configs import PROTOCOL
from helijax.data import streams, trajectory
from helijax.data.dataflash import PWM_VALID, stick
from helijax.data.streams import LogConfig, LogFlight, LogFormatError, Stream

# --controls: auto picks the first of the others that the log really has (two usable samples or more)
CONTROL_SOURCES = ("auto", "manual", "setpoint", "motors")
# Each source's layouts, newest first: the topics of one layout (PX4 renamed them over the years)
CONTROL_LAYOUTS = {"manual": (("manual_control_setpoint",), ("input_rc",)),
                   "setpoint": (("vehicle_torque_setpoint", "vehicle_thrust_setpoint"), ("actuator_controls_0",)),
                   "motors": (("actuator_motors",), ("actuator_outputs",))}
CONTROL_WHAT = {"manual": "the pilot's sticks", "setpoint": "the controller's setpoints",
                "motors": "the motor commands"}
STATE_TOPICS = ("vehicle_attitude", "vehicle_local_position", "vehicle_angular_velocity", "sensor_combined",
                "vehicle_status")
CONTROL_TOPICS = tuple(t for layouts in CONTROL_LAYOUTS.values() for layout in layouts for t in layout)
ARMED = 2  # vehicle_status.arming_state ARMING_STATE_ARMED, the same value before and after PX4 v1.14
# PX4's RC parameter defaults (RCn_MIN/TRIM/MAX [µs], RCn_REV 1 or -1 reversed); RC_MAP_* 0 means unmapped
PX4_RC_DEFAULTS = {"MIN": 1000.0, "TRIM": 1500.0, "MAX": 2000.0, "REV": 1.0}
STICK_MAPS = (("roll", "RC_MAP_ROLL", "angle"), ("pitch", "RC_MAP_PITCH", "angle"), ("yaw", "RC_MAP_YAW", "angle"),
              ("throttle", "RC_MAP_THROTTLE", "range"))
SETPOINT_NAMES = ("torque_x", "torque_y", "torque_z", "thrust_x", "thrust_y", "thrust_z")
MAGIC = b"ULog\x01\x12\x35"  # the first 7 bytes of every ULog file


# --------------------------------------------------------------------------- the file


class _Watched(io.FileIO):
    """A file that remembers a short read: pyulog stops quietly at a message cut off by the end of the file."""

    short_at = -1

    def read(self, size=-1):
        at = self.tell()
        got = super().read(size)
        if size is not None and 0 < len(got) < size and self.short_at < 0:
            self.short_at = at
        return got


def load(path: str, topics, skip: bool) -> tuple[ULog, list, list]:
    """pyulog's parse of the topics, a whole file or an error; returns the log, skipped and warnings."""
    head = streams.read_head(path, 16)
    if head[:7] != MAGIC:
        raise LogFormatError(f"{path}: byte 0: not a ULog file (it does not start with 'ULog' 0x01 0x12 0x35)")
    fh = _Watched(path, "r")
    try:
        with streams.quiet():  # its warnings are checked and reported below, once
            log = ULog(fh, message_name_filter_list=list(topics), disable_str_exceptions=True)
    except (ULogException, ValueError, IndexError, KeyError, struct.error) as e:
        raise LogFormatError(f"{path}: not a readable ULog file ({type(e).__name__}: {e})") from None
    finally:
        fh.close()
    bad, warnings = [], []
    if fh.short_at >= 0:
        bad.append([path, f"byte {fh.short_at}", "the last message is cut off by the end of the file (truncated log)"])
    if log.file_corruption:
        bad.append([path, "data section", "pyulog found corrupt messages (unknown message ids or sizes) and skipped "
                    "them"])
    if bad and not skip:
        raise LogFormatError(f"{bad[0][0]}: {bad[0][1]}: {bad[0][2]} (pass --skip-bad-rows to leave it out; it is "
                             "then listed in the report)")
    if log.dropouts:
        ms = sum(d.duration for d in log.dropouts)
        warnings.append(f"the logger dropped data {len(log.dropouts)} times ({ms} ms in all); gaps split the flight")
    return log, bad, warnings


def has(log: ULog, name: str) -> bool:
    """The log has topic ``name`` (instance 0)."""
    return any(d.name == name and d.multi_id == 0 for d in log.data_list)


def topic(log: ULog, path: str, name: str, fields, why: str = "", also: str = "") -> tuple[dict, str]:
    """``{field: [n]}`` of topic ``name`` (instance 0); a missing topic or field names both (``also``: a hint)."""
    found = [d for d in log.data_list if d.name == name and d.multi_id == 0]
    if not found:
        logged = sorted({d.name for d in log.data_list})
        raise LogFormatError(f"{path}: no '{name}' topic{' (' + why + ')' if why else ''}; the log has "
                             f"{', '.join(logged) if logged else 'none of the topics helijax reads'}{also}")
    data = found[0].data
    missing = [f for f in fields if f not in data]
    if missing:
        raise LogFormatError(f"{path}: topic '{name}' has no field '{missing[0]}' (fields: {', '.join(data)})")
    return data, name


def _clock(data: dict, prefer_sample: bool) -> tuple[np.ndarray, str]:
    """A topic's times [s]: ``timestamp_sample`` for states (when measured), ``timestamp`` for controls."""
    key = "timestamp_sample" if prefer_sample and "timestamp_sample" in data else "timestamp"
    return data[key].astype(np.float64) * 1e-6, key


def _where(path: str, name: str):
    return lambda i: f"{path}: {name} sample {int(i)}"


def _stack(data, fields):
    return np.stack([np.asarray(data[f], np.float64) for f in fields], axis=1)


def _span(data: dict) -> float:
    t = np.asarray(data["timestamp"], np.float64) * 1e-6
    return float(t[-1] - t[0]) if t.size else 0.0


# --------------------------------------------------------------------------- is there a flight?


def armed_note(log: ULog, path: str) -> str:
    """How long ``vehicle_status`` says the vehicle was armed; a vehicle never armed holds no flight (an error)."""
    if not has(log, "vehicle_status"):
        return "not checked (no vehicle_status topic)"
    st, _ = topic(log, path, "vehicle_status", ["arming_state"])
    state = np.asarray(st["arming_state"])
    if not np.any(state == ARMED):
        raise LogFormatError(f"{path}: the vehicle was never armed (vehicle_status.arming_state is never {ARMED}, "
                             f"ARMED, in its {state.size} samples over {_span(st):.1f} s): the log holds no flight")
    t = np.asarray(st["timestamp"], np.float64) * 1e-6
    held = np.diff(np.append(t, t[-1]))  # each state holds until the next sample
    return f"vehicle_status.arming_state ARMED ({ARMED}) for {float(np.sum(held[state == ARMED])):.1f} s"


def position_valid(pos: dict, path: str) -> tuple[np.ndarray | None, list[str]]:
    """Which local-position samples are valid (all of PX4's flags true); a position never valid is an error."""
    flags = [f for f in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid") if f in pos]
    if not flags:
        return None, flags
    valid = np.all([np.asarray(pos[f], bool) for f in flags], axis=0)
    if not np.any(valid):
        never = [f for f in flags if not np.any(pos[f])] or flags
        raise LogFormatError(f"{path}: the local position is never valid: vehicle_local_position.{', '.join(never)} "
                             f"{'is' if len(never) == 1 else 'are'} false in all {valid.size} samples "
                             f"({_span(pos):.1f} s; no GPS, optical flow or vision?), so nothing can be used")
    return valid, flags


# --------------------------------------------------------------------------- body rates


def body_rates(log: ULog, path: str) -> tuple[Stream, str]:
    """ω from ``vehicle_angular_velocity``, else ``vehicle_attitude``'s rate fields (older PX4), else the gyro."""
    layouts = (("vehicle_angular_velocity", ("xyz[0]", "xyz[1]", "xyz[2]"), "bias corrected"),
               ("vehicle_attitude", ("rollspeed", "pitchspeed", "yawspeed"), "the estimator's, PX4 before v1.11"),
               ("sensor_combined", ("gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"), "raw gyro, bias not removed"))
    for name, fields, what in layouts:
        data = next((d.data for d in log.data_list if d.name == name and d.multi_id == 0), None)
        if data is not None and all(f in data for f in fields):
            t, key = _clock(data, prefer_sample=True)
            note = f"{name}.{', '.join(fields)} [rad/s], body FRD, {what}, at {key}"
            return Stream(name, t, _stack(data, fields), _where(path, name)), note
    topic(log, path, "vehicle_angular_velocity", layouts[0][1], "the body rates")  # names what the log lacks
    raise LogFormatError(f"{path}: no body rates (vehicle_angular_velocity, vehicle_attitude rollspeed, "
                         "sensor_combined gyro_rad)")


# --------------------------------------------------------------------------- controls


def _usable(log: ULog, name: str) -> int:
    """Samples of a control topic the import could hold: those not marked invalid (or lost, for RC)."""
    data = next((d.data for d in log.data_list if d.name == name and d.multi_id == 0), None)
    if data is None:
        return 0
    ok = np.ones(len(data["timestamp"]), bool)
    for flag, good in (("valid", True), ("rc_lost", False)):
        if flag in data:
            ok &= np.asarray(data[flag], bool) == good
    return int(ok.sum())


def layout_of(log: ULog, source: str) -> tuple[str, ...] | None:
    """The first layout of ``source`` whose every topic has two usable samples or more (None: the log has none)."""
    return next((lay for lay in CONTROL_LAYOUTS[source] if all(_usable(log, n) >= 2 for n in lay)), None)


def _counts(log: ULog, layouts) -> str:
    n = [(name, _usable(log, name)) for lay in layouts for name in lay]
    return ", ".join(f"{name}: {k} usable sample{'s' if k != 1 else ''}" for name, k in n)


def choose_controls(log: ULog, path: str, controls: str) -> tuple[str, tuple[str, ...]]:
    """``(source, layout)`` of ``--controls`` (auto: the first source the log really has), or one line why not."""
    found = {s: layout_of(log, s) for s in CONTROL_LAYOUTS}
    if controls == "auto":
        got = next(((s, lay) for s, lay in found.items() if lay), None)
        if got is None:
            everything = [lay for layouts in CONTROL_LAYOUTS.values() for lay in layouts]
            raise LogFormatError(f"{path}: no controls with two usable samples or more ({_counts(log, everything)})")
        return got
    if found[controls]:
        return controls, found[controls]
    present = [lay for lay in CONTROL_LAYOUTS[controls] if any(has(log, n) for n in lay)]
    if not present:
        return controls, CONTROL_LAYOUTS[controls][0]  # its reader names the missing topic and what the log has
    others = [s for s, lay in found.items() if lay]
    fix = (f"--controls {others[0]} would work ({', '.join(found[others[0]])})" if others
           else "no other --controls would work either")
    raise LogFormatError(f"{path}: {_counts(log, present)}: too few for {CONTROL_WHAT[controls]} (a stream needs "
                         f"at least 2); {fix}")


def manual_controls(log, path) -> tuple[Stream, tuple[str, ...], str]:
    """Sticks from manual_control_setpoint (roll, pitch, yaw, throttle in [-1, 1])."""
    name = "manual_control_setpoint"
    probe, _ = topic(log, path, name, ["timestamp"], "the pilot's sticks; or --controls setpoint")
    if "roll" in probe:
        data, _ = topic(log, path, name, ["roll", "pitch", "yaw", "throttle"])
        u = _stack(data, ["roll", "pitch", "yaw", "throttle"])
        note = f"{name}.roll, pitch, yaw, throttle in [-1, 1]"
    else:  # before PX4 v1.14: x pitch, y roll, r yaw in [-1, 1]; z throttle in [0, 1]
        data, _ = topic(log, path, name, ["x", "y", "z", "r"])
        u = np.stack([data["y"], data["x"], data["r"], 2.0 * np.asarray(data["z"], np.float64) - 1.0], axis=1)
        note = f"{name}.y, x, r in [-1, 1] and 2 z - 1 (z throttle in [0, 1]; PX4 before v1.14)"
    t, key = _clock(data, prefer_sample=False)
    valid = np.asarray(data["valid"], bool) if "valid" in data else None
    return Stream(name, t, u.astype(np.float64), _where(path, name), valid), \
        ("roll", "pitch", "yaw", "throttle"), note + f", at {key}"


def rc_controls(log, path) -> tuple[Stream, tuple[str, ...], str]:
    """Sticks from ``input_rc`` PWM through the log's RC_MAP_* and RCn_MIN/TRIM/MAX/REV parameters, in [-1, 1].

    Roll, pitch and yaw are normalised about trim, the throttle over min..max (then 2 x - 1), as
    :func:`helijax.data.dataflash.stick` does; PX4's dead zone RCn_DZ is not applied (it is reported).
    """
    params = log.initial_parameters
    cols, notes, valid = [], [], None
    for axis, key, kind in STICK_MAPS:
        ch = int(params.get(key, 0))
        if ch < 1:
            raise LogFormatError(f"{path}: input_rc: parameter {key} is {'missing' if key not in params else ch} "
                                 "(the stick is not mapped to an RC channel): pass --controls setpoint or motors")
        data, _ = topic(log, path, "input_rc", [f"values[{ch - 1}]"])
        pwm = np.asarray(data[f"values[{ch - 1}]"], np.float64)
        rc = {k: float(params.get(f"RC{ch}_{k}", d)) for k, d in PX4_RC_DEFAULTS.items()}
        cols.append(stick(pwm, rc["MIN"], rc["TRIM"], rc["MAX"], rc["REV"] < 0, kind))
        ok = (pwm > PWM_VALID[0]) & (pwm < PWM_VALID[1])
        valid = ok if valid is None else valid & ok
        notes.append(f"{axis} values[{ch - 1}] ({key} {ch}; {kind}, min/trim/max {rc['MIN']:g}/{rc['TRIM']:g}/"
                     f"{rc['MAX']:g}{', reversed' if rc['REV'] < 0 else ''}, RC{ch}_DZ "
                     f"{params.get(f'RC{ch}_DZ', 0):g} not applied)")
    if "rc_lost" in data:
        valid &= ~np.asarray(data["rc_lost"], bool)
    t, key = _clock(data, prefer_sample=False)
    return Stream("input_rc", t, np.stack(cols, axis=1), _where(path, "input_rc"), valid), \
        tuple(a for a, _, _ in STICK_MAPS), f"input_rc PWM [µs] -> [-1, 1]: {'; '.join(notes)}, at {key}"


def held_together(parts: list[Stream], name: str, path: str) -> Stream:
    """Streams on different clocks as one: each held (zero-order, causal) onto the union of their times.

    Times before every stream has a sample are left out: a control is only defined once all its parts are.
    """
    t = np.unique(np.concatenate([s.t for s in parts]))
    t = t[t >= max(s.t[0] for s in parts)]
    cols = [trajectory.hold_controls(t, s.t, s.x)[0] for s in parts]
    return Stream(name, t, np.concatenate(cols, axis=1), lambda i: f"{path}: {name} at t = {t[i]:.6f} s")


def setpoint_controls(log, path, skip: bool = False) -> tuple[Stream, tuple[str, ...], str, list]:
    """The controller's normalised torque (x, y, z) and thrust (x, y, z) setpoints, six channels.

    Each topic is checked before the two are held together (a NaN setpoint -- PX4's "motors of this
    axis stopped" -- names its topic and sample); returns the stream, names, mapping note and skipped.
    """
    got, skipped = [], []
    for name in CONTROL_LAYOUTS["setpoint"][0]:
        data, _ = topic(log, path, name, ["xyz[0]", "xyz[1]", "xyz[2]"], "the controller's setpoints",
                        "; nor actuator_controls_0, their topic before PX4 v1.14")
        t, _ = _clock(data, prefer_sample=False)
        s = Stream(name, t, _stack(data, ["xyz[0]", "xyz[1]", "xyz[2]"]), _where(path, name))
        s, bad = streams.checked(s, skip=skip, file=path)
        got.append(s)
        skipped += bad
    note = ("vehicle_torque_setpoint.xyz, vehicle_thrust_setpoint.xyz (normalised, body FRD), each held onto "
            "the union of their timestamps")
    return held_together(got, "setpoints", path), SETPOINT_NAMES, note, skipped


def actuator_controls(log, path) -> tuple[Stream, tuple[str, ...], str]:
    """The controller's outputs before PX4 v1.14 (``actuator_controls_0``) as the six setpoint channels.

    control[0..2] are the roll, pitch and yaw torques, control[3] the throttle in [0, 1]; newer PX4 publishes
    the same as vehicle_thrust_setpoint.xyz[2] = -throttle, and x, y thrust are zero on these vehicles.
    """
    name = "actuator_controls_0"
    data, _ = topic(log, path, name, [f"control[{i}]" for i in range(4)])
    c = _stack(data, [f"control[{i}]" for i in range(4)])
    zero = np.zeros(c.shape[0])
    u = np.stack([c[:, 0], c[:, 1], c[:, 2], zero, zero, -c[:, 3]], axis=1)
    t, key = _clock(data, prefer_sample=False)
    note = (f"{name}.control[0..2] as torque_x, y, z and -control[3] (throttle) as thrust_z, thrust_x and y zero "
            f"(normalised, body FRD; PX4 before v1.14), at {key}")
    return Stream(name, t, u, _where(path, name)), SETPOINT_NAMES, note


def motor_controls(log, path, layout) -> tuple[Stream, tuple[str, ...], str]:
    """Motor commands: ``actuator_motors.control`` (normalised) or ``actuator_outputs.output`` (the log's units).

    Only the channels in use: those a motor is configured on (not NaN throughout), or the first ``noutputs``.
    """
    name = layout[0]
    data, _ = topic(log, path, name, ["timestamp"])
    field = "control" if name == "actuator_motors" else "output"
    fields = [f for f in data if f.startswith(f"{field}[")]
    if name == "actuator_outputs" and "noutputs" in data:
        fields = fields[:max(int(np.max(data["noutputs"])), 1)]
    fields = [f for f in fields if np.any(np.isfinite(np.asarray(data[f], np.float64)))]
    if not fields:
        raise LogFormatError(f"{path}: {name}: no channel has a finite value (no motor configured)")
    t, key = _clock(data, prefer_sample=False)
    names = tuple(f"motor_{f[len(field) + 1:-1]}" for f in fields)
    unit = "normalised" if name == "actuator_motors" else "the log's units (PWM µs on hardware)"
    note = f"{name}.{', '.join(fields)} ({unit}), at {key}"
    return Stream(name, t, _stack(data, fields), _where(path, name)), names, note


def read_controls(log, path, controls: str, skip: bool) -> tuple[Stream, tuple[str, ...], str, list, str]:
    """The controls ``--controls`` asks for, the layout the log has; the last item says which was chosen."""
    source, layout = choose_controls(log, path, controls)
    bad = []
    if layout == ("manual_control_setpoint",):
        u, names, note = manual_controls(log, path)
    elif layout == ("input_rc",):
        u, names, note = rc_controls(log, path)
    elif layout == ("actuator_controls_0",):
        u, names, note = actuator_controls(log, path)
    elif source == "setpoint":
        u, names, note, bad = setpoint_controls(log, path, skip)
    else:
        u, names, note = motor_controls(log, path, layout)
    chosen = f"--controls {controls}" + (f": {source}" if controls == "auto" else "") + f" ({', '.join(layout)})"
    return u, names, note, bad, chosen


# --------------------------------------------------------------------------- one flight


def read_ulog_flight(path, controls: str = "auto", config: LogConfig = streams.DEFAULT_CONFIG,
                     skip: bool = False) -> LogFlight:
    """One ULog file -> a :class:`LogFlight` (PX4's attitude, local position, body rates, controls)."""
    path = os.fspath(path)
    log, skipped, warnings = load(path, STATE_TOPICS + CONTROL_TOPICS, skip)
    armed = armed_note(log, path)
    att, _ = topic(log, path, "vehicle_attitude", ["q[0]", "q[1]", "q[2]", "q[3]"], "the attitude")
    t, key_q = _clock(att, prefer_sample=True)
    q = Stream("vehicle_attitude", t, _stack(att, [f"q[{i}]" for i in range(4)]),
               _where(path, "vehicle_attitude"))
    pos, _ = topic(log, path, "vehicle_local_position", ["x", "y", "z", "vx", "vy", "vz"], "NED position, velocity")
    t, key_r = _clock(pos, prefer_sample=True)
    valid, flags = position_valid(pos, path)
    where = _where(path, "vehicle_local_position")
    r = Stream("vehicle_local_position", t, _stack(pos, ["x", "y", "z"]), where, valid)
    v = Stream("vehicle_local_position", t, _stack(pos, ["vx", "vy", "vz"]), where, valid)
    w, w_note = body_rates(log, path)
    u, names, u_note, bad, chosen = read_controls(log, path, controls, skip)
    skipped += bad
    valid_note = f", samples with {' or '.join(flags)} false invalid" if flags else ""
    mapping = {"r": f"vehicle_local_position.x, y, z [m], NED, at {key_r}{valid_note}",
               "q": f"vehicle_attitude.q (w, x, y, z), body FRD -> NED, at {key_q}",
               "v": f"vehicle_local_position.vx, vy, vz [m/s], NED, at {key_r}",
               "w": w_note, "u": u_note, "controls": chosen, "armed": armed}
    return LogFlight(file=path, name=streams.flight_name(path), maneuver=streams.maneuver_of(path, config), r=r, q=q,
                     v=v, w=w, u=u, control_names=names, velocity_frame="world", rate_frame="body", mapping=mapping,
                     warnings=tuple(warnings), skipped=tuple(skipped))


def import_ulog(src, *, controls: str = "auto", rate_hz: float = PROTOCOL.rate_hz, part_s: float = PROTOCOL.part_s,
                min_part_s: float = trajectory.MIN_PART_S, config: LogConfig = streams.DEFAULT_CONFIG,
                skip: bool = False, progress=None):
    """Import one ``.ulg`` log, or every ``.ulg`` of a directory; returns ``(parts, report)``."""
    streams.check_settings(rate_hz, part_s, min_part_s, config)
    if controls not in CONTROL_SOURCES:
        raise LogFormatError(f"--controls must be one of {', '.join(CONTROL_SOURCES)}, got {controls!r}")
    paths = streams.find_logs(src, (".ulg",), "ULog logs")
    return streams.import_logs(paths, lambda p: read_ulog_flight(p, controls, config, skip), src=os.fspath(src),
                               generator="helijax.data.ulog", rate_hz=rate_hz, part_s=part_s, min_part_s=min_part_s,
                               config=config, skip=skip, meta={"format": "ulog", "controls": controls},
                               progress=progress)
