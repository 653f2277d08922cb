"""`helijax evaluate RUN [RUN ...] --data DIR`: metrics of fitted runs.

Each RUN gets ``metrics.json`` and ``metrics.md``; with ``--out`` the runs are
also written side by side there (a comparison directory, marked by
``comparison.json``), with improvement % over linear-accel. Every run and the
``--out`` target are checked before anything is evaluated or written. The data
must be the data RUN was fitted on (same hash), so the test split is the one held
out at fit time; ``--allow-other-data`` overrides that.
"""

from __future__ import annotations

import json
import os
import sys

from helijax import configs, evaluation, outputs, report, runs
from helijax.commands.common import positive_float, prepared_for
from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("evaluate", help="evaluate fitted runs, write metrics.json and metrics.md")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories written by 'helijax fit' or reproduce")
    p.add_argument("--data", required=True, help="dataset directory the runs were fitted on")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split to evaluate (default test)")
    p.add_argument("--out", default=None, help="also write all runs side by side to OUT/metrics.{json,md}")
    p.add_argument("--overwrite", action="store_true", help="replace an existing comparison at --out")
    p.add_argument("--allow-other-data", action="store_true", help="evaluate on data other than the fit's")
    p.add_argument("--no-rollouts", action="store_true", help="one-step scores only (no free-run rollouts)")
    p.add_argument("--rollout-seconds", type=positive_float, default=configs.ROLLOUT.horizon_s,
                   help=f"free-run length in s (default {configs.ROLLOUT.horizon_s:g}; horizons past it are dropped)")
    p.set_defaults(run=run)


def _write(directory, metrics: dict) -> None:
    evaluation.write_metrics(os.path.join(directory, "metrics.json"), metrics)
    outputs.write_text_atomic(os.path.join(directory, "metrics.md"), evaluation.markdown_table(metrics)
                              + scores_markdown(metrics))


def scores_markdown(metrics: dict) -> str:
    """One step and free run side by side, and the rollout table, when the entries have rollouts."""
    if not any("rollout" in e for e in metrics.values()):
        return ""
    split = next(iter(metrics.values()))["split"]
    return "\n".join(["", f"## One step and free run, {split} split", "", *report.scoreboard(metrics), "",
                      f"## Rollouts, {split} split", "", *report.rollout_table(metrics)]) + "\n"


def load_checked(run_dirs, data_dir, allow_other_data: bool) -> list:
    """Every run loaded and checked against the data before any work: ``[(run_dir, spec, params, meta)]``."""
    digest = runs.data_hash(data_dir)
    loaded = []
    for run_dir in run_dirs:
        spec, params, meta = runs.load_run(run_dir)
        fitted_on = (meta.get("data") or {}).get("sha256")
        if fitted_on != digest and not allow_other_data:
            raise HelijaxError(
                f"{data_dir} is not the data {run_dir} was fitted on ({(meta.get('data') or {}).get('path')}, "
                f"sha256 {str(fitted_on)[:12]} vs {digest[:12]}); pass --allow-other-data to evaluate anyway")
        loaded.append((run_dir, spec, params, meta))
    return loaded


def _add_rollouts(entry: dict, spec, params, meta: dict, prepared, args, run_dir) -> None:
    """The entry's free-run block; a split with no part long enough is said on stderr and scored one step only."""
    try:
        config = runs.rollout_config_for(meta, prepared, evaluation.rollout_config(args.rollout_seconds))
        entry["rollout"] = evaluation.evaluate_model_rollouts(spec, params, prepared, args.split, config)
    except HelijaxError as err:
        print(f"helijax evaluate: warning: {run_dir}: no rollouts ({err}); try a shorter --rollout-seconds",
              file=sys.stderr)


def check_controls(run_dir, meta: dict, prepared, data_dir) -> None:
    """The data must carry the controls the run was fitted with (also with --allow-other-data)."""
    want, got = list(meta.get("controls") or []), list(prepared.control_names)
    if len(want) != len(got):
        raise HelijaxError(f"{data_dir} has {len(got)} control channels ({', '.join(got)}), but {run_dir} was fitted "
                           f"with {len(want)} ({', '.join(want)}); its model cannot read this data")


def run(args):
    if args.out:
        outputs.check_target(args.out, "comparison", overwrite=args.overwrite)
    loaded = load_checked(args.runs, args.data, args.allow_other_data)
    combined, per_run, cache = {}, [], {}
    for run_dir, _spec, _params, meta in loaded:
        check_controls(run_dir, meta, prepared_for(meta, args.data, cache), args.data)
    for run_dir, spec, params, meta in loaded:
        prepared = prepared_for(meta, args.data, cache)
        entry = evaluation.evaluate_model(spec, params, prepared, args.split)
        bad = evaluation.first_nonfinite(entry)
        if bad is not None:
            raise HelijaxError(f"{run_dir}: metric {bad} is not finite (the model predicts NaN/inf); nothing written")
        if not args.no_rollouts:
            _add_rollouts(entry, spec, params, meta, prepared, args, run_dir)
        for warning in (meta.get("fit") or {}).get("warnings", []):
            if "over-fitted" in warning:
                print(f"helijax evaluate: warning: {run_dir}: {warning} (at fit time)", file=sys.stderr)
        name = spec.name
        key = name if name not in combined else f"{name}@{os.path.basename(os.path.normpath(run_dir))}"
        combined[key] = entry
        per_run.append((run_dir, name, entry))
    for run_dir, name, entry in per_run:
        _write(run_dir, {name: entry})
        print(f"{run_dir}: {name} {args.split} {evaluation.score_line(entry)}")
    if args.out:
        with outputs.staged(args.out, "comparison", overwrite=args.overwrite) as tmp:
            _write(tmp, evaluation.with_improvement(combined))
            with open(os.path.join(tmp, "comparison.json"), "w") as fh:
                json.dump({"runs": [os.path.abspath(r) for r in args.runs], "data": os.path.abspath(args.data),
                           "split": args.split, "models": list(combined)}, fh, indent=1)
        print(f"wrote {os.path.join(args.out, 'metrics.json')}")
    return 0
