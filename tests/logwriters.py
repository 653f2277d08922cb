"""Writers of the three log formats ``helijax import-log`` reads, for tests and the import benchmark.

Each writes a known trajectory (t, r NED, q scalar-first body -> NED, v and ω in
body FRD, controls) in the format's documented layout, so that an import can be
checked against the truth:

* :func:`write_csv` -- a CSV and its TOML column map, with unit and frame
  variants (deg, ft, ENU / FLU, xyzw, Euler) to exercise the conversions;
* :func:`write_dataflash` -- an ArduPilot DataFlash ``.bin``: FMT messages
  (packed with pymavlink's ``DFFormat``), PARM, then ATT, XKQ, XKF1, RATE and
  RCIN data messages;
* :func:`write_ulog` -- a PX4 ULog ``.ulg``: header, definitions (format and
  parameter messages) and data section (subscriptions and data messages).

They live with the tests, not in the library (helijax only reads logs).
Axis legend: T samples, C controls.
"""

from __future__ import annotations

import dataclasses
import os
import struct

import numpy as np
from pymavlink import DFReader

from helijax import rotations
from helijax.data import trajectory

# --------------------------------------------------------------------------- the known trajectory


@dataclasses.dataclass(frozen=True)
class Flight:
    """A trajectory in helijax's frames: t [T] s, r NED, q body -> NED, v and ω body FRD, u [T, C]."""

    t: np.ndarray
    r: np.ndarray
    q: np.ndarray
    v: np.ndarray
    w: np.ndarray
    u: np.ndarray

    def v_world(self):
        return trajectory.rotate_rows(self.q, self.v)


def toy_flight(parts, k: int, t0: float = 100.0, idle_s: float = 0.0) -> Flight:
    """Toy part ``k`` as a flight from ``t0``, after ``idle_s`` at rest on the ground (the logs' start)."""
    n = int(parts.length[k])
    arrays = [np.asarray(getattr(parts, f)[k, :n], np.float64) for f in "rqvwu"]
    rate = float(parts.rate_hz)
    m = int(round(idle_s * rate))
    if m:
        rest = [np.repeat(a[:1], m, axis=0) for a in arrays]
        rest[2][:] = 0.0  # at rest: no velocity, no rate, sticks at their first value
        rest[3][:] = 0.0
        arrays = [np.concatenate([a0, a]) for a0, a in zip(rest, arrays, strict=True)]
    t = t0 + np.arange(n + m) / rate
    return Flight(t, *arrays)


# --------------------------------------------------------------------------- CSV


def _enu(x_T3):
    return np.stack([x_T3[:, 1], x_T3[:, 0], -x_T3[:, 2]], axis=1)


def _flu(x_T3):
    return x_T3 * np.array([1.0, -1.0, -1.0])


Q_ENU_FROM_NED = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])  # the same rotation by π, its own inverse
Q_FRD_FROM_FLU = np.array([0.0, 1.0, 0.0, 0.0])


