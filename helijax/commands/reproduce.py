"""`helijax reproduce`: the paper's whole study on the simulator (or on --data), written to a report."""

import dataclasses

from helijax import configs, store, study
from helijax.commands.common import add_config_flags, configured, nonnegative_int
from helijax.data import pipeline
from helijax.data.dataset import load_dataset
from helijax.errors import HelijaxError
from helijax.sim import cache


def register(sub):
    p = sub.add_parser("reproduce", help="run the paper's whole study and write reports/<run>/report.md")
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS), help="study config (default paper)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the data, split and every model")
    p.add_argument("--recipe", default=None, choices=("fast", "paper"),
                   help="ReLU training recipe: fast (ours, the config's default) or paper (Section V-B)")
    p.add_argument("--data", default=None, help="a helijax dataset directory (default: the simulator's preset)")
    p.add_argument("--vehicle", default=None, choices=("n9", "rmax", "450"),
                   help="simulator airframe when no --data is given (default n9, the Stanford vehicle)")
    p.add_argument("--out", default="reports",
                   help="reports root; the run goes to OUT/<data>-<config>-<recipe>-seed<S>")
    p.add_argument("--overwrite", action="store_true", help="replace an existing report of the same run")
    p.add_argument("--cache", default=cache.DEFAULT_ROOT, help="where simulated data sets are cached")
    p.add_argument("--store", default=None,
                   help="the stage store: each stage's result is kept there and reused by a later run with the same "
                        f"settings, data and code (default ${store.ENV}, else store/ beside --cache)")
    p.add_argument("--no-store", action="store_true", help="keep no stage results: every stage runs")
    p.add_argument("--paper-only", action="store_true", help="skip the beyond-the-paper models and rollouts")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_config_flags(p, "the study config (recorded in study.json, hashed into the report's name)",
                     "mpc.seeds=2 --set fig6_steps=100")
    p.set_defaults(run=run)


def check_split(data_dir: str, num_parts: int, seed: int, sizes) -> None:
    """Refuse data too small for the study's split before any work (so no empty --out is left behind)."""
    empty = [k for k, v in pipeline.split_parts(num_parts, seed, sizes).items() if len(v) == 0]
    if empty:
        need = next((n for n in range(num_parts + 1, 10_000)
                     if all(len(v) for v in pipeline.split_parts(n, seed, sizes).values())), None)
        raise HelijaxError(f"{data_dir}: {num_parts} parts are too few for the study's split "
                           f"{'/'.join(str(n) for n in sizes)} by part: the {' and '.join(empty)} split would get "
                           f"0 parts" + (f" (at least {need} parts are needed)" if need else ""))


def run(args):
    config = configured(configs.get(args.config), args)
    if args.print_config:
        return 0
    if args.data:
        check_split(args.data, load_dataset(args.data).num_parts, args.seed, config.protocol.split)
    if args.vehicle:
        config = dataclasses.replace(config, sim_vehicle=args.vehicle)
    study.run_study(config, seed=args.seed, recipe=args.recipe, data_dir=args.data,
                    out_root=args.out, cache_root=args.cache, progress=not args.quiet,
                    extensions=not args.paper_only, overwrite=args.overwrite, overrides=tuple(args.overrides),
                    store_root=None if args.no_store else (args.store or store.default_root(args.cache)))
    return 0
