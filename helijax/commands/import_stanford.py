"""`helijax import-stanford SRC --out DIR`: Stanford helicopter logs -> a helijax data set.

Flags only; the work is :func:`helijax.data.stanford.import_to_dataset`.
"""

from __future__ import annotations

import dataclasses

from helijax.configs import PROTOCOL
from helijax.data import stanford, trajectory
from helijax.errors import HelijaxError

DEFAULTS = trajectory.TrajectoryConfig()


def register(sub):
    p = sub.add_parser(
        "import-stanford",
        help="import Stanford helicopter logs into a helijax data set",
        description="Parse one directory per flight (smoother.txt, controls.txt), compute f̃ with the "
        "Eq. 1 inverse at 100 Hz, decimate to --rate with an anti-alias filter and write 10 s parts "
        "(and shorter tails of at least --min-part-seconds). The start each flight spends at rest is "
        "dropped (--start); a flight that gives no part is reported and skipped. "
        "Layout and rules: data_specs/stanford.md.",
    )
    p.add_argument("src", metavar="SRC", help="directory of flight directories (or one flight directory)")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory to write (atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing helijax dataset at --out")
    p.add_argument("--skip-bad-rows", action="store_true", help="drop malformed rows (reported) instead of failing")
    p.add_argument("--rate", type=float, default=PROTOCOL.rate_hz,
                   help=f"model rate in Hz after decimation (default {PROTOCOL.rate_hz:g})")
    p.add_argument("--part-seconds", type=float, default=PROTOCOL.part_s,
                   help=f"part length in s (default {PROTOCOL.part_s:g})")
    p.add_argument("--min-part-seconds", type=float, default=None,
                   help=f"keep a segment's tail of at least this many s as a shorter part "
                        f"(default {trajectory.MIN_PART_S:g})")
    p.add_argument("--velocity-frame", choices=("world", "body", "auto"), default="world",
                   help="frame of the logged velocity columns (default world NED; auto follows the evidence)")
    p.add_argument("--rate-frame", choices=("body", "world", "auto"), default="body",
                   help="frame of the logged angular-rate columns (default body; auto follows the evidence)")
    p.add_argument("--gap-seconds", type=float, default=None,
                   help=f"split the state log at time steps longer than this (s; default {DEFAULTS.gap_threshold_s:g})")
    p.add_argument("--start", choices=("auto", "ground", "airborne"), default="auto",
                   help="what to drop at the start of each flight: auto (default) the leading stretch where the "
                   "vehicle is at rest; ground the documented protocol (--idle-seconds on the ground at idle, then "
                   "until take-off); airborne nothing")
    p.add_argument("--idle-seconds", type=float, default=None,
                   help=f"with --start ground: always drop this much at the start of each flight "
                        f"(s; default {DEFAULTS.idle_skip_s:g})")
    p.add_argument("--accept-inconsistent", action="store_true",
                   help="import a log whose quantities disagree (ṙ vs v, q̇ vs ω: a mislabelled unit or frame) "
                   "anyway; each failed check is recorded in dataset.json (import_report) and printed")
    p.set_defaults(run=run)


def run(args):
    if args.idle_seconds is not None and args.start != "ground":
        raise HelijaxError(f"--idle-seconds applies to --start ground only (got --start {args.start})")
    overrides = {"velocity_frame": args.velocity_frame, "rate_frame": args.rate_frame, "start": args.start,
                 "accept_inconsistent": args.accept_inconsistent}
    if args.gap_seconds is not None:
        overrides["gap_threshold_s"] = args.gap_seconds
    if args.idle_seconds is not None:
        overrides["idle_skip_s"] = args.idle_seconds
    config = dataclasses.replace(stanford.ImportConfig(), **overrides)
    lengths = {} if args.min_part_seconds is None else {"min_part_s": args.min_part_seconds}
    parts, report = stanford.import_to_dataset(
        args.src, args.out, rate_hz=args.rate, part_s=args.part_seconds, **lengths,
        skip_bad_rows=args.skip_bad_rows, config=config, progress=True, overwrite=args.overwrite,
    )
    print(report.summary())
    print(f"wrote {args.out}: {parts.num_parts} parts, maneuvers {', '.join(parts.maneuver_names)}")
    return 0