def csv_columns(fl: Flight, *, world: str = "NED", velocity: str = "NED", length_unit: str = "m",
                angle: str = "quaternion", angle_unit: str = "rad", rate_unit: str = "rad/s",
                order: str = "wxyz", control_names=("aileron", "elevator", "rudder", "collective")):
    """The CSV columns (name -> values) and the TOML map text of one variant of the logged quantities."""
    ft = {"m": 1.0, "ft": 1 / 0.3048}[length_unit]
    deg = {"rad": 1.0, "deg": 180 / np.pi}
    q = fl.q
    if world == "ENU":
        q = np.asarray(rotations.multiply(Q_ENU_FROM_NED, rotations.multiply(q, Q_FRD_FROM_FLU)), np.float64)
    r = _enu(fl.r) if world == "ENU" else fl.r
    body = _flu if world == "ENU" else (lambda x: x)
    v = {"NED": fl.v_world(), "ENU": _enu(fl.v_world()), "body": body(fl.v)}[velocity]
    w = body(fl.w)
    cols = {"time_s": fl.t}
    cols.update({f"pos_{a}": r[:, i] * ft for i, a in enumerate("xyz")})
    if angle == "quaternion":
        qq = q[:, [1, 2, 3, 0]] if order == "xyzw" else q
        names = ["q_" + c for c in order]
        cols.update({n: qq[:, i] for i, n in enumerate(names)})
        att = f'quaternion = {names!r}\norder = "{order}"'.replace("'", '"')
    else:
        e = np.stack(trajectory.bucketed(rotations.to_euler, q), axis=1) * deg[angle_unit]
        names = ["roll", "pitch", "yaw"]
        cols.update({n: e[:, i] for i, n in enumerate(names)})
        att = f'euler = ["roll", "pitch", "yaw"]\nunit = "{angle_unit}"'
    cols.update({f"vel_{a}": v[:, i] * ft for i, a in enumerate("xyz")})
    cols.update({f"gyro_{a}": w[:, i] * deg[angle_unit if rate_unit == "deg/s" else "rad"] for i, a in
                 enumerate("xyz")})
    cols.update({f"stick_{i}": fl.u[:, i] for i in range(fl.u.shape[1])})
    speed = {"m": "m/s", "ft": "ft/s"}[length_unit]
    rate = rate_unit
    controls = "\n".join(f'{n} = "stick_{i}"' for i, n in enumerate(control_names))
    toml = f"""# written by tests/logwriters.py
[time]
column = "time_s"
unit = "s"

[position]
columns = ["pos_x", "pos_y", "pos_z"]
unit = "{length_unit}"
frame = "{world}"

[attitude]
{att}
frame = "{world}"

[velocity]
columns = ["vel_x", "vel_y", "vel_z"]
unit = "{speed}"
frame = "{velocity}"

[rates]
columns = ["gyro_x", "gyro_y", "gyro_z"]
unit = "{rate}"
frame = "body"

[controls]
{controls}
"""
    return cols, toml


def write_csv(path, cols: dict, *, delimiter: str = ",", every: dict | None = None) -> None:
    """Write ``cols`` as a CSV with a header; ``every[prefix] = k`` fills those columns on every k-th row only."""
    names = list(cols)
    mat = np.stack([np.asarray(cols[n], np.float64) for n in names], axis=1)
    text = [[f"{x:.10g}" for x in row] for row in mat]
    for prefix, k in (every or {}).items():
        for j, n in enumerate(names):
            if n.startswith(prefix):
                for i in range(len(text)):
                    if i % k:
                        text[i][j] = ""
    with open(path, "w") as fh:
        fh.write(delimiter.join(names) + "\n")
        fh.write("\n".join(delimiter.join(row) for row in text) + "\n")


# --------------------------------------------------------------------------- DataFlash


