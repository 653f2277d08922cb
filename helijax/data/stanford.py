"""Stanford Autonomous Helicopter logs -> :class:`~helijax.data.dataset.Parts` (paper Section V-A).

A front end on the shared trajectory pipeline (:mod:`helijax.data.trajectory`).
A flight is a directory holding ``smoother.txt`` (Kalman-smoothed state at
100 Hz) and ``controls.txt`` (stick commands at their own rate); the layout is
in ``data_specs/stanford.md`` and, as code, in the one overridable table
:data:`DEFAULT_COLUMNS`. :func:`import_flights`

1. parses and validates both files (every problem is a ``file:line: problem``
   :class:`LogFormatError`; ``skip_bad_rows`` drops bad rows and lists them);
2. hands the columns to :func:`helijax.data.trajectory.from_trajectory`, which
   drops the start at rest (or the documented ground start), holds the
   controls, splits at gaps, checks the frames, computes f̃ (Eq. 1 inverse) at
   100 Hz, decimates to 50 Hz and cuts parts; its messages name rows as
   ``file:line`` too;
3. joins the flights' parts (:func:`helijax.data.trajectory.join_flights`);
   a flight that gives no part is reported and skipped.

The writer of this layout (for tests and benchmarks) is
:mod:`helijax.data.stanford_writer`.

Axis legend: N rows of a log file, P parts.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
from typing import Mapping

import numpy as np
from tqdm import tqdm

from helijax import outputs
from helijax.configs import PROTOCOL
from helijax.data import pipeline, streams, trajectory
from helijax.data.dataset import Parts, default_control_names
from helijax.data.trajectory import (
    MAX_ABS_VALUE,
    FlightReport,
    ImportReport,
    RowNames,
    TrajectoryConfig,
    TrajectoryError,
)
from helijax.errors import HelijaxError, not_a_file, read_plain_file

SMOOTHER_FILE = "smoother.txt"
CONTROLS_FILE = "controls.txt"
README_FILE = "README"


class LogFormatError(HelijaxError, ValueError):
    """A Stanford log that breaks the documented layout; the message is ``file:line: problem``."""


# --------------------------------------------------------------------------- column map


@dataclasses.dataclass(frozen=True)
class ColumnMap:
    """Where each named field lives in one whitespace-separated log file.

    ``fields`` maps a name to a half-open column range ``(start, stop)``;
    ``width`` is the exact number of columns a row must have; ``text_columns``
    are not parsed as numbers (the record tag, whose format is undocumented).
    Optional smoother fields: ``a`` (frame check), ``pos_var`` (rows at or above
    ``ImportConfig.invalid_variance`` are invalid and split the flight).
    """

    width: int
    fields: Mapping[str, tuple[int, int]]
    text_columns: tuple[int, ...] = (0,)

    def numeric_columns(self) -> list[int]:
        return [c for c in range(self.width) if c not in self.text_columns]


@dataclasses.dataclass(frozen=True)
class StanfordColumns:
    """The column table of both files; override with ``dataclasses.replace``."""

    smoother: ColumnMap
    controls: ColumnMap


DEFAULT_COLUMNS = StanfordColumns(
    smoother=ColumnMap(
        width=24,
        fields={
            "t": (1, 2),  # s, log clock (does not start at 0)
            "r": (2, 5),  # m, NED world (z down)
            "q_xyzw": (5, 9),  # quaternion, scalar LAST, body -> world
            "v": (9, 12),  # m/s, frame checked (named north, east, down)
            "w": (12, 15),  # rad/s, frame checked
            "a": (15, 18),  # m/s², linear acceleration (used for the frame check only)
            "alpha": (18, 21),  # rad/s², angular acceleration (not used)
            "euler": (21, 24),  # rad, roll pitch yaw (not used)
        },
    ),
    controls=ColumnMap(width=6, fields={"t": (1, 2), "u": (2, 6)}),  # u: aileron, elevator, rudder, collective
)
REQUIRED_FIELDS = {"smoother": ("t", "r", "q_xyzw", "v", "w"), "controls": ("t", "u")}


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class ImportConfig(TrajectoryConfig):
    """Every threshold of the import, with units: the pipeline's (:class:`TrajectoryConfig`) and these."""

    maneuver_suffix: str = r"[_\-]?\d+$"  # regex stripped from a directory name to give its maneuver
    invalid_variance: float = 999.0  # m², rows whose optional "pos_var" column reaches this are invalid


