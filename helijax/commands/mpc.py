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
from helijax.commands.common import nonnegative_int, positive_int, prepared_for
from helijax.fitted import compress, load_model


def register(sub):
    p = sub.add_parser("mpc", help="fly the simulator with MPC on fitted models; write the table and figure")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories written by 'helijax fit' or reproduce")
    p.add_argument("--task", nargs="+", default=None, metavar="TASK",
                   help="tasks to fly (default: every task of the cut; full: flips rolls tictocs funnel loop)")
    p.add_argument("--config", default="paper", choices=sorted(configs.CONFIGS),
                   help="MPC settings: paper (10 s aerobatics, 0.7 s horizon) or tiny (CI)")
    p.add_argument("--cut", default="full", choices=("full", "report"),
                   help="full: all five tasks, 10 seeds (make mpc); report: make reproduce's (flips, funnel; 4 seeds)")
    p.add_argument("--seeds", type=positive_int, default=None, help="flights per task (default: the cut's)")
    p.add_argument("--replan-hz", type=float, default=None,
                   help="solves per second, 50 (every control step) or 10 (default: the config's)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of every flight's draws")
    p.add_argument("--no-ideal", action="store_true", help="leave out the ideal controller (the simulator as model)")
    p.add_argument("--relu-uncompressed", action="store_true",
                   help="fly relu-net with its full heads (default: compressed for real time, from its run's data)")
    p.add_argument("--out", default=None, help="directory to write mpc.json, mpc.md and mpc.png")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier MPC directory at --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def mpc_config(args) -> configs.MpcConfig:
    """The config's MPC settings with the command line's overrides, checked."""
    study = configs.get(args.config)
    config = study.mpc_full if args.cut == "full" else study.mpc
    if args.seeds is not None:
        config = dataclasses.replace(config, seeds=args.seeds)
    if args.replan_hz is not None:
        config = dataclasses.replace(config, solver=dataclasses.replace(config.solver, replan_hz=args.replan_hz))
    if args.no_ideal:
        config = dataclasses.replace(config, ideal=False)
    if args.relu_uncompressed:
        config = dataclasses.replace(config, relu_compressed=False)
    for name in args.task or ():
        config.task(name)
    return config.validate()


def controller_model(run_dir, model, config: configs.MpcConfig):
    """relu-net compressed for real time (``config.relu_compressed``) from the data its run records; else as is."""
    if model.name != "relu-net" or not config.relu_compressed:
        return model
    meta = runs.read_meta(run_dir)
    data = (meta.get("data") or {}).get("path")
    if not data or not os.path.isdir(data):
        print(f"warning: {run_dir}: its dataset ({data}) is not here to compress relu-net; flying it uncompressed")
        return model
    prepared = prepared_for(meta, data, {})
    return compress(model, prepared, config.relu_compress)[0]


def run(args):
    config = mpc_config(args)
    if args.out:
        outputs.check_target(args.out, "mpc", overwrite=args.overwrite)
    models = {}
    for run_dir in args.runs:
        model = controller_model(run_dir, load_model(run_dir), config)
        key = model.name if model.name not in models else f"{model.name}@{os.path.basename(os.path.normpath(run_dir))}"
        models[key] = model
    block, flights = mpc.evaluate_models(models, config, seed=args.seed, task_names=args.task,
                                         progress=not args.quiet)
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
