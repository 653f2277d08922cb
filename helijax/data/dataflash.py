"""ArduPilot DataFlash logs (``.bin``) -> :class:`~helijax.data.dataset.Parts` (``import-log --format dataflash``).

A front end on :mod:`helijax.data.streams`. pymavlink's ``DFReader`` reads the
log's format table (FMT, with FMTU multipliers) and indexes every message;
the messages helijax needs are then decoded with NumPy, a whole message type
at a time, with DFReader's field layouts and multipliers. Which messages give
what (``data_specs/logs.md`` cites ArduPilot's definitions):

* attitude: the EKF's quaternion ``XKQ`` (EKF3) / ``NKQ`` (EKF2), Q1..Q4
  scalar first, body -> NED; or ``ATT`` Roll, Pitch, Yaw [deg] (Z-Y-X);
* NED position and velocity: ``XKF1`` / ``NKF1`` PN, PE, PD [m] and VN, VE, VD [m/s];
* body rates: ``RATE`` R, P, Y [deg/s], or the gyro ``IMU`` GyrX..Z [rad/s];
* sticks: ``RCIN`` C1..C14 [PWM µs], the channels of ``RCMAP_ROLL``,
  ``RCMAP_PITCH``, ``RCMAP_YAW`` and ``RCMAP_THROTTLE`` (the collective of a
  TradHeli), normalised to [-1, 1] with the log's ``PARM`` values
  ``RCn_MIN``, ``RCn_TRIM``, ``RCn_MAX``, ``RCn_REVERSED`` as ArduPilot does;
* the flight: ``EV`` events ARMED/DISARMED and NOT_LANDED/LAND_COMPLETE; only armed, airborne time is
  imported, and a log without a flight (never armed, never off the ground, an EKF without a position or
  diverged to its state limits) is one line saying which.

Every message's own ``TimeUS`` is its time. The file must be whole: a
truncated last message or bytes that are not a message are an error naming the
byte (or, with ``skip``, are listed and left out). Axis legend: n messages of one type.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from pymavlink import DFReader

from helijax import rotations
from helijax.configs import PROTOCOL
from helijax.data import flight_windows, streams, trajectory
from helijax.data.streams import LogConfig, LogFlight, LogFormatError, Stream

HEAD = bytes([0xA3, 0x95])  # every DataFlash message starts with these two bytes, then its type
# ArduPilot's defaults when a log lacks a parameter (RC_Channel.cpp, RCMapper): channels 1-4, 1100/1500/1900 µs
RCMAP_DEFAULTS = {"RCMAP_ROLL": 1, "RCMAP_PITCH": 2, "RCMAP_YAW": 4, "RCMAP_THROTTLE": 3}
RC_DEFAULTS = {"MIN": 1100.0, "TRIM": 1500.0, "MAX": 1900.0, "REVERSED": 0.0}
# ArduPilot's limits of a valid pulse (RC_MIN_LIMIT_PWM, RC_MAX_LIMIT_PWM): outside them there is no RC signal
PWM_VALID = (800.0, 2200.0)
ATTITUDE_SOURCES = ("auto", "XKQ", "NKQ", "ATT")
RATE_SOURCES = ("auto", "RATE", "IMU")
# struct codes of DFReader.FORMAT_TO_STRUCT -> NumPy (little-endian, packed)
NUMPY_CODES = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "q": "<i8", "Q": "<u8",
               "f": "<f4", "d": "<f8", "e": "<f2"}


@dataclasses.dataclass(frozen=True)
class DataFlashOptions:
    """Which messages give the states (``auto``: the EKF's own attitude, RATE for rates)."""

    attitude: str = "auto"  # auto | XKQ | NKQ | ATT
    rates: str = "auto"  # auto | RATE | IMU
    ekf_core: int = 0  # the EKF core (lane) whose XKF1/XKQ messages are read (field C)
    imu: int = 0  # the IMU instance (field I) for --rates IMU

    def check(self) -> None:
        if self.attitude not in ATTITUDE_SOURCES:
            raise LogFormatError(f"--attitude must be one of {', '.join(ATTITUDE_SOURCES)}, got {self.attitude!r}")
        if self.rates not in RATE_SOURCES:
            raise LogFormatError(f"--rates must be one of {', '.join(RATE_SOURCES)}, got {self.rates!r}")
        for flag, value in (("--ekf-core", self.ekf_core), ("--imu", self.imu)):
            if not (isinstance(value, int) and 0 <= value < 256):
                raise LogFormatError(f"{flag} must be an integer in [0, 255], got {value!r}")


DEFAULT_OPTIONS = DataFlashOptions()


# --------------------------------------------------------------------------- the file and its messages


class _Index(DFReader.DFReader_binary):
    """pymavlink's DataFlash reader for its format table and message index only, without its wall clock.

    ``DFReader_binary`` also works out a wall-clock time base (``init_clock``);
    in a log without a GPS message that walks every message in Python, minutes
    for an hour of log. helijax reads each message's own TimeUS instead.
    """

    def init_clock(self):
        self.clock = None


@dataclasses.dataclass(frozen=True)
class DataFlashLog:
    """A log's bytes, its formats by name (DFReader's ``DFFormat``) and the offset of every message of each."""

    path: str
    data: np.ndarray  # [bytes] uint8
    formats: dict
    offsets: dict  # name -> [n] int64, the byte where each message starts (its 0xA3 0x95 header)
    skipped: tuple  # [file, where, problem] of what was left out (with skip)
    repeats: tuple = ()  # (name, count) of messages left out as byte-for-byte copies of the one before


    def has(self, name: str) -> bool:
        return name in self.offsets and self.offsets[name].size > 0


def _read_index(path: str) -> _Index:
    head = streams.read_head(path, 3)
    if head[:2] != HEAD:
        raise LogFormatError(f"{path}: byte 0: not a DataFlash log (it does not start with a message header "
                             f"0xA3 0x95, but 0x{head[:2].hex()})")
    try:
        with streams.quiet():  # it prints a line per stray byte; _integrity names the first one
            return _Index(path, zero_time_base=True)
    except Exception as e:  # pymavlink raises bare Exceptions on a broken FMT
        raise LogFormatError(f"{path}: not a readable DataFlash log ({type(e).__name__}: {e})") from None


def _integrity(path: str, size: int, formats: dict, offsets: dict, skip: bool) -> tuple[dict, list]:
    """Every byte in exactly one whole message; a cut-off last message or stray bytes are problems.

    Returns the offsets of whole messages and ``[file, where, problem]`` of what is not.
    """
    names = [n for n in offsets if offsets[n].size]
    start = np.concatenate([offsets[n] for n in names])
    kind = np.concatenate([np.full(offsets[n].size, j) for j, n in enumerate(names)])
    length = np.array([formats[n].len for n in names])[kind]
    order = np.argsort(start, kind="stable")
    start, length, kind = start[order], length[order], kind[order]
    end = start + length
    bad = []
    if start[0] > 0:
        bad.append([path, "byte 0", f"{start[0]} bytes before the first message are not a DataFlash message"])
    holes = np.flatnonzero(start[1:] != end[:-1])
    for i in holes[:20]:
        bad.append([path, f"byte {end[i]}", f"{start[i + 1] - end[i]} bytes between two messages are not a "
                    "DataFlash message (corrupt log)"])
    if end[-1] > size:
        bad.append([path, f"byte {start[-1]}", f"the last message ({names[kind[-1]]}, {length[-1]} bytes) is cut off "
                    f"after {size - start[-1]} bytes (truncated log)"])
    elif end[-1] < size:
        bad.append([path, f"byte {end[-1]}", f"{size - end[-1]} bytes after the last message are not a DataFlash "
                    "message"])
    if bad and not skip:
        hint = f" (pass {streams.SKIP_HINT})"
        raise LogFormatError(f"{bad[0][0]}: {bad[0][1]}: {bad[0][2]}{hint}")
    whole = {n: o[o + formats[n].len <= size] for n, o in offsets.items()}
    return whole, bad


def open_log(path, skip: bool = False) -> DataFlashLog:
    """Index a DataFlash log with DFReader and check that it is whole."""
    path = os.fspath(path)
    idx = _read_index(path)
    try:
        formats = {f.name: f for f in idx.formats.values()}
        offsets = {idx.formats[t].name: np.asarray(idx.offsets[t], np.int64) for t in idx.formats
                   if t < len(idx.offsets)}
    finally:
        idx.close()
    data = np.fromfile(path, np.uint8)
    offsets, bad = _integrity(path, data.size, formats, offsets, skip)
    offsets, repeats = _without_repeats(data, formats, offsets)
    return DataFlashLog(path, data, formats, offsets, tuple(bad), repeats)


def _without_repeats(data: np.ndarray, formats: dict, offsets: dict) -> tuple[dict, tuple]:
    """Leave out a timed message that repeats the one before of its type byte for byte (its time included).

    ArduCopter 3.3 sometimes writes the same EKF1, ATT, AHR2 message twice in a row: a copy, not a second
    sample (a different message with the same time stays, and is a duplicate timestamp).
    """
    out, repeats = {}, []
    for name, o in offsets.items():
        fmt = formats.get(name)
        if o.size < 2 or fmt is None or not ({"TimeUS", "TimeMS"} & set(fmt.columns)):
            out[name] = o
            continue
        dt, _ = _dtype(fmt)
        tcol = "TimeUS" if "TimeUS" in fmt.columns else "TimeMS"
        at, size = dt.fields[tcol][1] + 3, dt.fields[tcol][0].itemsize
        t = data[o[:, None] + at + np.arange(size)]
        same = np.flatnonzero(np.all(t[1:] == t[:-1], axis=1)) + 1  # only messages of one time can be copies
        span = np.arange(fmt.len)
        copy = np.zeros(o.size, bool)
        copy[same[np.all(data[o[same][:, None] + span] == data[o[same - 1][:, None] + span], axis=1)]] = True
        out[name] = o[~copy]
        if copy.any():
            repeats.append((name, int(copy.sum())))
    return out, tuple(repeats)


def _dtype(fmt) -> tuple[np.dtype, list]:
    """The packed NumPy layout of a message type and each field's multiplier (DFReader's table)."""
    fields, mults = [], []
    for col, ch in zip(fmt.columns, fmt.format, strict=True):
        code, mult, _ = DFReader.FORMAT_TO_STRUCT[ch]
        fields.append((col, f"S{code[:-1]}" if code.endswith("s") else NUMPY_CODES[code]))
        mults.append(mult)
    return np.dtype(fields), mults


def decode(log: DataFlashLog, name: str, columns) -> dict:
    """Fields of every message ``name`` as float64 arrays ``[n]``, multipliers applied (strings stay bytes)."""
    fmt = log.formats[name]
    dt, mults = _dtype(fmt)
    if dt.itemsize != fmt.len - 3:
        raise LogFormatError(f"{log.path}: the FMT of {name} gives {fmt.len} bytes, but its format "
                             f"{fmt.format!r} packs {dt.itemsize + 3}")
    start = log.offsets[name] + 3
    out = {}
    for col in columns:
        if col not in dt.names:
            raise LogFormatError(f"{log.path}: {name} messages have no field {col!r} (fields: {', '.join(dt.names)})")
        field, at = dt.fields[col][:2]
        # gather one field of every message (a field at a time keeps the index array small)
        x = log.data[(start + at)[:, None] + np.arange(field.itemsize)].reshape(-1).view(field)
        mult = mults[dt.names.index(col)]
        if x.dtype.kind == "S":
            out[col] = x
        elif mult is None:
            out[col] = x.astype(np.float64)
        else:  # as DFReader: dividing by 1/mult is exact for the 0.01 and 1e-7 multipliers
            out[col] = x.astype(np.float64) / (1.0 / mult) if 0 < mult < 1 else x.astype(np.float64) * mult
    return out


def _time_field(log: DataFlashLog, name: str) -> tuple[str, float]:
    cols = log.formats[name].columns
    if "TimeUS" in cols:
        return "TimeUS", 1e-6
    if "TimeMS" in cols:
        return "TimeMS", 1e-3
    raise LogFormatError(f"{log.path}: {name} messages have no TimeUS (or TimeMS) field")


def messages(log: DataFlashLog, name: str, columns, instance: tuple[str, int] | None = None, why: str = ""):
    """``(t [n] s, {field: [n]}, where, label)`` of the messages ``name`` (of one instance, e.g. ``("C", 0)``)."""
    if not log.has(name):
        raise LogFormatError(f"{log.path}: no {name} message{' (' + why + ')' if why else ''}")
    tcol, scale = _time_field(log, name)
    extra = [instance[0]] if instance and instance[0] in log.formats[name].columns else []
    got = decode(log, name, [tcol, *columns, *extra])
    sel = np.arange(got[tcol].size)
    label = name
    if extra:
        sel = np.flatnonzero(got[extra[0]] == instance[1])
        label = f"{name}[{extra[0]}={instance[1]}]"
        if sel.size == 0:
            found = sorted({int(c) for c in got[extra[0]]})
            raise LogFormatError(f"{log.path}: no {name} message with {extra[0]} = {instance[1]} "
                                 f"(the log has {extra[0]} = {', '.join(map(str, found))})")
    offs = log.offsets[name]
    where = lambda i: f"{log.path}: {name} message {int(sel[i])} (byte {int(offs[sel[i]])})"  # noqa: E731
    return got[tcol][sel] * scale, {c: got[c][sel] for c in columns}, where, label


def parameters(log: DataFlashLog) -> tuple[dict, list[str]]:
    """The log's PARM values (the first logged of each) and a warning for each that changes during the log."""
    if not log.has("PARM"):
        return {}, []
    got = decode(log, "PARM", ["Name", "Value"])
    out, warnings = {}, []
    for raw, value in zip(got["Name"], got["Value"], strict=True):
        name = raw.split(b"\0", 1)[0].decode("ascii", "replace")
        if name not in out:
            out[name] = float(value)
        elif float(value) != out[name] and name.startswith(("RC", "RCMAP")):
            warnings.append(f"PARM {name} changes during the log ({out[name]:g} -> {float(value):g}); "
                            "the first value is used")
    return out, sorted(set(warnings))


# --------------------------------------------------------------------------- sticks


def stick(pwm_n, lo: float, trim: float, hi: float, reversed_: bool, kind: str):
    """One RC input as a stick in [-1, 1], as ArduPilot normalises it (RC_Channel.cpp).

    ``angle`` (roll, pitch, yaw): ``norm_input``, (pwm − trim) / (max − trim)
    above trim and / (trim − min) below, sign flipped when reversed, clipped
    to [-1, 1]. ``range`` (throttle; a TradHeli's collective): ``pwm_to_range``,
    (pwm − min) / (max − min) in [0, 1] of the pwm clipped to [min, max]
    (reversed: max − (pwm − min)), shifted to helijax's [-1, 1] as 2 x − 1.
    """
    p = np.clip(np.asarray(pwm_n, np.float64), lo, hi)
    if kind == "range":
        p = hi - (p - lo) if reversed_ else p
        return 2.0 * (p - lo) / max(hi - lo, 1e-9) - 1.0
    up = (p - trim) / max(hi - trim, 1e-9)
    down = (p - trim) / max(trim - lo, 1e-9)
    s = np.where(p >= trim, up, down)
    return np.clip(-s if reversed_ else s, -1.0, 1.0)


def _channel(params: dict, n: int) -> tuple[dict, list[str]]:
    """RCn_MIN/TRIM/MAX/REVERSED of channel n (older logs: RCn_REV = -1 for reversed); defaults named."""
    got, defaulted = {}, []
    for key, default in RC_DEFAULTS.items():
        name = f"RC{n}_{key}"
        if name in params:
            got[key] = params[name]
        elif key == "REVERSED" and f"RC{n}_REV" in params:
            got[key] = 1.0 if params[f"RC{n}_REV"] < 0 else 0.0
        else:
            got[key] = default
            defaulted.append(name)
    return got, defaulted


def rc_controls(log: DataFlashLog, params: dict) -> tuple[Stream, tuple[str, ...], dict]:
    """Sticks from RCIN through RCMAP_* and RCn_* (the mapping is reported), as a stream in [-1, 1]."""
    heli = any(k.startswith("H_") for k in params)  # a TradHeli: the throttle channel is the collective
    axes = (("roll", "RCMAP_ROLL", "angle"), ("pitch", "RCMAP_PITCH", "angle"), ("yaw", "RCMAP_YAW", "angle"),
            ("collective" if heli else "throttle", "RCMAP_THROTTLE", "range"))
    chans = {axis: int(params.get(key, RCMAP_DEFAULTS[key])) for axis, key, _ in axes}
    t, got, where, _ = messages(log, "RCIN", [f"C{c}" for c in sorted(set(chans.values()))],
                                why="the RC input, for the sticks")
    cols, mapping, valid = [], {}, np.ones(t.size, bool)
    for axis, key, kind in axes:
        c = chans[axis]
        rc, defaulted = _channel(params, c)
        pwm = got[f"C{c}"]
        valid &= (pwm > PWM_VALID[0]) & (pwm < PWM_VALID[1])
        cols.append(stick(pwm, rc["MIN"], rc["TRIM"], rc["MAX"], bool(rc["REVERSED"]), kind))
        clipped = int(np.sum((pwm < rc["MIN"]) | (pwm > rc["MAX"])))
        note = (f"RCIN.C{c} ({key} {c}{' default' if key not in params else ''}), {kind} stick, PWM min/trim/max "
                f"{rc['MIN']:g}/{rc['TRIM']:g}/{rc['MAX']:g}{', reversed' if rc['REVERSED'] else ''}")
        note += f" (defaults: {', '.join(defaulted)})" if defaulted else ""
        note += f"; {clipped} samples outside min..max clipped as ArduPilot does" if clipped else ""
        mapping[f"u.{axis}"] = note
    if not valid.any():
        seen = sorted({int(x) for c in sorted(set(chans.values())) for x in np.unique(got[f"C{c}"])[:4]})
        raise LogFormatError(f"{log.path}: RCIN never carries an RC signal: in all {t.size} messages some mapped "
                             f"channel ({', '.join(f'C{c}' for c in sorted(set(chans.values())))}) is outside "
                             f"{PWM_VALID[0]:g}..{PWM_VALID[1]:g} µs (values seen: {', '.join(map(str, seen))}; 0 is "
                             "no receiver signal), so the log has no pilot's sticks")
    stream = Stream("RCIN", t, np.stack(cols, axis=1), where, valid)
    return stream, tuple(a for a, _, _ in axes), mapping


# --------------------------------------------------------------------------- one flight


# ArduPilot's EV ids (AP_Logger's LogEvent; ArduCopter's defines.h before 3.5), the same in every version
EV_ARMED, EV_DISARMED, EV_LAND_COMPLETE, EV_NOT_LANDED = 10, 11, 18, 28


def _timed_before(log: DataFlashLog, name: str) -> np.ndarray:
    """``[n]`` times of untimed messages ``name``: the time of the last message before each of the log's most
    frequent timed type (ArduCopter's EV had no TimeMS before 3.4; messages are written in time order)."""
    timed = [n for n in log.offsets if log.has(n) and {"TimeUS", "TimeMS"} & set(log.formats[n].columns)]
    if not timed:
        raise LogFormatError(f"{log.path}: no timed message to date the {name} messages by")
    ref = max(timed, key=lambda n: log.offsets[n].size)
    tcol, scale = _time_field(log, ref)
    t_ref = decode(log, ref, [tcol])[tcol] * scale
    i = np.searchsorted(log.offsets[ref], log.offsets[name]) - 1
    return t_ref[np.clip(i, 0, None)]


def events(log: DataFlashLog) -> tuple[np.ndarray, np.ndarray] | None:
    """``(t [n] s, id [n])`` of the log's EV messages, or None without them."""
    if not log.has("EV"):
        return None
    cols = log.formats["EV"].columns
    if {"TimeUS", "TimeMS"} & set(cols):
        tcol, scale = _time_field(log, "EV")
        got = decode(log, "EV", [tcol, "Id"])
        return got[tcol] * scale, got["Id"].astype(np.int64)
    return _timed_before(log, "EV"), decode(log, "EV", ["Id"])["Id"].astype(np.int64)


def _copter(log: DataFlashLog) -> bool:
    """The firmware is ArduCopter (its MSG names it): its land detector logs NOT_LANDED on take-off."""
    if not log.has("MSG"):
        return False
    return any(b"Copter" in m for m in decode(log, "MSG", ["Message"])["Message"])


@dataclasses.dataclass(frozen=True)
class Airborne:
    """The windows a flight is imported from ([k, 2] s) and how the log gave them (a report line)."""

    windows: np.ndarray
    note: str


def airborne(log: DataFlashLog, span: tuple[float, float], part_s: float, min_part_s: float) -> Airborne | None:
    """Armed and airborne time from the EV events (None: the log has none); a log without a flight is an error.

    Armed: ARMED (10) to DISARMED (11); airborne: NOT_LANDED (28) to LAND_COMPLETE (18). A log whose first arming
    event is DISARMED was armed from its start. A copter that never logs NOT_LANDED never left the ground;
    other vehicles (Plane, Rover) log no landing events, and only their armed time is kept.
    """
    ev = events(log)
    if ev is None:
        return None
    t, ids = ev
    arm = np.isin(ids, (EV_ARMED, EV_DISARMED))
    start_on = bool(arm.any() and ids[arm][0] == EV_DISARMED)
    armed = flight_windows.windows(t, ids == EV_ARMED, ids == EV_DISARMED, span[1], start_on, span[0])
    if not len(armed):
        raise LogFormatError(f"{log.path}: the vehicle was never armed (EV never reports ARMED ({EV_ARMED}) in its "
                             f"{t.size} events over {span[1] - span[0]:.1f} s of log): the log holds no flight")
    arm_note = f"armed {flight_windows.total(armed):.1f} s (EV ARMED to DISARMED, {len(armed)} windows)"
    land = np.isin(ids, (EV_NOT_LANDED, EV_LAND_COMPLETE))
    if not land.any() and not _copter(log):
        return Airborne(armed, f"{arm_note}; no NOT_LANDED or LAND_COMPLETE events: the armed time is kept")
    if not np.any(ids == EV_NOT_LANDED):
        raise LogFormatError(f"{log.path}: the vehicle never left the ground (armed for "
                             f"{flight_windows.total(armed):.1f} s, but EV never reports NOT_LANDED "
                             f"({EV_NOT_LANDED})): the log holds no flight")
    air = flight_windows.intersect(armed, flight_windows.windows(t, ids == EV_NOT_LANDED, ids == EV_LAND_COMPLETE,
                                                                 span[1]))
    longest = float(np.max(air[:, 1] - air[:, 0])) if len(air) else 0.0
    if longest < min(part_s, min_part_s):
        raise LogFormatError(f"{log.path}: the vehicle was airborne while armed (EV NOT_LANDED to LAND_COMPLETE) for "
                             f"{flight_windows.describe(air) if len(air) else '0 s'}, none as long as the shortest "
                             f"part, {streams.shortest_part(part_s, min_part_s)}: the log holds no flight long "
                             "enough")
    return Airborne(air, f"{arm_note}; airborne {flight_windows.total(air):.1f} s (EV NOT_LANDED to LAND_COMPLETE "
                         f"while armed, {len(air)} windows: {flight_windows.describe(air)}); only that time is "
                         "imported")


# EKF3, EKF2, and the first EKF of ArduPilot before 3.6 (EKF1, the same fields without a core C)
EKF_MESSAGES = ("XKF1", "NKF1", "EKF1")


def _ekf(log: DataFlashLog) -> str:
    for name in EKF_MESSAGES:
        if log.has(name):
            return name
    raise LogFormatError(f"{log.path}: no XKF1 or NKF1 message (the EKF's NED position and velocity; nor EKF1, "
                         "their message before ArduPilot 3.6; is EKF logging on in LOG_BITMASK?)")


def _check_position(log: DataFlashLog, label: str, got: dict, during: str = "") -> None:
    """A horizontal position that never moves is no local position: the EKF had no GPS (constant-position mode)."""
    pn, pe = got["PN"], got["PE"]
    if pn.size and np.ptp(pn) == 0 and np.ptp(pe) == 0:
        gps = "" if log.has("GPS") else "; the log has no GPS message"
        raise LogFormatError(f"{log.path}: {label} PN, PE are {pn[0]:g}, {pe[0]:g} m in all {pn.size} messages"
                             f"{during}: the "
                             f"EKF never had a horizontal position (no GPS or other position source{gps}), so the "
                             "log has no valid local position")


# ArduPilot's EKFs hold their states within these (ConstrainStates in AP_NavEKF*_core.cpp): an EKF at a limit diverged
EKF_LIMITS = {"V": 500.0, "P": 1.0e6}  # m/s for VN, VE, VD; m for PN, PE, PD


def _check_diverged(log: DataFlashLog, label: str, t, got: dict, note: str) -> None:
    """An EKF whose velocity or position reaches ArduPilot's state limits had diverged: its estimate is no flight's.

    Such an EKF is still self-consistent (PD integrates VD on its way to 500 m/s), so only this check sees it.
    """
    for kind, limit in EKF_LIMITS.items():
        cols = [f"{kind}{a}" for a in "NED"]
        x = np.stack([got[c] for c in cols], axis=1)
        at = np.abs(x) >= limit * (1 - 1e-3)  # float32 and one prediction step off the limit
        if at.any():
            i, j = np.argwhere(at)[0]
            unit = "m/s" if kind == "V" else "m"
            share = 100.0 * float(np.mean(at.any(axis=1)))
            raise LogFormatError(f"{log.path}: {label} diverged: {cols[j]} reaches {x[i, j]:.6g} {unit} at t = "
                                 f"{t[i]:.2f} s ({share:.0f} % of its messages of the flight at ArduPilot's EKF limit "
                                 f"of {limit:g} {unit}){'; ' + note if note else ''}, so the log has no valid local "
                                 "position")


def _check_frozen(log: DataFlashLog, label: str, got: dict, note: str, during: str) -> None:
    """An EKF whose PN..VD repeat the message before unchanged on most of the flight was not updating.

    ArduCopter 3.3's passenger EKF1 does so in some flights (76 and 86 % of their messages; below 2 % in the others
    tried); with half the rows or more at rest, the median-based consistency check cannot see it.
    """
    x = np.stack([got[c] for c in ("PN", "PE", "PD", "VN", "VE", "VD")], axis=1)
    share = float(np.mean(np.all(x[1:] == x[:-1], axis=1))) if len(x) > 1 else 0.0
    if share > 0.5:
        raise LogFormatError(f"{log.path}: {label} PN, PE, PD, VN, VE, VD repeat the message before unchanged in "
                             f"{100 * share:.0f} % of its {len(x)} messages{during}: the EKF was not updating"
                             f"{'; ' + note if note else ''}, so the log has no valid local position")


def _attitude(log: DataFlashLog, opts: DataFlashOptions, ekf: str) -> tuple[Stream, str]:
    source = opts.attitude
    if source == "auto":
        own = "XKQ" if ekf == "XKF1" else "NKQ"
        source = own if log.has(own) else "ATT"
    core = ("C", opts.ekf_core)
    if source in ("XKQ", "NKQ"):
        t, got, where, label = messages(log, source, ["Q1", "Q2", "Q3", "Q4"], core, "the EKF's quaternion")
        q = np.stack([got[f"Q{i}"] for i in range(1, 5)], axis=1)
        return Stream(label, t, q, where), f"{label}.Q1..Q4, scalar first, body -> NED (EKF quaternion)"
    t, got, where, label = messages(log, "ATT", ["Roll", "Pitch", "Yaw"], why="the vehicle attitude")
    rad = {k: np.radians(got[k]) for k in ("Roll", "Pitch", "Yaw")}
    q = trajectory.bucketed(rotations.from_euler, rad["Roll"], rad["Pitch"], rad["Yaw"])
    return Stream(label, t, q, where), "ATT.Roll, Pitch, Yaw [deg], Z-Y-X Euler angles, body -> NED"


def _rates(log: DataFlashLog, opts: DataFlashOptions) -> tuple[Stream, str]:
    if opts.rates == "auto" and not (log.has("RATE") or log.has("IMU")):
        raise LogFormatError(f"{log.path}: no RATE or IMU message (the body rates)")
    source = opts.rates if opts.rates != "auto" else ("RATE" if log.has("RATE") else "IMU")
    if source == "RATE":
        # ArduCopter 3.3 before mid-2015 named the achieved rates Rll, Pit, Yaw (RllDes, PitDes ... beside them)
        cols = ["R", "P", "Y"] if not log.has("RATE") or "R" in log.formats["RATE"].columns else ["Rll", "Pit", "Yaw"]
        t, got, where, label = messages(log, "RATE", cols, why="the body rates")
        w = np.radians(np.stack([got[c] for c in cols], axis=1))
        return Stream(label, t, w, where), (f"RATE.{', '.join(cols)} [deg/s], body (the rate controller's achieved "
                                            "rates)")
    t, got, where, label = messages(log, "IMU", ["GyrX", "GyrY", "GyrZ"], ("I", opts.imu), "the gyro")
    w = np.stack([got["GyrX"], got["GyrY"], got["GyrZ"]], axis=1)
    return Stream(label, t, w, where), f"{label}.GyrX, GyrY, GyrZ [rad/s], body (gyro, EKF bias not removed)"


def passenger_note(params: dict, ekf: str) -> str:
    """Why an EKF's position and velocity may disagree: with ``AHRS_EKF_USE`` (``AHRS_EKF_TYPE`` from 3.4) 0 the
    vehicle flew on DCM and its inertial navigation; the EKF ran beside them, unchecked (empty when it flew on it)."""
    for name in ("AHRS_EKF_USE", "AHRS_EKF_TYPE"):
        if params.get(name) == 0:
            return (f"PARM {name} is 0: the vehicle flew on DCM and its inertial navigation, and {ekf}, whose "
                    "position and velocity these are, ran only as a passenger")
    return ""


def _primary_warning(log: DataFlashLog, core: int) -> list[str]:
    """XKF4.PI names the EKF's primary core: warn when it is not the core read."""
    if not log.has("XKF4") or "PI" not in log.formats["XKF4"].columns:
        return []
    pi = decode(log, "XKF4", ["PI"])["PI"]
    other = sorted({int(p) for p in pi if int(p) != core and p >= 0})
    if not other:
        return []
    share = float(np.mean(pi != core))
    return [f"XKF4.PI names EKF core {', '.join(map(str, other))} as primary in {100 * share:.0f} % of its messages; "
            f"core {core} was read (--ekf-core)"]


def read_dataflash_flight(path, options: DataFlashOptions = DEFAULT_OPTIONS,
                          config: LogConfig = streams.DEFAULT_CONFIG, skip: bool = False,
                          part_s: float = PROTOCOL.part_s, min_part_s: float = trajectory.MIN_PART_S) -> LogFlight:
    """One DataFlash log -> a :class:`LogFlight` (r, v NED from the EKF; q; body rates; RC sticks; airborne time)."""
    path = os.fspath(path)
    log = open_log(path, skip)
    params, warnings = parameters(log)
    ekf = _ekf(log)
    t, got, where, label = messages(log, ekf, ["PN", "PE", "PD", "VN", "VE", "VD"], ("C", options.ekf_core))
    flight = airborne(log, (float(t[0]), float(t[-1])), part_s, min_part_s)
    # the position is judged where the vehicle flew
    keep = flight_windows.inside(t, flight.windows) if flight is not None else np.ones(t.size, bool)
    flown = {k: x[keep] for k, x in got.items()}
    during = " of the flight" if flight is not None else ""
    _check_position(log, label, flown, during)
    _check_diverged(log, label, t[keep], flown, passenger_note(params, ekf))
    _check_frozen(log, label, flown, passenger_note(params, ekf), during)
    r = Stream(label, t, np.stack([got["PN"], got["PE"], got["PD"]], axis=1), where)
    v = Stream(label, t, np.stack([got["VN"], got["VE"], got["VD"]], axis=1), where)
    q, q_note = _attitude(log, options, ekf)
    w, w_note = _rates(log, options)
    u, names, mapping = rc_controls(log, params)
    if log.repeats:
        warnings.append("left out as byte-for-byte copies of the message before (written twice): "
                        + ", ".join(f"{n} {name}" for name, n in log.repeats))
    if not params:
        warnings.append("the log has no PARM messages: RCMAP and RC calibration are ArduPilot's defaults")
    mapping = {"r": f"{label}.PN, PE, PD [m], NED from the EKF origin", "q": q_note,
               "v": f"{label}.VN, VE, VD [m/s], NED", "w": w_note, **mapping,
               "flight": flight.note if flight else "not checked (no EV messages): the whole log is imported"}
    return LogFlight(file=path, name=streams.flight_name(path), maneuver=streams.maneuver_of(path, config), r=r, q=q,
                     v=v, w=w, u=u, control_names=names, velocity_frame="world", rate_frame="body", mapping=mapping,
                     warnings=tuple(warnings + _primary_warning(log, options.ekf_core)), skipped=log.skipped,
                     windows=flight.windows if flight else None, inconsistent_note=passenger_note(params, ekf))


def import_dataflash(src, *, options: DataFlashOptions = DEFAULT_OPTIONS, rate_hz: float = PROTOCOL.rate_hz,
                     part_s: float = PROTOCOL.part_s,
                     min_part_s: float = trajectory.MIN_PART_S, config: LogConfig = streams.DEFAULT_CONFIG,
                     skip: bool = False, progress=None):
    """Import one ``.bin`` log, or every ``.bin`` of a directory; returns ``(parts, report)``."""
    streams.check_settings(rate_hz, part_s, min_part_s, config)
    options.check()
    paths = streams.find_logs(src, (".bin",), "DataFlash logs")
    read = lambda p: read_dataflash_flight(p, options, config, skip, part_s, min_part_s)  # noqa: E731
    return streams.import_logs(paths, read, src=os.fspath(src), generator="helijax.data.dataflash", rate_hz=rate_hz,
                               part_s=part_s, min_part_s=min_part_s, config=config, skip=skip,
                               meta={"format": "dataflash", "options": dataclasses.asdict(options)},
                               progress=progress)