# The command-line flag of each setting, so that messages name what the user typed.
FLAGS = {"rate_hz": "--rate", "part_s": "--part-seconds", "gap_threshold_s": "--gap-seconds",
         "idle_skip_s": "--idle-seconds", "velocity_frame": "--velocity-frame", "rate_frame": "--rate-frame",
         "accept_inconsistent": "--accept-inconsistent",
         "start": "--start", "min_part_s": "--min-part-seconds"}


# --------------------------------------------------------------------------- parsing


@dataclasses.dataclass(frozen=True)
class Table:
    """One parsed file: numeric ``values[N, width]`` (text columns NaN) and each row's 1-based line."""

    path: str
    values: np.ndarray
    line: np.ndarray
    skipped: tuple[tuple[str, int, str], ...]  # (file, line, problem) of dropped rows

    def field(self, cmap: ColumnMap, name: str) -> np.ndarray:
        a, b = cmap.fields[name]
        return self.values[:, a:b] if b - a > 1 else self.values[:, a]

    def where(self, row: int) -> str:
        return f"{self.path}:{int(self.line[row])}"


def _fail(path, line, problem):
    raise LogFormatError(f"{path}:{line}: {problem}")


def _read_bytes(path: str) -> bytes:
    data = read_plain_file(path, LogFormatError)
    if not data.strip():
        _fail(path, 1, "empty file (no data rows)")
    return data


