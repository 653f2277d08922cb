"""CSV flight logs and a TOML column map -> :class:`~helijax.data.dataset.Parts` (``import-log --format csv``).

A front end on :mod:`helijax.data.streams`. The column map (``data_specs/logs.md``
has an annotated example) names, for each quantity, its columns, its unit and
its frame: time; position (NED or ENU); attitude as a quaternion (``wxyz`` or
``xyzw``) or Z-Y-X Euler angles, body FRD to NED or body FLU to ENU (ROS REP
103); velocity (NED, ENU or body); body rates; and any number of named
control columns. :func:`read_csv_flight`

1. parses the CSV (a header row, then one row per sample) with NumPy's C
   parser, and only when that objects, line by line to name the line;
2. takes each quantity from the rows where its cells are filled: a log that
   writes quantities at different rates leaves the others' cells empty, and
   each quantity becomes a stream on its own clock (a row that fills some of
   a quantity's columns but not all is an error);
3. converts units to SI and frames to NED / body FRD, explicitly.

Every problem is one line, ``file:line: problem`` (the map's problems name the
map and its section). Axis legend: R data rows, K used columns, n rows of one quantity.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import tomllib
from typing import Mapping

import numpy as np

from helijax import rotations
from helijax.configs import PROTOCOL
from helijax.data import streams, trajectory
from helijax.data.streams import LogConfig, LogFlight, LogFormatError, Stream
from helijax.errors import not_a_file, read_plain_file

# SI value of one logged unit.
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
LENGTH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "ft": 0.3048}
SPEED_UNITS = {"m/s": 1.0, "cm/s": 0.01, "mm/s": 0.001, "ft/s": 0.3048, "km/h": 1 / 3.6, "kn": 1852 / 3600,
               "mph": 0.44704}
ANGLE_UNITS = {"rad": 1.0, "deg": np.pi / 180}
RATE_UNITS = {"rad/s": 1.0, "deg/s": np.pi / 180}
WORLD_FRAMES = ("NED", "ENU")
Q_NED_FROM_ENU = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])  # π about (x + y)/√2: ENU coordinates -> NED
Q_FLU_FROM_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # π about x: body FRD coordinates -> FLU


# --------------------------------------------------------------------------- the column map


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One quantity's columns, the SI value of its logged unit, and its frame."""

    columns: tuple[str, ...]
    unit: str
    scale: float
    frame: str = ""


@dataclasses.dataclass(frozen=True)
class ColumnMap:
    """The parsed TOML map: where each quantity is in the CSV and how to read it."""

    path: str
    delimiter: str
    time: Quantity
    position: Quantity
    attitude: Quantity  # 4 quaternion columns in ``order``, or 3 Euler angles (unit ANGLE_UNITS)
    attitude_kind: str  # "quaternion" | "euler"
    order: str  # "wxyz" | "xyzw" (quaternion only)
    velocity: Quantity
    rates: Quantity
    controls: tuple[tuple[str, str], ...]  # (name, column), in the map's order

    def quantities(self) -> dict[str, tuple[str, ...]]:
        """Section name -> its columns, in the order rows are read."""
        out = {k: getattr(self, k).columns for k in ("time", "position", "attitude", "velocity", "rates")}
        out["controls"] = tuple(c for _, c in self.controls)
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


SECTIONS = {  # section -> allowed keys
    "time": ("column", "unit"),
    "position": ("columns", "unit", "frame"),
    "attitude": ("quaternion", "order", "euler", "unit", "frame"),
    "velocity": ("columns", "unit", "frame"),
    "rates": ("columns", "unit", "frame"),
    "controls": None,  # any names
}


def _fail(path: str, section: str, problem: str):
    raise LogFormatError(f"{path}: [{section}] {problem}")


def _choice(path, section, table, key, allowed, default=None) -> str:
    value = table.get(key, default)
    if value is None:
        _fail(path, section, f"needs '{key}' (one of {', '.join(allowed)})")
    if value not in allowed:
        _fail(path, section, f"{key} {value!r} is not one of {', '.join(allowed)}")
    return value


