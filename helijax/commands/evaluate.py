"""`helijax evaluate RUN [RUN ...] --data DIR`: metrics of fitted runs.

Each RUN gets ``metrics.json`` and ``metrics.md``; with ``--out`` the runs are
also written side by side there, with improvement % over linear-accel.
The data must be the data RUN was fitted on (same hash), so the test split
is the one held out at fit time; ``--allow-other-data`` overrides that.
"""

from __future__ import annotations

import json
import os

from helijax import evaluation, models
from helijax.commands.fit import MODEL_JSON, data_hash, prepare_data
from helijax.errors import HelijaxError


def register(sub):
    p = sub.add_parser("evaluate", help="evaluate fitted runs, write metrics.json and metrics.md")
    p.add_argument("runs", nargs="+", metavar="RUN", help="run directories written by 'helijax fit'")
    p.add_argument("--data", required=True, help="dataset directory the runs were fitted on")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="split to evaluate (default test)")
    p.add_argument("--out", default=None, help="also write all runs side by side to OUT/metrics.{json,md}")
    p.add_argument("--allow-other-data", action="store_true", help="evaluate on data other than the fit's")
    p.set_defaults(run=run)


def read_run(run_dir) -> dict:
    """A run's ``model.json``; :class:`HelijaxError` if the directory is not a fitted run."""
    path = os.path.join(run_dir, MODEL_JSON)
    if not os.path.isdir(run_dir):
        raise HelijaxError(f"{run_dir}: no such run directory")
    if not os.path.isfile(path):
        raise HelijaxError(f"{path}: missing (was '{run_dir}' written by 'helijax fit'?)")
    try:
        with open(path) as fh:
            return json.load(fh)
    except json.JSONDecodeError as e:
        raise HelijaxError(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None


def _write(directory, metrics: dict) -> None:
    evaluation.write_metrics(os.path.join(directory, "metrics.json"), metrics)
    with open(os.path.join(directory, "metrics.md"), "w") as fh:
        fh.write(evaluation.markdown_table(metrics))


def evaluate_run(run_dir, data_dir, split: str, digest: str, allow_other_data: bool, cache: dict) -> tuple[str, dict]:
    """``(model name, metrics entry)`` of one run; ``cache`` shares prepared data between runs."""
    meta = read_run(run_dir)
    if meta["data"]["sha256"] != digest and not allow_other_data:
        raise HelijaxError(
            f"{data_dir} is not the data {run_dir} was fitted on ({meta['data']['path']}, "
            f"sha256 {meta['data']['sha256'][:12]} vs {digest[:12]}); pass --allow-other-data to evaluate anyway"
        )
    spec = models.get(meta["model"])
    prep = meta["prepare"]
    key = (prep["rate_hz"], prep["horizon_s"], prep["seed"])
    if key not in cache:
        cache[key] = prepare_data(data_dir, *key)
    params = spec.load(run_dir)
    return spec.name, evaluation.evaluate_model(spec, params, cache[key], split)


def run(args):
    digest = data_hash(args.data)
    combined, cache = {}, {}
    for run_dir in args.runs:
        name, entry = evaluate_run(run_dir, args.data, args.split, digest, args.allow_other_data, cache)
        _write(run_dir, {name: entry})
        key = name if name not in combined else f"{name}@{os.path.basename(os.path.normpath(run_dir))}"
        combined[key] = entry
        rms = entry["rms"]
        print(f"{run_dir}: {name} {args.split} RMS fv_z {rms['fv_z']:.4g}, overall {rms['overall']:.4g}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        _write(args.out, evaluation.with_improvement(combined))
        print(f"wrote {os.path.join(args.out, 'metrics.json')}")
    return 0
