"""`helijax mpc RUN [RUN ...] --task TASK`: fly the simulator with MPC on fitted models; table and figure.

Every RUN (``helijax.load_model``) becomes the model of a receding-horizon
controller (:mod:`helijax.mpc`) that flies the embedded simulator through the
chosen tasks of ``--config``'s MPC settings, beside the zero-stick and
trim-stick baselines and (unless ``--no-ideal``) the ideal controller that uses
the simulator itself as its model. With ``--out`` the results go to
``OUT/mpc.json`` (the marker of an MPC directory), ``OUT/mpc.md`` and
``OUT/mpc.png``; an existing MPC directory is replaced only with
``--overwrite``, anything else there is refused before any work.
"""

from __future__ import annotations

import dataclasses
import json
import os

from helijax import configs, mpc, outputs, plots, runs
from helijax.commands.common import add_config_flags, configured, nonnegative_int, positive_int, prepared_for
from helijax.errors import HelijaxError
from helijax.fitted import compress, fitted_relu_net, load_model
from helijax.mpc import guards


def register(sub):
    p = sub.add_parser("mpc", help="fly the simulator with MPC on fitted models; write the table and figure")
    p.add_argument("runs", nargs="*", metavar="RUN", help="run directories written by 'helijax fit' or reproduce "
                   "(at least one, unless --print-config)")
    p.add_argument("--task", nargs="+", default=None, metavar="TASK",
                   help="tasks to fly (default: every task of the cut; full: flips rolls tictocs funnel loop)")
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS),
                   help="MPC settings: paper (10 s aerobatics, 0.7 s horizon) or tiny (CI)")
    p.add_argument("--cut", default="full", choices=("full", "report"),
                   help="full: all five tasks, 10 seeds (make mpc); report: make reproduce's (flips, funnel; 4 seeds)")
    p.add_argument("--seeds", type=positive_int, default=None, help="flights per task (default: the cut's)")
    p.add_argument("--replan-hz", type=float, default=None,
                   help="solves per second, 50 (every control step) or 10 (default: the config's); the Adam "
                        "steps per solve scale with it so their number per second stays (10 at 10 Hz, 2 at 50 Hz)")
    p.add_argument("--iterations", type=positive_int, default=None,
                   help="Adam steps per solve (default: the config's, scaled to --replan-hz)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of every flight's draws")
    p.add_argument("--no-ideal", action="store_true", help="leave out the ideal controller (the simulator as model)")
    p.add_argument("--guard", nargs="+", default=None, choices=GUARDS, metavar="GUARD",
                   help="keep each controller inside its model's training data: sticks (each stick within its "
                        "range there), rate (each stick's |du/dt| at most its --rate-quantile there), clamp (the "
                        "model reads every window feature clipped to its range there); none: no guard (default: "
                        "the config's)")
    p.add_argument("--rate-quantile", type=float, default=None, metavar="Q",
                   help="the quantile of each stick's |du/dt| in the training data that bounds it under the rate "
                        "guard, in (0, 1] (1: the largest; default: the config's)")
    p.add_argument("--relu-uncompressed", action="store_true",
                   help="fly relu-net with its full heads (default: compressed for real time, from its run's data)")
    p.add_argument("--out", default=None, help="directory to write mpc.json, mpc.md and mpc.png")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier MPC directory at --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_flags(p, "the cut's MPC config (StudyConfig.mpc_full or .mpc)", "solver.iterations=20")
    p.set_defaults(run=run)


def mpc_config(args) -> configs.MpcConfig:
    """The config's MPC settings with the command line's flags, then ``--set``, checked (at the study's rate)."""
    study = configs.get(args.config)
    config = study.mpc_full if args.cut == "full" else study.mpc
    if args.seeds is not None:
        config = dataclasses.replace(config, seeds=args.seeds)
    if args.replan_hz is not None or args.iterations is not None:
        hz = config.solver.replan_hz if args.replan_hz is None else args.replan_hz
        config = dataclasses.replace(config, solver=config.solver.at_rate(hz, args.iterations))
    if args.no_ideal:
        config = dataclasses.replace(config, ideal=False)
    if args.relu_uncompressed:
        config = dataclasses.replace(config, relu_compressed=False)
    if args.guard is not None:
        config = dataclasses.replace(config, guard=guard_of(args.guard, config.guard.rate_quantile))
    if args.rate_quantile is not None:
        config = dataclasses.replace(config, guard=dataclasses.replace(config.guard, rate_quantile=args.rate_quantile))
    config = configured(config, args, rate_hz=study.protocol.rate_hz)
    for name in args.task or ():
        config.task(name)
    return config