def _columns(path, section, table, key, n) -> tuple[str, ...]:
    cols = table.get(key)
    if not (isinstance(cols, list) and len(cols) == n and all(isinstance(c, str) and c for c in cols)):
        _fail(path, section, f"'{key}' must be a list of {n} column names, got {cols!r}")
    return tuple(cols)


def _quantity(path, doc, section, units, frames=(), default_frame=None) -> Quantity:
    table = doc.get(section)
    if not isinstance(table, dict):
        raise LogFormatError(f"{path}: missing section [{section}]")
    unit = _choice(path, section, table, "unit", tuple(units))
    frame = _choice(path, section, table, "frame", frames, default_frame) if frames else ""
    key, n = ("column", 1) if section == "time" else ("columns", 3)
    cols = (table.get("column"),) if section == "time" else _columns(path, section, table, key, n)
    if section == "time" and not (isinstance(cols[0], str) and cols[0]):
        _fail(path, section, f"'column' must be a column name, got {cols[0]!r}")
    return Quantity(cols, unit, units[unit], frame)


def _attitude(path, doc) -> tuple[Quantity, str, str]:
    table = doc.get("attitude")
    if not isinstance(table, dict):
        raise LogFormatError(f"{path}: missing section [attitude]")
    frame = _choice(path, "attitude", table, "frame", WORLD_FRAMES, "NED")
    if ("quaternion" in table) == ("euler" in table):
        _fail(path, "attitude", "needs exactly one of 'quaternion' (4 columns) and 'euler' (roll, pitch, yaw)")
    if "quaternion" in table:
        if "unit" in table:
            _fail(path, "attitude", "'unit' applies to 'euler' only (a quaternion has no unit)")
        order = _choice(path, "attitude", table, "order", ("wxyz", "xyzw"))
        return Quantity(_columns(path, "attitude", table, "quaternion", 4), "", 1.0, frame), "quaternion", order
    if "order" in table:
        _fail(path, "attitude", "'order' applies to 'quaternion' only")
    unit = _choice(path, "attitude", table, "unit", tuple(ANGLE_UNITS))
    return Quantity(_columns(path, "attitude", table, "euler", 3), unit, ANGLE_UNITS[unit], frame), "euler", ""


def _controls(path, doc) -> tuple[tuple[str, str], ...]:
    table = doc.get("controls")
    if not isinstance(table, dict) or not table:
        raise LogFormatError(f"{path}: missing section [controls] (one line 'name = \"column\"' per control channel)")
    for name, col in table.items():
        if not (isinstance(col, str) and col):
            _fail(path, "controls", f"{name} must name a column, got {col!r}")
    return tuple(table.items())


def parse_map(path: str, doc: Mapping) -> ColumnMap:
    """A column map from a parsed TOML document; every problem names the map and its section."""
    for key, value in doc.items():
        if key == "delimiter":
            continue
        if key not in SECTIONS:
            raise LogFormatError(f"{path}: unknown section or key {key!r} (known: delimiter, "
                                 f"{', '.join(f'[{s}]' for s in SECTIONS)})")
        allowed = SECTIONS[key]
        if allowed is not None and isinstance(value, dict):
            extra = sorted(set(value) - set(allowed))
            if extra:
                _fail(path, key, f"unknown key {extra[0]!r} (known: {', '.join(allowed)})")
    delimiter = doc.get("delimiter", ",")
    if not (isinstance(delimiter, str) and len(delimiter) == 1 and delimiter not in '"\n\r'):
        raise LogFormatError(f"{path}: delimiter must be one character, got {delimiter!r}")
    attitude, kind, order = _attitude(path, doc)
    cmap = ColumnMap(
        path=path, delimiter=delimiter,
        time=_quantity(path, doc, "time", TIME_UNITS),
        position=_quantity(path, doc, "position", LENGTH_UNITS, WORLD_FRAMES, "NED"),
        attitude=attitude, attitude_kind=kind, order=order,
        velocity=_quantity(path, doc, "velocity", SPEED_UNITS, WORLD_FRAMES + ("body",), "NED"),
        rates=_quantity(path, doc, "rates", RATE_UNITS, ("body",) + WORLD_FRAMES, "body"),
        controls=_controls(path, doc))
    seen = {}
    for section, cols in cmap.quantities().items():
        for c in cols:
            if c in seen:
                other = "twice" if seen[c] == section else f"and so does [{seen[c]}]"
                raise LogFormatError(f"{path}: [{section}] names column {c!r} {other}; each column gives one value "
                                     "of one quantity")
            seen[c] = section
    return cmap


