"""`helijax import-log --format csv|dataflash|ulog SRC --out DIR`: flight logs -> a helijax data set.

Flags only; the work is :func:`helijax.data.streams.import_to_dataset` with one of
:func:`helijax.data.csv_log.import_csv`, :func:`helijax.data.dataflash.import_dataflash`
and :func:`helijax.data.ulog.import_ulog`.
"""

from __future__ import annotations

import dataclasses

from tqdm import tqdm

from helijax.configs import PROTOCOL
from helijax.data import csv_log, dataflash, streams, trajectory, ulog
from helijax.errors import HelijaxError

DEFAULTS = streams.LogConfig()
FORMATS = ("csv", "dataflash", "ulog")
# flags that only one format reads: flag -> (argparse dest, format)
FORMAT_FLAGS = {"--columns": ("columns", "csv"), "--attitude": ("attitude", "dataflash"),
                "--rates": ("rates", "dataflash"), "--ekf-core": ("ekf_core", "dataflash"),
                "--imu": ("imu", "dataflash"), "--controls": ("controls", "ulog")}


def register(sub):
    p = sub.add_parser(
        "import-log",
        help="import CSV, ArduPilot DataFlash (.bin) or PX4 ULog (.ulg) flight logs into a helijax data set",
        description="Read one log file per flight (or a directory of them), resample every logged quantity onto "
        "one state clock (--state-rate; gaps split the flight), hold the controls on it (never interpolated), "
        "compute f̃ with the Eq. 1 inverse, decimate to --rate and write 10 s parts. Formats, mappings, units "
        "and frames: data_specs/logs.md.",
    )
    p.add_argument("src", metavar="SRC", help="a log file, or a directory of them (one flight each)")
    p.add_argument("--format", required=True, choices=FORMATS, help="the log format")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory to write (atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing helijax dataset at --out")
    p.add_argument("--skip-bad-rows", action="store_true",
                   help="drop bad rows/samples and a truncated or corrupt tail (each reported) instead of failing")
    p.add_argument("--rate", type=float, default=PROTOCOL.rate_hz,
                   help=f"model rate in Hz after decimation (default {PROTOCOL.rate_hz:g})")
    p.add_argument("--part-seconds", type=float, default=PROTOCOL.part_s,
                   help=f"part length in s (default {PROTOCOL.part_s:g})")
    p.add_argument("--min-part-seconds", type=float, default=trajectory.MIN_PART_S,
                   help=f"keep a segment's tail of at least this many s as a shorter part "
                        f"(default {trajectory.MIN_PART_S:g})")
    p.add_argument("--state-rate", type=float, default=DEFAULTS.state_rate_hz,
                   help=f"the state clock in Hz, where f̃ is computed (default {DEFAULTS.state_rate_hz:g})")
    p.add_argument("--gap-factor", type=float, default=DEFAULTS.stream_gap_factor,
                   help=f"a logged quantity's time step over this many of its median steps is a gap, which splits "
                        f"the flight (default {DEFAULTS.stream_gap_factor:g}: any lost sample)")
    p.add_argument("--start", choices=("auto", "ground", "airborne"), default="auto",
                   help="what to drop at the start of each flight: auto (default) the leading stretch at rest; "
                   "ground --idle-seconds, then until take-off; airborne nothing")
    p.add_argument("--idle-seconds", type=float, default=None,
                   help=f"with --start ground: always drop this much at the start of each flight "
                        f"(s; default {DEFAULTS.idle_skip_s:g})")
    p.add_argument("--frames", choices=("log", "auto"), default="log",
                   help="frames of v and ω: as the format (or the column map) says (default), or auto: per flight, "
                   "whichever of world and body the data fit better")
    p.add_argument("--accept-inconsistent", action="store_true",
                   help="import a log whose quantities disagree (ṙ vs v, q̇ vs ω: a mislabelled unit or frame) "
                   "anyway; each failed check is recorded in dataset.json (import_report) and printed")
    p.add_argument("--columns", metavar="MAP.toml", default=None, help="csv: the TOML column map (required)")
    p.add_argument("--attitude", choices=dataflash.ATTITUDE_SOURCES, default=None,
                   help="dataflash: attitude from the EKF quaternion (XKQ/NKQ) or ATT (default auto: the EKF's)")
    p.add_argument("--rates", choices=dataflash.RATE_SOURCES, default=None,
                   help="dataflash: body rates from RATE or the IMU gyro (default auto: RATE)")
    p.add_argument("--ekf-core", type=int, default=None, help="dataflash: the EKF core (lane) to read (default 0)")
    p.add_argument("--imu", type=int, default=None, help="dataflash: the IMU instance for --rates IMU (default 0)")
    p.add_argument("--controls", choices=ulog.CONTROL_SOURCES, default=None,
                   help="ulog: manual_control_setpoint sticks (default manual), or the torque and thrust setpoints")
    p.set_defaults(run=run)


def _check_flags(args) -> None:
    """Flags of another format, or a csv import without its map: one line naming the flag."""
    for flag, (dest, fmt) in FORMAT_FLAGS.items():
        if getattr(args, dest) is not None and args.format != fmt:
            raise HelijaxError(f"{flag} applies to --format {fmt} only (got --format {args.format})")
    if args.format == "csv" and args.columns is None:
        raise HelijaxError("--format csv needs --columns MAP.toml (the column map; data_specs/logs.md)")
    if args.idle_seconds is not None and args.start != "ground":
        raise HelijaxError(f"--idle-seconds applies to --start ground only (got --start {args.start})")


def _importer(args):
    """The front end's import function and its format-specific arguments."""
    if args.format == "csv":
        return csv_log.import_csv, {"columns": args.columns}
    if args.format == "dataflash":
        given = {k: getattr(args, k) for k in ("attitude", "rates", "ekf_core", "imu") if getattr(args, k) is not None}
        return dataflash.import_dataflash, {"options": dataclasses.replace(dataflash.DEFAULT_OPTIONS, **given)}
    return ulog.import_ulog, {"controls": args.controls or "auto"}


def _progress(paths):
    return tqdm(paths, desc="logs", unit="log", disable=None)  # silent when not a terminal


def run(args):
    _check_flags(args)
    overrides = {"start": args.start, "state_rate_hz": args.state_rate, "stream_gap_factor": args.gap_factor,
                 "accept_inconsistent": args.accept_inconsistent}
    if args.idle_seconds is not None:
        overrides["idle_skip_s"] = args.idle_seconds
    if args.frames == "auto":
        overrides.update(velocity_frame="auto", rate_frame="auto")
    config = dataclasses.replace(DEFAULTS, **overrides)
    importer, extra = _importer(args)
    parts, report = streams.import_to_dataset(
        importer, args.src, args.out, overwrite=args.overwrite, rate_hz=args.rate, part_s=args.part_seconds,
        min_part_s=args.min_part_seconds, config=config, skip=args.skip_bad_rows, progress=_progress, **extra)
    print(report.summary())
    print(f"wrote {args.out}: {parts.num_parts} parts, controls {', '.join(parts.control_names)}, "
          f"maneuvers {', '.join(parts.maneuver_names)}")
    return 0