def _fast_parse(data: bytes, cmap: ColumnMap):
    """numpy's C parser; None when any line is unusual (the slow path then names it)."""
    try:
        arr = np.loadtxt(io.BytesIO(data), dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    if arr.shape[1] != cmap.width:
        return None
    lines_with_text = np.array([i + 1 for i, ln in enumerate(data.split(b"\n")) if ln.strip()])
    if lines_with_text.size != arr.shape[0]:
        return None
    for c in cmap.text_columns:
        arr[:, c] = np.nan
    return arr, lines_with_text


def _parse_line(tokens: list[bytes], cmap: ColumnMap) -> tuple[list[float] | None, str]:
    if len(tokens) != cmap.width:
        return None, f"expected {cmap.width} columns, found {len(tokens)}"
    row = [np.nan] * cmap.width
    for c in cmap.numeric_columns():
        try:
            row[c] = float(tokens[c])
        except ValueError:
            return None, f"non-numeric token {tokens[c].decode(errors='replace')!r} in column {c}"
    return row, ""


def _slow_parse(path: str, data: bytes, cmap: ColumnMap):
    """Line by line: the rows that parse, their lines, and ``(path, line, problem)`` of those that do not."""
    rows, lines, bad = [], [], []
    for i, raw in enumerate(data.split(b"\n"), start=1):
        tokens = raw.split()
        if not tokens:
            continue  # blank lines carry no data
        row, problem = _parse_line(tokens, cmap)
        if row is None:
            bad.append((path, i, problem))
            continue
        rows.append(row)
        lines.append(i)
    return np.array(rows, np.float64).reshape(-1, cmap.width), np.array(lines, int), bad


def _row_checks(values: np.ndarray, cmap: ColumnMap, check_quaternion: bool, tol: float) -> tuple[np.ndarray, list]:
    """Per-row problems after parsing: NaN/inf, out of range, time not increasing, non-unit quaternion."""
    bad = np.zeros(values.shape[0], bool)
    why = [""] * values.shape[0]

    def mark(mask, text_fn):
        for i in np.flatnonzero(mask & ~bad):
            why[i] = text_fn(i)
        bad[:] |= mask

    used = sorted({c for a, b in cmap.fields.values() for c in range(a, b)} - set(cmap.text_columns))
    x = values[:, used]
    finite = np.isfinite(x)
    mark(~finite.all(axis=1), lambda i: f"NaN/inf in column {used[int(np.argmin(finite[i]))]}")
    big = np.abs(np.where(finite, x, 0.0)) > MAX_ABS_VALUE
    mark(big.any(axis=1), lambda i: f"value {x[i, np.argmax(big[i])]:.6g} in column {used[int(np.argmax(big[i]))]} "
         f"is out of range (|x| > {MAX_ABS_VALUE:g}: no logged quantity is this large; float32 arithmetic overflows)")
    if check_quaternion:
        a, b = cmap.fields["q_xyzw"]
        norm = np.linalg.norm(values[:, a:b], axis=1)
        mark(~(np.abs(norm - 1.0) <= tol), lambda i: f"non-unit quaternion (|q| = {norm[i]:.6g})")
    t = values[:, cmap.fields["t"][0]]
    # a row is out of order if its time is not after every earlier good row's time
    t_good = np.where(bad, -np.inf, t)
    prev_max = np.concatenate([[-np.inf], np.maximum.accumulate(t_good)[:-1]])
    order_bad = ~bad & (t <= prev_max)
    mark(order_bad, lambda i: ("duplicate" if t[i] == prev_max[i] else "decreasing")
         + f" timestamp {t[i]:.6f} s (an earlier row has {prev_max[i]:.6f} s)")
    return bad, why


def read_log(path: str, cmap: ColumnMap, skip_bad_rows: bool = False, check_quaternion: bool = False,
             quat_norm_tol: float = 0.01) -> Table:
    """Parse and validate one log file; raise :class:`LogFormatError` ``file:line: problem`` for its first bad line.

    With ``skip_bad_rows`` bad rows are dropped instead and listed in ``Table.skipped``
    (every row may be: the flight then has no rows, and is skipped and reported).
    """
    data = _read_bytes(path)
    fast = _fast_parse(data, cmap)
    if fast is None:
        values, lines, skipped = _slow_parse(path, data, cmap)
    else:
        (values, lines), skipped = fast, []
    bad, why = _row_checks(values, cmap, check_quaternion, quat_norm_tol)
    skipped = sorted(skipped + [(path, int(lines[i]), why[i]) for i in np.flatnonzero(bad)], key=lambda s: s[1])
    if skipped and not skip_bad_rows:
        _fail(*skipped[0])
    return Table(path=path, values=values[~bad], line=lines[~bad], skipped=tuple(skipped))


# --------------------------------------------------------------------------- one flight


def find_flights(src: str) -> list[str]:
    """Flight directories under ``src`` (or ``src`` itself if it holds a smoother log), sorted."""
    if not os.path.isdir(src):
        problem = not_a_file(src, "missing directory")
        raise LogFormatError(f"{src}: {problem or 'a file, not a directory of flights'}")
    if os.path.exists(os.path.join(src, SMOOTHER_FILE)):
        return [src]
    found = sorted(
        os.path.join(src, d) for d in os.listdir(src)
        if os.path.isdir(os.path.join(src, d))
        and any(os.path.exists(os.path.join(src, d, f)) for f in (SMOOTHER_FILE, CONTROLS_FILE))
    )
    if not found:
        raise LogFormatError(f"{src}: no flight directories (expected {src}/<flight>/{SMOOTHER_FILE})")
    return found


def maneuver_of(flight_dir: str, cfg: ImportConfig) -> str:
    """Maneuver label: the directory name without a trailing number (dodging_demos3 -> dodging_demos)."""
    name = os.path.basename(os.path.normpath(flight_dir))
    return re.sub(cfg.maneuver_suffix, "", name) or name


def control_names(cols: StanfordColumns) -> tuple[str, ...]:
    """The names of the control columns: the helicopter's four sticks, or ``u0, u1, ...`` for a custom map."""
    a, b = cols.controls.fields["u"]
    return default_control_names(np.zeros((1, 1, b - a)))


def _flight(flight_dir, cols: StanfordColumns, cfg: ImportConfig, rate_hz, part_s, min_part_s,
            skip) -> tuple[Parts, FlightReport]:
    """Parse and check one flight's two files, then run the shared pipeline on their columns."""
    name = os.path.basename(os.path.normpath(flight_dir))
    sm = read_log(os.path.join(flight_dir, SMOOTHER_FILE), cols.smoother, skip, True, cfg.quat_norm_tol)
    ct = read_log(os.path.join(flight_dir, CONTROLS_FILE), cols.controls, skip)
    s, c = cols.smoother, cols.controls
    q_wxyz = sm.field(s, "q_xyzw")[:, [3, 0, 1, 2]]  # scalar-last in the log, scalar-first in helijax
    u = ct.field(c, "u")
    u = u if u.ndim == 2 else u[:, None]
    valid = None
    if "pos_var" in s.fields:  # the log marks these rows invalid (out of the vision system's view)
        valid = sm.field(s, "pos_var") < cfg.invalid_variance
    try:
        parts, rep = trajectory.from_trajectory(
            sm.field(s, "t"), sm.field(s, "r"), q_wxyz, sm.field(s, "v"), sm.field(s, "w"), u,
            control_times=ct.field(c, "t"), valid=valid, accel=sm.field(s, "a") if "a" in s.fields else None,
            control_names=control_names(cols), rate_hz=rate_hz, part_s=part_s, min_part_s=min_part_s, config=cfg,
            source=name, maneuver=maneuver_of(flight_dir, cfg), where=RowNames(sm.where, ct.where),
            trim_uncovered=skip, names=FLAGS, origin=flight_dir)
    except TrajectoryError as e:  # the pipeline names rows as file:line (``where``): a log format problem
        raise LogFormatError(str(e)) from None
    rep.skipped = [list(x) for x in sm.skipped + ct.skipped]
    rep.warnings += _protocol_warnings(rep, cfg)
    return parts, rep


def _protocol_warnings(rep: FlightReport, cfg: ImportConfig) -> list[str]:
    """The Stanford README documents >= ``idle_skip_s`` on the ground at idle: say when ``auto`` found less."""
    if cfg.start != "auto" or rep.rows == 0 or rep.dropped_s["start"] >= cfg.idle_skip_s:
        return []
    return [f"the auto start rule found only {rep.dropped_s['start']:.1f} s at rest, the Stanford logs document "
            f">= {cfg.idle_skip_s:g} s on the ground at idle; if this flight starts on the ground, check its "
            "first seconds or rerun with --start ground"]


# --------------------------------------------------------------------------- public API


def _check_settings(rate_hz: float, part_s: float, min_part_s: float, config: ImportConfig,
                    columns: StanfordColumns) -> None:
    """User-facing settings errors as :class:`HelijaxError` (one line, exit 2), before any work."""
    for file, names in REQUIRED_FIELDS.items():
        cmap = getattr(columns, file)
        missing = [n for n in names if n not in cmap.fields]
        outside = [n for n, (a, b) in cmap.fields.items() if not 0 <= a < b <= cmap.width]
        if missing or outside:
            raise HelijaxError(f"column map for {file}: missing fields {missing}, fields outside the "
                               f"{cmap.width} columns {outside}")
    if not (np.isfinite(config.invalid_variance) and config.invalid_variance > 0):
        raise HelijaxError(f"invalid_variance must be a finite number of m² > 0, got {config.invalid_variance!r}")
    trajectory.check_settings(rate_hz, part_s, min_part_s, config, FLAGS)


def import_flights(src_dir, rate_hz: float = PROTOCOL.rate_hz, part_s: float = PROTOCOL.part_s,
                   min_part_s: float = trajectory.MIN_PART_S,
                   skip_bad_rows: bool = False,
                   columns: StanfordColumns = DEFAULT_COLUMNS, config: ImportConfig = ImportConfig(),
                   progress: bool = False) -> tuple[Parts, ImportReport]:
    """Import every flight under ``src_dir`` with the paper's protocol (Section V-A).

    Args:
      src_dir: a directory of flight directories (or one flight directory).
      rate_hz: model rate after anti-alias decimation (paper: 50 Hz).
      part_s: part length [s] (paper: 10 s).
      min_part_s: a segment's tail at least this long [s] is kept as a shorter part.
      skip_bad_rows: drop malformed rows (listed in the report) instead of failing.
      columns: the column table (:data:`DEFAULT_COLUMNS`).
      config: thresholds (:class:`ImportConfig`).
    Returns:
      ``(parts, report)``: parts at ``rate_hz`` with f̃ (Eq. 1 inverse at the
      state rate, then filtered like every other channel) and body-frame v, ω.
    """
    _check_settings(rate_hz, part_s, min_part_s, config, columns)
    src_dir = os.fspath(src_dir)
    flights = find_flights(src_dir)
    if progress:
        flights = tqdm(flights, desc="flights", unit="flight", disable=None)  # silent when not a terminal
    done = [_flight(fd, columns, config, rate_hz, part_s, min_part_s, skip_bad_rows) for fd in flights]
    meta = {"generator": "helijax.data.stanford", "config": dataclasses.asdict(config),
            "state_rate_hz": config.state_rate_hz,
            "anti_alias_delay_s": pipeline.anti_alias_delay_s(config.state_rate_hz, rate_hz)}
    return trajectory.join_flights(done, src=src_dir, rate_hz=rate_hz, part_s=part_s, min_part_s=min_part_s,
                                   meta=meta, control_names=control_names(columns))


def import_to_dataset(src, out, *, overwrite: bool = False, **kwargs) -> tuple[Parts, ImportReport]:
    """:func:`import_flights` then write ``out`` atomically; nothing is written on any error.

    ``out`` is checked first (:func:`helijax.outputs.check_target`): an existing
    dataset is replaced only with ``overwrite``, anything else is refused.
    """
    outputs.check_target(out, "dataset", overwrite=overwrite)
    parts, report = import_flights(src, **kwargs)
    streams.write_dataset(parts, report, src, out, overwrite)
    return parts, report
