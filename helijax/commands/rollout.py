"""`helijax rollout RUN [RUN ...] --data DIR --out OUT`: multi-step rollouts of fitted runs, table and figure.

Every RUN is rolled out from the starts of the test split it was fitted with
(``helijax.rollout``), scored like the report's rollout section
(``helijax.evaluation.rollout_metrics``) and written side by side to
``OUT/rollout.json`` (the marker of a rollout directory), ``OUT/rollout.md`` and
``OUT/rollout.png``.
"""

from __future__ import annotations

import json
import os

from helijax import configs, evaluation, outputs, plots, report, runs
from helijax.commands.common import positive_float, prepared_for
from helijax.commands.evaluate import check_controls, load_checked
from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("rollout", help="roll fitted runs out on their test split; write the table and figure")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories written by 'helijax fit' or reproduce")
    p.add_argument("--data", required=True, help="dataset directory the runs were fitted on")
    p.add_argument("--out", required=True, help="directory to write rollout.json, rollout.md and rollout.png")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier rollout directory at --out")
    p.add_argument("--seconds", type=positive_float, default=configs.ROLLOUT.horizon_s,
                   help=f"rollout length in s (default {configs.ROLLOUT.horizon_s:g})")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split to roll out on")
    p.add_argument("--allow-other-data", action="store_true", help="roll out on data other than the fit's")
    p.set_defaults(run=run)


rollout_config = evaluation.rollout_config  # the report's settings, at another length


def run(args):
    outputs.check_target(args.out, "rollout", overwrite=args.overwrite)
    loaded = load_checked(args.runs, args.data, args.allow_other_data)
    config = rollout_config(args.seconds)
    blocks, cache = {}, {}
    for run_dir, spec, params, meta in loaded:
        prepared = prepared_for(meta, args.data, cache)
        check_controls(run_dir, meta, prepared, args.data)
        steps = int(round(args.seconds * float(meta["rate_hz"])))
        if steps < 1:
            raise HelijaxError(f"--seconds {args.seconds:g} is shorter than one step of {run_dir} "
                               f"({1 / float(meta['rate_hz']):g} s at {float(meta['rate_hz']):g} Hz)")
        lengths = prepared.splits[args.split].parts.length
        need = prepared.num_lags + 1 + steps  # features.rollout_starts: the history window, then the steps
        if not len(lengths) or int(lengths.max()) < need:
            rate = float(meta["rate_hz"])
            longest = f"the longest is {int(lengths.max()) / rate:g} s" if len(lengths) else "it has no part"
            raise HelijaxError(f"{args.data}: no {args.split} part is long enough for a {args.seconds:g} s rollout "
                               f"of {run_dir} ({longest}; a rollout needs {need / rate:g} s: "
                               f"{(need - steps) / rate:g} s of history, then {steps / rate:g} s)")
        key = spec.name if spec.name not in blocks else f"{spec.name}@{os.path.basename(os.path.normpath(run_dir))}"
        result = evaluation.evaluate_rollouts({key: (spec.predict_window, params)}, prepared.splits[args.split],
                                              prepared.maneuver_names, runs.rollout_config_for(meta, prepared, config))
        blocks[key] = result["models"][key]
    metrics = {name: {"rollout": block} for name, block in blocks.items()}
    with outputs.staged(args.out, "rollout", overwrite=args.overwrite) as tmp:
        png = plots.rollout_curves(blocks, os.path.join(tmp, "rollout.png"),
                                   title=f"{args.split} rollouts: RMS error against horizon")
        table = "\n".join(report.rollout_table(metrics)) + "\n"
        outputs.write_text_atomic(os.path.join(tmp, "rollout.md"), table)
        payload = {"runs": [os.path.abspath(r) for r in args.runs], "data": os.path.abspath(args.data),
                   "split": args.split, "config": evaluation.rollout_config_json(config), "models": blocks,
                   "figure": os.path.join(os.path.abspath(args.out), os.path.basename(str(png)))}
        with open(os.path.join(tmp, "rollout.json"), "w") as fh:
            json.dump(outputs.jsonable(payload), fh, indent=1, allow_nan=False)
    print(table, end="")
    print(f"wrote {os.path.join(args.out, 'rollout.json')}")
    return 0