def read_map(path) -> ColumnMap:
    """Read and check a TOML column map (``--columns MAP.toml``)."""
    path = os.fspath(path)
    problem = not_a_file(path, "missing column map")
    if problem:
        raise LogFormatError(f"{path}: {problem}")
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise LogFormatError(f"{path}: invalid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise LogFormatError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    return parse_map(path, doc)


# --------------------------------------------------------------------------- the CSV table


@dataclasses.dataclass(frozen=True)
class Table:
    """The used columns of a CSV: ``values [R, K]`` (NaN where empty), ``present [R, K]``, each row's line."""

    path: str
    columns: tuple[str, ...]
    values: np.ndarray
    present: np.ndarray
    line: np.ndarray
    skipped: tuple  # [file, line, problem] of rows dropped with skip


def _text(path: str) -> str:
    data = read_plain_file(path, LogFormatError)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise LogFormatError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    if not text.strip():
        raise LogFormatError(f"{path}:1: empty file (no header row)")
    return text.replace("\r\n", "\n").replace("\r", "\n")


def _header(path, lines, cmap: ColumnMap) -> tuple[list[str], list[int]]:
    """The header's column names and the index of every column the map uses (missing ones are an error)."""
    head = next(csv.reader([lines[0]], delimiter=cmap.delimiter))
    names = [h.strip() for h in head]
    index = {}
    wanted = {c for cols in cmap.quantities().values() for c in cols}
    for i, name in enumerate(names):
        if name in index and name in wanted:  # which of the two is meant? (an unused duplicate is harmless)
            raise LogFormatError(f"{path}:1: column {name!r} appears twice in the header (columns {index[name] + 1} "
                                 f"and {i + 1}); the map cannot tell which one it names")
        index.setdefault(name, i)
    used = []
    for section, cols in cmap.quantities().items():
        for c in cols:
            if c not in index:
                shown = ", ".join(names[:12]) + (", ..." if len(names) > 12 else "")
                raise LogFormatError(f"{path}:1: column {c!r} ([{section}] in {cmap.path}) is not in the header "
                                     f"({shown})")
            if index[c] not in used:
                used.append(index[c])
    return names, used


def _fast(text: str, lines: list[str], width: int, used: list[int], delimiter: str):
    """NumPy's C parser on well-formed files; None when any row is unusual (the slow pass then names it)."""
    if '"' in text:
        return None
    data_lines = [i for i, ln in enumerate(lines[1:], start=2) if ln.strip()]
    if not data_lines or any(lines[i - 1].count(delimiter) != width - 1 for i in data_lines):
        return None
    try:
        arr = np.loadtxt(io.StringIO(text), delimiter=delimiter, skiprows=1, usecols=used, ndmin=2,
                         comments=None, dtype=np.float64)
    except ValueError:
        return None
    if arr.shape[0] != len(data_lines):
        return None
    return arr, np.ones(arr.shape, bool), np.array(data_lines, int)


def _slow(path, lines, width, used, names, delimiter):
    """Line by line: values, which cells are filled, lines, and ``[file, line, problem]`` of bad rows."""
    values, present, rows, bad = [], [], [], []
    for ln, cells in enumerate(csv.reader(lines[1:], delimiter=delimiter), start=2):
        if not any(c.strip() for c in cells):
            continue  # blank lines carry no data
        if len(cells) != width:
            bad.append([path, ln, f"expected {width} columns (as the header), found {len(cells)}"])
            continue
        row, problem = [], ""
        for c in used:
            cell = cells[c].strip()
            try:
                row.append(float(cell) if cell else np.nan)
            except ValueError:
                problem = f"non-numeric cell {cell!r} in column {names[c]!r}"
                break
        if problem:
            bad.append([path, ln, problem])
            continue
        values.append(row)
        present.append([bool(cells[c].strip()) for c in used])
        rows.append(ln)
    K = len(used)
    return (np.array(values, np.float64).reshape(-1, K), np.array(present, bool).reshape(-1, K),
            np.array(rows, int), bad)


def read_table(path, cmap: ColumnMap, skip: bool = False) -> Table:
    """Parse the columns of ``path`` that ``cmap`` uses; the first bad row is an error unless ``skip``."""
    path = os.fspath(path)
    text = _text(path)
    lines = text.split("\n")
    names, used = _header(path, lines, cmap)
    fast = _fast(text, lines, len(names), used, cmap.delimiter)
    if fast is None:
        values, present, line, bad = _slow(path, lines, len(names), used, names, cmap.delimiter)
    else:
        (values, present, line), bad = fast, []
    if bad and not skip:
        raise LogFormatError(f"{bad[0][0]}:{bad[0][1]}: {bad[0][2]}")
    if values.shape[0] == 0:
        raise LogFormatError(f"{path}:2: no data rows")
    return Table(path, tuple(names[c] for c in used), values, present, line, tuple(bad))


# --------------------------------------------------------------------------- frames


def ned_from_enu(x_n3):
    """World vectors from ENU (x east, y north, z up) to NED coordinates."""
    x_n3 = np.asarray(x_n3, np.float64)
    return np.stack([x_n3[:, 1], x_n3[:, 0], -x_n3[:, 2]], axis=1)


def frd_from_flu(x_n3):
    """Body vectors from FLU (x forward, y left, z up; ROS REP 103) to FRD coordinates."""
    return np.asarray(x_n3, np.float64) * np.array([1.0, -1.0, -1.0])


def quaternion_ned_frd(q_n4, frame: str):
    """Scalar-first body -> world quaternions in helijax's frames (body FRD -> NED) from ``frame``'s.

    For ENU: ``q_NED,FRD = q_NED,ENU ⊗ q_ENU,FLU ⊗ q_FLU,FRD`` (frame changes on
    both sides; each constant is a rotation by π).
    """
    q_n4 = np.asarray(q_n4, np.float64)
    if frame == "NED":
        return q_n4
    left = np.broadcast_to(Q_NED_FROM_ENU, q_n4.shape)
    right = np.broadcast_to(Q_FLU_FROM_FRD, q_n4.shape)
    return trajectory.bucketed(rotations.multiply, left, trajectory.bucketed(rotations.multiply, q_n4, right))


def _world_or_body(x_n3, frame: str, attitude_frame: str) -> tuple[np.ndarray, str]:
    """A vector quantity in NED (world) or body FRD, and which of the two it is."""
    if frame == "NED":
        return x_n3, "world"
    if frame == "ENU":
        return ned_from_enu(x_n3), "world"
    return (frd_from_flu(x_n3) if attitude_frame == "ENU" else x_n3), "body"


# --------------------------------------------------------------------------- streams


def _rows_of(table: Table, cols: tuple[str, ...], section: str, skip: bool) -> tuple[np.ndarray, list]:
    """Rows whose cells of ``cols`` are all filled; rows that fill only some are problems."""
    k = [table.columns.index(c) for c in cols]
    filled = table.present[:, k]
    partial = filled.any(axis=1) & ~filled.all(axis=1)
    bad = []
    for i in np.flatnonzero(partial):
        empty = [c for c, f in zip(cols, filled[i], strict=True) if not f]
        bad.append([table.path, int(table.line[i]), f"[{section}] column {empty[0]!r} is empty but other [{section}] "
                    "columns are not (a quantity's columns are logged together)"])
    if bad and not skip:
        raise LogFormatError(f"{bad[0][0]}:{bad[0][1]}: {bad[0][2]}")
    return filled.all(axis=1), bad


def _stream(table: Table, rows, t_R, x_n3, section: str) -> Stream:
    line = table.line[rows]
    return Stream(section, t_R[rows], x_n3, lambda i, line=line: f"{table.path}:{int(line[i])}: [{section}]")


def _description(cmap: ColumnMap, section: str) -> str:
    qty = getattr(cmap, section)
    unit = f" [{qty.unit}]" if qty.unit else ""
    frame = f", {qty.frame}" if qty.frame else ""
    if section == "attitude":
        kind = f"quaternion {cmap.order}" if cmap.attitude_kind == "quaternion" else "Euler Z-Y-X"
        frame = f", {kind}, body {'FLU to ENU' if qty.frame == 'ENU' else 'FRD to NED'}"
    return f"{', '.join(qty.columns)}{unit}{frame}"


def _section(table: Table, cmap: ColumnMap, section: str, has_time, skip: bool):
    """The rows that log ``section`` (all its cells filled, and a time), their raw cells, and the problems."""
    cols = tuple(c for _, c in cmap.controls) if section == "controls" else getattr(cmap, section).columns
    rows, bad = _rows_of(table, cols, section, skip)
    rows &= has_time
    return rows, table.values[rows][:, [table.columns.index(c) for c in cols]], bad


def _time(table: Table, cmap: ColumnMap, skip: bool):
    """Each row's time [s] and whether it has one; an empty time cell is a problem of its line."""
    k = table.columns.index(cmap.time.columns[0])
    has = table.present[:, k]
    bad = [[table.path, int(ln), f"empty time cell (column {cmap.time.columns[0]!r})"] for ln in table.line[~has]]
    if bad and not skip:
        raise LogFormatError(f"{bad[0][0]}:{bad[0][1]}: {bad[0][2]}")
    return table.values[:, k] * cmap.time.scale, has, bad


def _position(cmap: ColumnMap, raw_n3, frame: str):
    pos = raw_n3 * cmap.position.scale
    return ned_from_enu(pos) if frame == "ENU" else pos


def _quaternions(cmap: ColumnMap, raw_n, frame: str, scale: float, order: str):
    """The attitude cells as body FRD -> NED quaternions, read with ``frame``, ``scale`` (Euler) and ``order``."""
    if cmap.attitude_kind == "euler":
        a = raw_n * scale
        q = trajectory.bucketed(rotations.from_euler, a[:, 0], a[:, 1], a[:, 2])
    else:
        q = raw_n[:, [3, 0, 1, 2]] if order == "xyzw" else raw_n
    return quaternion_ned_frd(q, frame)  # keeps |q|: the norm check still holds


def _units(cmap: ColumnMap) -> dict:
    """Each section's labelled unit and its family, for the consistency check's diagnosis."""
    out = {"time": (cmap.time.unit, TIME_UNITS), "position": (cmap.position.unit, LENGTH_UNITS),
           "velocity": (cmap.velocity.unit, SPEED_UNITS), "rates": (cmap.rates.unit, RATE_UNITS)}
    if cmap.attitude_kind == "euler":
        out["attitude"] = (cmap.attitude.unit, ANGLE_UNITS)
    return out


def _alternatives(table: Table, cmap: ColumnMap, got: dict, t_R) -> dict:
    """Other readings of each section's cells (another frame, Euler unit or quaternion order), built on demand.

    ``section -> {reading: (state key, thunk -> Stream, what the map says instead, frame or None)}``; the
    consistency check tries them only when a check fails, to name the likely mislabel.
    """
    att = cmap.attitude.frame

    def stream(section, make):
        return lambda: _stream(table, got[section][0], t_R, make(), section)

    def vector(section, key, frames):
        qty = getattr(cmap, section)
        raw = got[section][1] * qty.scale
        return {f"frame {f}": (key, stream(section, lambda f=f: _world_or_body(raw, f, att)[0]), f"frame {qty.frame}",
                               "body" if f == "body" else "world") for f in frames if f != qty.frame}

    raw_q, pos = got["attitude"][1], cmap.position
    attitude = {f"frame {f}": ("q", stream("attitude", lambda f=f: _quaternions(
        cmap, raw_q, f, cmap.attitude.scale, cmap.order)), f"frame {att}", None) for f in WORLD_FRAMES if f != att}
    if cmap.attitude_kind == "euler":
        attitude.update({u: ("q", stream("attitude", lambda s=s: _quaternions(cmap, raw_q, att, s, "")),
                             cmap.attitude.unit, None) for u, s in ANGLE_UNITS.items() if u != cmap.attitude.unit})
    else:
        other = "xyzw" if cmap.order == "wxyz" else "wxyz"
        attitude[f"order {other}"] = ("q", stream("attitude", lambda: _quaternions(cmap, raw_q, att, 1.0, other)),
                                      f"order {cmap.order}", None)
    return {
        "velocity": vector("velocity", "v", WORLD_FRAMES + ("body",)),
        "position": {f"frame {f}": ("r", stream("position", lambda f=f: _position(cmap, got["position"][1], f)),
                                    f"frame {pos.frame}", None) for f in WORLD_FRAMES if f != pos.frame},
        "attitude": attitude,
        "rates": vector("rates", "w", ("body",) + WORLD_FRAMES),
    }


def read_csv_flight(path, cmap: ColumnMap, config: LogConfig = streams.DEFAULT_CONFIG,
                    skip: bool = False) -> LogFlight:
    """One CSV file -> a :class:`LogFlight` of streams in SI units, NED and body FRD."""
    path = os.fspath(path)
    table = read_table(path, cmap, skip)
    t_R, has_time, skipped = _time(table, cmap, skip)
    skipped = list(table.skipped) + skipped
    got = {}
    for section in ("position", "attitude", "velocity", "rates", "controls"):
        rows, raw, bad = _section(table, cmap, section, has_time, skip)
        got[section] = (rows, raw)
        skipped += bad
    att = cmap.attitude.frame
    made = {k: _stream(table, got[sec][0], t_R, x, sec) for k, sec, x in (
        ("r", "position", _position(cmap, got["position"][1], cmap.position.frame)),
        ("q", "attitude", _quaternions(cmap, got["attitude"][1], att, cmap.attitude.scale, cmap.order)),
        ("v", "velocity", _world_or_body(got["velocity"][1] * cmap.velocity.scale, cmap.velocity.frame, att)[0]),
        ("w", "rates", _world_or_body(got["rates"][1] * cmap.rates.scale, cmap.rates.frame, att)[0]),
        ("u", "controls", got["controls"][1]))}
    v_frame = _world_or_body(np.zeros((0, 3)), cmap.velocity.frame, att)[1]
    w_frame = _world_or_body(np.zeros((0, 3)), cmap.rates.frame, att)[1]
    mapping = {k: _description(cmap, sec) for k, sec in (("r", "position"), ("q", "attitude"), ("v", "velocity"),
                                                         ("w", "rates"))}
    mapping["u"] = ", ".join(f"{n} = {c}" for n, c in cmap.controls) + " (as logged)"
    return LogFlight(file=path, name=streams.flight_name(path), maneuver=streams.maneuver_of(path, config), **made,
                     control_names=tuple(n for n, _ in cmap.controls), velocity_frame=v_frame, rate_frame=w_frame,
                     mapping=mapping, skipped=tuple(skipped), units=_units(cmap),
                     alternatives=_alternatives(table, cmap, got, t_R))


def import_csv(src, columns, *, rate_hz: float = PROTOCOL.rate_hz, part_s: float = PROTOCOL.part_s,
               min_part_s: float = trajectory.MIN_PART_S, config: LogConfig = streams.DEFAULT_CONFIG,
               skip: bool = False, progress=None):
    """Import one CSV file, or every ``.csv`` file of a directory, with the column map ``columns``.

    Returns ``(parts, report)`` as :func:`helijax.data.stanford.import_flights` does.
    """
    streams.check_settings(rate_hz, part_s, min_part_s, config)
    cmap = columns if isinstance(columns, ColumnMap) else read_map(columns)
    paths = streams.find_logs(src, (".csv",), "CSV logs")
    return streams.import_logs(paths, lambda p: read_csv_flight(p, cmap, config, skip), src=os.fspath(src),
                               generator="helijax.data.csv_log", rate_hz=rate_hz, part_s=part_s,
                               min_part_s=min_part_s, config=config, skip=skip,
                               meta={"format": "csv", "column_map": cmap.to_dict()}, progress=progress)