# ArduPilot's own format strings and labels (libraries/*/LogStructure.h); FMT describes itself.
DF_FORMATS = {
    "FMT": (128, "BBnNZ", "Type,Length,Name,Format,Columns"),
    "PARM": (64, "QNff", "TimeUS,Name,Value,Default"),
    "ATT": (65, "QffffffB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,AEKF"),
    "XKQ": (66, "QBffff", "TimeUS,C,Q1,Q2,Q3,Q4"),
    "XKF1": (67, "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "RATE": (68, "Qffffffffffff", "TimeUS,RDes,R,ROut,PDes,P,POut,YDes,Y,YOut,ADes,A,AOut"),
    "RCIN": (69, "QHHHHHHHHHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6,C7,C8,C9,C10,C11,C12,C13,C14"),
    "IMU": (70, "QBffffffIIfBBHH", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz"),
    # ArduPilot before 3.6: the first EKF's message, XKF1's fields without the core C
    "EKF1": (71, "QccCfffffffccce", "TimeUS,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH"),
    "EV": (72, "QB", "TimeUS,Id"),
    "MSG": (73, "QZ", "TimeUS,Message"),
}
# The same messages as older firmware logged them: ArduCopter 3.3's EV had no time, its RATE other names.
DF_OLD_FORMATS = {"EV": (72, "B", "Id"),
                  "RATE": (68, "Qfffffffff", "TimeUS,RllDes,Rll,RllOut,PitDes,Pit,PitOut,YawDes,Yaw,YawOut")}


class DataFlashWriter:
    """Packs DataFlash messages: ``0xA3 0x95 <type>`` then the fields as the message's FMT says."""

    def __init__(self, names=tuple(DF_FORMATS), formats=None):
        self.fmts = {}
        for name in names:
            typ, fmt, cols = {**DF_FORMATS, **(formats or {})}[name]
            size = 3 + struct.calcsize(DFReader.DFFormat(typ, name, 0, fmt, cols).msg_struct)
            self.fmts[name] = DFReader.DFFormat(typ, name, size, fmt, cols)
        self.chunks = [self.message("FMT", [f.type, f.len, n.encode(), f.format.encode(), ",".join(f.columns).encode()])
                       for n, f in self.fmts.items()]

    def message(self, name: str, values) -> bytes:
        f = self.fmts[name]
        return bytes([0xA3, 0x95, f.type]) + struct.pack(f.msg_struct, *values)

    def many(self, name: str, columns: dict) -> np.ndarray:
        """Messages of one type as a ``[n, len]`` uint8 array (fields in FMT order; multipliers applied)."""
        f = self.fmts[name]
        dt = np.dtype([(c, DF_NUMPY[ch]) for c, ch in zip(f.columns, f.format, strict=True)])
        n = len(next(iter(columns.values())))
        rec = np.zeros(n, dt)
        for c, ch in zip(f.columns, f.format, strict=True):
            if c in columns and dt[c].kind == "S":
                rec[c] = columns[c]
            elif c in columns:
                x = np.asarray(columns[c], np.float64)
                mult = DFReader.FORMAT_TO_STRUCT[ch][1]
                rec[c] = np.round(x / mult) if mult else (np.round(x) if dt[c].kind in "iu" else x)
        head = np.tile(np.array([0xA3, 0x95, f.type], np.uint8), (n, 1))
        return np.concatenate([head, rec.view(np.uint8).reshape(n, -1)], axis=1)


DF_NUMPY = {"B": "u1", "b": "i1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "f": "<f4", "d": "<f8",
            "Q": "<u8", "q": "<i8", "c": "<i2", "C": "<u2", "e": "<i4", "E": "<u4", "L": "<i4", "M": "u1",
            "n": "S4", "N": "S16", "Z": "S64"}

RC_DEFAULT = {"MIN": 1100.0, "TRIM": 1500.0, "MAX": 1900.0}


def pwm_of(u_T, lo, trim, hi, reversed_=False, kind="angle"):
    """The PWM [µs] that ArduPilot maps to the stick values ``u_T`` in [-1, 1] (the inverse of the importer)."""
    u = -u_T if reversed_ else u_T
    if kind == "range":  # collective / throttle: [-1, 1] <- [min, max]
        return lo + 0.5 * (u + 1.0) * (hi - lo)
    return np.where(u >= 0, trim + u * (hi - trim), trim + u * (trim - lo))


def write_dataflash(path, fl: Flight, *, params: dict | None = None, rcmap=(1, 2, 3, 4), every: dict | None = None,
                    attitude: str = "XKQ", heli: bool = True, extra: bytes = b"", truncate: int = 0,
                    cores=(0,), imu: bool = False, omit=(), write_params: bool = True, edit=None,
                    ekf: str = "XKF1", events=(), firmware: str = "", old=()) -> None:
    """Write ``fl`` as a DataFlash log: FMT, PARM (RC calibration, RCMAP), then the data messages in time order.

    ``fl.u`` columns are roll, pitch, yaw in [-1, 1] and collective in [-1, 1]; they are written as RCIN
    PWM on the channels ``rcmap`` (roll, pitch, throttle, yaw) names. ``every[name] = k`` writes that message
    on every k-th sample only; ``omit`` leaves messages out; ``edit(name, columns)`` may change a message's
    columns before they are packed. ``truncate`` cuts that many bytes off the end; ``extra`` is appended first.
    ``ekf`` names the position and velocity message (``EKF1``: older ArduPilot, no core field). ``events``:
    ``(t [s], id)`` EV messages; ``firmware``: a MSG message naming it (``ArduCopter V3.3``); ``old``: messages
    written in their older layout (``DF_OLD_FORMATS``: an untimed EV, RATE's Rll, Pit, Yaw).
    """
    params = dict(params or {})
    w = DataFlashWriter(formats={n: DF_OLD_FORMATS[n] for n in old})
    t_us = np.round(fl.t * 1e6).astype(np.int64)
    names = ("RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW")
    par = {n: float(c) for n, c in zip(names, rcmap, strict=True)}
    par.update({"H_COL_MAX": 1750.0} if heli else {})
    par.update(params)
    body = [w.message("PARM", [int(t_us[0]) - 1000, k.encode(), v, 0.0]) for k, v in par.items()]
    every = every or {}
    rows = []

    def add(name, cols):
        if name in omit:
            return
        cols = edit(name, dict(cols)) if edit else cols
        k = every.get(name, 1)
        sel = {c: np.asarray(x)[::k] for c, x in cols.items()}
        rows.append((sel["TimeUS"], w.many(name, sel)))

    v_ned = fl.v_world()
    euler = np.degrees(np.stack(trajectory.bucketed(rotations.to_euler, fl.q), axis=1))
    if attitude == "ATT":
        add("ATT", {"TimeUS": t_us, "Roll": euler[:, 0], "Pitch": euler[:, 1], "Yaw": np.mod(euler[:, 2], 360.0)})
    for c in cores:
        if attitude == "XKQ":
            add("XKQ", {"TimeUS": t_us, "C": np.full(len(t_us), c), **{f"Q{i + 1}": fl.q[:, i] for i in range(4)}})
        add(ekf, {"TimeUS": t_us, "C": np.full(len(t_us), c), "Roll": euler[:, 0], "Pitch": euler[:, 1],
                     "Yaw": np.mod(euler[:, 2], 360.0), "VN": v_ned[:, 0], "VE": v_ned[:, 1], "VD": v_ned[:, 2],
                     "PN": fl.r[:, 0], "PE": fl.r[:, 1], "PD": fl.r[:, 2]})
    wd = np.degrees(fl.w)
    rate = ("Rll", "Pit", "Yaw") if "RATE" in old else ("R", "P", "Y")
    add("RATE", {"TimeUS": t_us, **{c: wd[:, j] for j, c in enumerate(rate)}})
    if events:
        ev_us = np.array([round(t * 1e6) for t, _ in events], np.int64)
        cols = {"TimeUS": ev_us, "Id": np.array([i for _, i in events])}
        # an untimed EV still goes where its time puts it in the file (the writer sorts by the time given)
        rows.append((ev_us, w.many("EV", cols)))
    if firmware:
        rows.append((t_us[:1] - 500, w.many("MSG", {"TimeUS": t_us[:1] - 500, "Message": [firmware.encode()]})))
    if imu:
        add("IMU", {"TimeUS": t_us, "I": np.zeros(len(t_us)), "GyrX": fl.w[:, 0], "GyrY": fl.w[:, 1],
                    "GyrZ": fl.w[:, 2], "AccZ": np.full(len(t_us), -9.81)})
    rc = {"TimeUS": t_us}
    for j, (axis, ch) in enumerate(zip(("roll", "pitch", "yaw", "collective"), (rcmap[0], rcmap[1], rcmap[3],
                                                                                  rcmap[2]), strict=True)):
        lo = par.get(f"RC{ch}_MIN", RC_DEFAULT["MIN"])
        trim = par.get(f"RC{ch}_TRIM", RC_DEFAULT["TRIM"])
        hi = par.get(f"RC{ch}_MAX", RC_DEFAULT["MAX"])
        rev = bool(par.get(f"RC{ch}_REVERSED", 0.0))
        rc[f"C{ch}"] = pwm_of(fl.u[:, j], lo, trim, hi, rev, "range" if axis == "collective" else "angle")
    add("RCIN", rc)
    data = b"".join(w.chunks) + (b"".join(body) if write_params else b"") + interleave(rows) + extra
    with open(path, "wb") as fh:
        fh.write(data[: len(data) - truncate] if truncate else data)


def interleave(rows) -> bytes:
    """Messages of several types (``[(t [n_i], bytes [n_i, len_i])]``) as one stream in time order.

    A stable sort keeps messages of the same time in the order of ``rows``.
    """
    t = np.concatenate([ti for ti, _ in rows])
    size = np.concatenate([np.full(len(ti), b.shape[1]) for ti, b in rows])
    order = np.argsort(t, kind="stable")
    start = np.empty(len(t), np.int64)
    start[order] = np.concatenate([[0], np.cumsum(size[order])[:-1]])
    out = np.zeros(int(size.sum()), np.uint8)
    first = 0
    for ti, b in rows:
        s0 = start[first:first + len(ti)]
        out[s0[:, None] + np.arange(b.shape[1])] = b
        first += len(ti)
    return out.tobytes()


# --------------------------------------------------------------------------- ULog


ULOG_MAGIC = b"ULog\x01\x12\x35"
ULOG_TYPES = {"uint64_t": "<u8", "float": "<f4", "bool": "u1", "uint8_t": "u1", "uint16_t": "<u2", "int32_t": "<i4"}


def _ulog_msg(kind: str, payload: bytes) -> bytes:
    """One ULog message: ``uint16 size``, ``uint8 type`` (an ASCII letter), then the payload."""
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def _ulog_fields(fields):
    """``[(type, name)]`` -> the format string's fields and a packed NumPy dtype (``float[4] q`` -> q[4])."""
    parts, dt = [], []
    for typ, name in fields:
        base, _, count = typ.partition("[")
        parts.append(f"{typ} {name};")
        n = int(count.rstrip("]")) if count else 0
        dt.append((name, ULOG_TYPES[base], (n,)) if n else (name, ULOG_TYPES[base]))
    return "".join(parts), np.dtype(dt)


# the PX4 topics helijax reads, with the fields it reads (msg/*.msg of PX4-Autopilot), in a packed order
ULOG_TOPICS = {
    "vehicle_attitude": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[4]", "q")],
    "vehicle_local_position": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float", "x"),
                               ("float", "y"), ("float", "z"), ("float", "vx"), ("float", "vy"), ("float", "vz"),
                               ("bool", "xy_valid"), ("bool", "z_valid"), ("bool", "v_xy_valid"),
                               ("bool", "v_z_valid")],
    "vehicle_angular_velocity": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[3]", "xyz")],
    "manual_control_setpoint": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float", "roll"),
                                ("float", "pitch"), ("float", "yaw"), ("float", "throttle"), ("bool", "valid")],
    "vehicle_torque_setpoint": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[3]", "xyz")],
    "vehicle_thrust_setpoint": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[3]", "xyz")],
    "vehicle_status": [("uint64_t", "timestamp"), ("uint8_t", "arming_state")],
    # the layouts of older PX4 (before v1.11 / v1.14) and the other sources of rates and controls
    "actuator_controls_0": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[8]", "control")],
    "sensor_combined": [("uint64_t", "timestamp"), ("float[3]", "gyro_rad")],
    "input_rc": [("uint64_t", "timestamp"), ("uint16_t[18]", "values"), ("bool", "rc_lost")],
    "actuator_motors": [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"), ("float[12]", "control")],
}
# vehicle_attitude before PX4 v1.11: the body rates ride along with q, and there is no timestamp_sample
ULOG_OLD_ATTITUDE = [("uint64_t", "timestamp"), ("float", "rollspeed"), ("float", "pitchspeed"),
                     ("float", "yawspeed"), ("float[4]", "q")]


def ulog_data(fl: Flight, controls: str = "manual") -> dict:
    """Topic -> ``{field: [T] or [T, k]}`` of ``fl`` (timestamps in µs; setpoint controls are u's 6 columns)."""
    t_us = np.round(fl.t * 1e6).astype(np.int64)
    ones = np.ones(len(t_us), bool)
    v = fl.v_world()
    out = {
        "vehicle_attitude": {"timestamp": t_us + 500, "timestamp_sample": t_us, "q": fl.q},
        "vehicle_local_position": {"timestamp": t_us + 500, "timestamp_sample": t_us, "x": fl.r[:, 0],
                                   "y": fl.r[:, 1], "z": fl.r[:, 2], "vx": v[:, 0], "vy": v[:, 1], "vz": v[:, 2],
                                   "xy_valid": ones, "z_valid": ones, "v_xy_valid": ones, "v_z_valid": ones},
        "vehicle_angular_velocity": {"timestamp": t_us + 500, "timestamp_sample": t_us, "xyz": fl.w},
    }
    if controls == "manual":
        out["manual_control_setpoint"] = {"timestamp": t_us, "timestamp_sample": t_us - 2000,
                                          "roll": fl.u[:, 0], "pitch": fl.u[:, 1], "yaw": fl.u[:, 2],
                                          "throttle": fl.u[:, 3], "valid": ones}
    else:
        out["vehicle_torque_setpoint"] = {"timestamp": t_us, "timestamp_sample": t_us - 2000, "xyz": fl.u[:, :3]}
        out["vehicle_thrust_setpoint"] = {"timestamp": t_us, "timestamp_sample": t_us - 2000, "xyz": fl.u[:, 3:6]}
    return out


def ulog_old_layout(data: dict, fl: Flight) -> dict:
    """``data`` (:func:`ulog_data`, setpoint controls) as older PX4 logs it: rates in vehicle_attitude, the
    controller's outputs in actuator_controls_0 (torques, then the throttle -thrust_z), and the vehicle armed.

    Write it with ``topics={"vehicle_attitude": ULOG_OLD_ATTITUDE}``.
    """
    out = {k: v for k, v in data.items() if k not in ("vehicle_angular_velocity", "vehicle_torque_setpoint",
                                                      "vehicle_thrust_setpoint")}
    att = data["vehicle_attitude"]
    out["vehicle_attitude"] = {"timestamp": att["timestamp_sample"], "q": att["q"], "rollspeed": fl.w[:, 0],
                               "pitchspeed": fl.w[:, 1], "yawspeed": fl.w[:, 2]}
    t_us = data["vehicle_torque_setpoint"]["timestamp"]
    control = np.zeros((len(t_us), 8))
    control[:, :3], control[:, 3] = fl.u[:, :3], -fl.u[:, 5]
    out["actuator_controls_0"] = {"timestamp": t_us, "timestamp_sample": t_us, "control": control}
    out["vehicle_status"] = armed_status(t_us)
    return out


def armed_status(t_us, armed: bool = True) -> dict:
    """vehicle_status at 2 Hz over ``t_us``: arming_state 2 (ARMED) from the second sample on, or 1 throughout."""
    t = np.asarray(t_us)[::50]
    state = np.full(len(t), 1, np.uint8)
    state[1:] = 2 if armed else 1
    return {"timestamp": t, "arming_state": state}


def write_ulog(path, data: dict, *, topics=None, extra: bytes = b"", truncate: int = 0, dropout_after: int = -1,
               params: dict | None = None) -> None:
    """Write topics (``{topic: {field: values}}``, :func:`ulog_data`) as a ULog file, messages in time order.

    ``topics`` overrides a topic's field list (e.g. the deprecated x, y, z, r sticks);
    ``dropout_after`` writes a dropout message after about that many bytes of data messages.
    """
    topics = {**ULOG_TOPICS, **(topics or {})}
    start = int(min(int(np.min(d["timestamp"])) for d in data.values()))
    out = [ULOG_MAGIC, struct.pack("<BQ", 1, start)]
    out.append(_ulog_msg("B", bytes(8) + bytes(8) + bytes(24)))  # flag bits: nothing set
    for name in data:
        spec, _ = _ulog_fields(topics[name])
        out.append(_ulog_msg("F", f"{name}:{spec}".encode()))
    key = b"char[5] sys_name"
    out.append(_ulog_msg("I", bytes([len(key)]) + key + b"PX4\x00\x00"))
    for k, v in (params or {}).items():
        key = f"float {k}".encode()
        out.append(_ulog_msg("P", bytes([len(key)]) + key + struct.pack("<f", v)))
    msgs = []
    for msg_id, (name, fields) in enumerate(data.items()):
        out.append(_ulog_msg("A", struct.pack("<BH", 0, msg_id) + name.encode()))
        _, dt = _ulog_fields(topics[name])
        n = len(fields["timestamp"])
        rec = np.zeros(n, dt)
        for f in dt.names:
            rec[f] = fields[f]
        head = np.zeros(n, np.dtype([("size", "<u2"), ("type", "u1"), ("id", "<u2")]))
        head["size"], head["type"], head["id"] = dt.itemsize + 2, ord("D"), msg_id
        blob = np.concatenate([head.view(np.uint8).reshape(n, -1), rec.view(np.uint8).reshape(n, -1)], axis=1)
        msgs.append((np.asarray(fields["timestamp"], np.int64), blob))
    body = interleave(msgs)
    if dropout_after >= 0:  # after that many bytes of data messages, rounded to a message boundary
        cut = _message_boundary(body, dropout_after)
        body = body[:cut] + _ulog_msg("O", struct.pack("<H", 250)) + body[cut:]
    data_bytes = b"".join(out) + body + extra
    with open(os.fspath(path), "wb") as fh:
        fh.write(data_bytes[: len(data_bytes) - truncate] if truncate else data_bytes)


def _message_boundary(body: bytes, at: int) -> int:
    """The offset of the first ULog message that starts at or after byte ``at`` of a data section."""
    pos = 0
    while pos < min(at, len(body)):
        pos += 3 + struct.unpack_from("<H", body, pos)[0]
    return pos


# --------------------------------------------------------------------------- checking an import


def toy_index(parts, p: int, idle_s: float = 0.0, rate_hz: float = 100.0) -> tuple[int, np.ndarray]:
    """Toy part number (from the flight name ``<name>_<k>``) and toy sample index of each sample of part ``p``."""
    k = int(parts.source[p].split("/")[0].rsplit("_", 1)[1])
    return k, np.round((parts.t[p] - idle_s) * rate_hz).astype(int)


def round_trip_errors(parts, toy, idle_s: float = 0.0, u_true=None) -> dict:
    """Max |error| of v, ω, u and of f̃ (interior samples) against the toy, and the RMS of f̃ − f_true, per part."""
    err = {"v": 0.0, "w": 0.0, "u": 0.0, "f_obs": 0.0}
    f_true = []
    for p in range(parts.num_parts):
        k, idx = toy_index(parts, p, idle_s)
        u = toy.u[k] if u_true is None else u_true[k]
        err["v"] = max(err["v"], float(np.abs(parts.v[p] - toy.v[k, idx]).max()))
        err["w"] = max(err["w"], float(np.abs(parts.w[p] - toy.w[k, idx]).max()))
        err["u"] = max(err["u"], float(np.abs(parts.u[p] - u[idx]).max()))
        err["f_obs"] = max(err["f_obs"], float(np.abs(parts.f_obs[p, 1:-1] - toy.f_obs[k, idx[1:-1]]).max()))
        f_true.append(parts.f_obs[p] - toy.f_true[k, idx])
    err["f_true_rms"] = np.sqrt(np.mean(np.concatenate(f_true) ** 2, axis=0))
    return err
