"""`helijax simulate`: generate a simulator data set (by default into the shared cache under data/)."""

from __future__ import annotations

import time

from helijax import outputs
from helijax.commands.common import nonnegative_int
from helijax.data import save_dataset
from helijax.sim import AIRFRAMES, cache, get_preset, simulate


def register(sub):
    p = sub.add_parser("simulate", help="generate a simulator data set (the default data source)")
    p.add_argument("--preset", default="tiny",
                   help="tiny (CI, 38 parts) or paper (629 parts of 10 s); tiny-exact / paper-exact log the true "
                        "states instead of the IMU + vision + smoother estimates")
    p.add_argument("--vehicle", default=cache.DEFAULT_VEHICLE, choices=sorted(AIRFRAMES),
                   help="airframe: n9 (Synergy N9 class, the Stanford vehicle; default), rmax (Yamaha R-MAX class, "
                        "88 kg), 450 (450-size electric)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="PRNG seed; the same seed gives bit-identical files")
    p.add_argument("--out", default=None,
                   help=f"dataset directory to write (default: the cache directory under {cache.DEFAULT_ROOT}/ "
                        "that 'helijax reproduce' reads)")
    p.add_argument("--format", default="dataset", choices=("dataset", "stanford"),
                   help="dataset: a helijax dataset (default); stanford: one flight directory per part in the "
                        "Stanford layout (smoother.txt, controls.txt), for 'helijax import-stanford'")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output of the same kind at --out")
    p.add_argument("--quiet", "--no-progress", dest="no_progress", action="store_true",
                   help="hide the progress bar (--no-progress: the older spelling)")
    p.set_defaults(run=run)


def run(args):
    preset = get_preset(args.preset)
    kind = "dataset" if args.format == "dataset" else "logs"
    out = args.out or cache.sim_dir(preset.name, args.seed, vehicle=args.vehicle) + (
        "" if kind == "dataset" else "-stanford-logs")
    outputs.check_target(out, kind, overwrite=args.overwrite)
    t0 = time.perf_counter()
    parts = simulate(preset, seed=args.seed, progress=not args.no_progress, vehicle=args.vehicle)
    if kind == "dataset":
        save_dataset(parts, out, overwrite=args.overwrite)
    else:
        cache.write_logs(parts, out, overwrite=args.overwrite)
    print(
        f"wrote {out}: {parts.num_parts} parts × {preset.part_s:g} s at {parts.rate_hz:g} Hz "
        f"(preset {preset.name}, vehicle {args.vehicle}, seed {args.seed}); discarded and regenerated "
        f"{parts.meta['discarded']} parts that left controlled flight; {time.perf_counter() - t0:.1f} s"
    )
    return 0
