"""`helijax fit MODEL --data DIR --out RUN`: fit a registry model and save it in RUN.

RUN holds ``model.json`` (model name, the data's hash and path, how the data
was prepared, the config) and whatever the model's ``save`` writes. Generic
flags live here; a model adds its own through ``ModelSpec.add_arguments``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

from helijax import models
from helijax.errors import HelijaxError

RUN_FORMAT_VERSION = 1
MODEL_JSON = "model.json"


def register(sub):
    p = sub.add_parser("fit", help="fit a model to a data set")
    p.add_argument("model", metavar="MODEL", help=f"one of: {', '.join(models.MODEL_NAMES)}")
    p.add_argument("--data", required=True, help="dataset directory (helijax format)")
    p.add_argument("--out", required=True, help="run directory to write (created)")
    p.add_argument("--rate", type=float, default=50.0, help="model sample rate, Hz (default 50, the paper's)")
    p.add_argument("--horizon", type=float, default=0.5, help="window horizon H, s (default 0.5, the paper's)")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/val/test split by part, and of fitting")
    p.add_argument("--ridge", type=float, default=0.0, help="closed-form models: ridge on unit-RMS columns (0 = none)")
    p.add_argument("--lag-horizon", type=float, default=None,
                   help="closed-form lag models: use only the last S seconds of the window (default: --horizon)")
    for name in models.MODEL_NAMES:
        spec = models.get(name)
        spec.add_arguments(p.add_argument_group(f"{name} options"))
    p.set_defaults(run=run)


def data_hash(directory) -> str:
    """SHA-256 of a dataset directory's ``dataset.json`` and ``parts.npz`` (what fit and evaluate compare)."""
    h = hashlib.sha256()
    for name in ("dataset.json", "parts.npz"):
        path = os.path.join(directory, name)
        if not os.path.isfile(path):
            raise HelijaxError(f"{path}: missing (is '{directory}' a helijax dataset directory?)")
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def prepare_data(directory, rate_hz: float, horizon_s: float, seed: int):
    """Load and prepare a dataset; pipeline errors become one-line :class:`HelijaxError`."""
    from helijax.data import pipeline
    from helijax.data.dataset import load_dataset

    parts = load_dataset(directory)
    try:
        return pipeline.prepare(parts, rate_hz=rate_hz, horizon_s=horizon_s, seed=seed)
    except ValueError as e:
        raise HelijaxError(f"{directory}: {e}") from None


def _config_json(config) -> dict | None:
    if config is None:
        return None
    if dataclasses.is_dataclass(config):
        return dataclasses.asdict(config)
    return {"repr": repr(config)}


def run(args):
    import jax

    spec = models.get(args.model)
    config = spec.config_from_args(args)
    digest = data_hash(args.data)
    prepared = prepare_data(args.data, args.rate, args.horizon, args.seed)
    params = spec.fit(prepared, config, jax.random.PRNGKey(args.seed))
    os.makedirs(args.out, exist_ok=True)
    spec.save(params, args.out)
    meta = {
        "format_version": RUN_FORMAT_VERSION,
        "model": spec.name,
        "data": {"path": os.path.abspath(args.data), "sha256": digest},
        "prepare": {"rate_hz": args.rate, "horizon_s": args.horizon, "seed": args.seed},
        "config": _config_json(config),
        "n_train_examples": prepared.splits["train"].num_examples,
        "dropped_parts": prepared.dropped_parts,
    }
    with open(os.path.join(args.out, MODEL_JSON), "w") as fh:
        json.dump(meta, fh, indent=1)
    print(f"fitted {spec.name} on {meta['n_train_examples']} examples -> {args.out}")
    return 0