GUARDS = ("sticks", "rate", "clamp", "none")


def guard_of(names, rate_quantile: float = 1.0) -> configs.MpcGuard:
    """``--guard`` words as an :class:`~helijax.configs.MpcGuard` (``none`` alone: no guard); ``rate`` bounds each
    stick's |u̇| by its ``rate_quantile`` in the training data."""
    if "none" in names and len(names) > 1:
        raise HelijaxError(f"--guard none cannot be combined with {', '.join(n for n in names if n != 'none')}")
    return configs.MpcGuard(sticks="data" if "sticks" in names else "box", stick_rate="rate" in names,
                            clamp_inputs="clamp" in names, rate_quantile=rate_quantile)


def run_data(run_dir, cache: dict | None = None):
    """The data a run was fitted on, prepared as it was (shared through ``cache``), or None when it is not here."""
    meta = runs.read_meta(run_dir)
    data = (meta.get("data") or {}).get("path")
    if not (data and os.path.isdir(data)):
        return None
    cache = {} if cache is None else cache
    return prepared_for(meta, data, cache.setdefault(os.path.abspath(data), {}))


def controller_model(run_dir, model, config: configs.MpcConfig, prepared=None):
    """relu-net compressed for real time (``config.relu_compressed``) from the data its run records; else as is."""
    if not fitted_relu_net(model) or not config.relu_compressed:
        return model
    if prepared is None:
        print(f"warning: {run_dir}: its dataset is not here to compress {model.name}; flying it uncompressed")
        return model
    return compress(model, prepared, config.relu_compress)[0]


def row_names(run_dirs) -> list[str]:
    """A table row per run, named by its directory (``parent/name`` where two share a name)."""
    parts = [os.path.normpath(os.path.abspath(r)).split(os.sep) for r in run_dirs]
    names = [p[-1] for p in parts]
    for depth in range(2, max(len(p) for p in parts) + 1):
        if len(set(names)) == len(names):
            break
        names = [os.sep.join(p[-depth:]) if names.count(n) > 1 else n for p, n in zip(parts, names, strict=True)]
    return names


def run(args):
    config = mpc_config(args)
    if args.print_config:
        return 0
    if not args.runs:
        raise HelijaxError("mpc needs at least one RUN")
    if args.out:
        outputs.check_target(args.out, "mpc", overwrite=args.overwrite)
    models, ranges, cache = {}, {}, {}
    for run_dir, row in zip(args.runs, row_names(args.runs), strict=True):
        prepared = run_data(run_dir, cache)  # for relu-net's compression, the guards and the table's u̇ column
        models[row] = controller_model(run_dir, load_model(run_dir), config, prepared)
        if prepared is not None:
            ranges[row] = guards.data_range(prepared.splits["train"], config.guard)
        elif config.guard.any:
            raise HelijaxError(f"{run_dir}: the MPC guard needs the data the run was fitted on, which is not here "
                               f"({(runs.read_meta(run_dir).get('data') or {}).get('path')}); pass --guard none to "
                               "fly without it")
    block, flights = mpc.evaluate_models(models, config, seed=args.seed, task_names=args.task,
                                         progress=not args.quiet, ranges=ranges)
    table = "\n".join(mpc.mpc_table(block) + [""] + mpc.ranking_lines(block)) + "\n"
    print(table, end="")
    if args.out:
        with outputs.staged(args.out, "mpc", overwrite=args.overwrite) as tmp:
            png = plots.mpc_trajectories(mpc.figure_data(block, flights), os.path.join(tmp, "mpc.png"))
            outputs.write_text_atomic(os.path.join(tmp, "mpc.md"), table)
            body = mpc.payload(block, config, runs=[os.path.abspath(r) for r in args.runs],
                               figure=os.path.join(os.path.abspath(args.out), os.path.basename(str(png))))
            # mpc.json last: it marks a complete MPC directory
            with open(os.path.join(tmp, "mpc.json"), "w") as fh:
                json.dump(body, fh, indent=1, allow_nan=False)
        print(f"wrote {os.path.join(args.out, 'mpc.json')}")
    return 0
