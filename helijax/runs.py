"""A fitted model on disk: one format for every model, ``model.json`` plus one arrays file.

    RUN/model.json     what the model is and how its data was prepared (JSON, below)
    RUN/params.npz     its parameters as named arrays (``ModelSpec.to_arrays``)
    RUN/checkpoints/   trained models only: resumable orbax checkpoints of the run

``model.json`` holds ``format_version``, ``model`` (registry name),
``description`` (what ``from_arrays`` needs: shapes, lags, controls),
``prepare`` (``rate_hz``, ``horizon_s``, ``seed``, ``split``), the model's
``rate_hz``, ``window_len`` (K + 1 samples), ``controls`` (names), ``config``
(its fit configuration), ``data`` (path and SHA-256 of the dataset, when fitted
from a directory) and free-form ``fit`` facts (examples, validation, warnings).
``model.json`` is written last: a directory with it is a complete run.

A run is self-contained and checked on load (:func:`load_run`): every path it
names (``arrays``) must resolve inside the run directory; ``params_sha256``
(SHA-256 of ``params.npz``) and ``run_sha256`` (of the fields that say how to
read the parameters: model, description, prepare, rate, window, controls)
must match, so neither another run's parameters nor an edited horizon, rate
or control list is used silently; every parameter must be finite. Runs
written before the digests existed (no ``params_sha256``) load with the other
checks only.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np

from helijax import features, models, outputs, rollout
from helijax.configs import Envelope
from helijax.data.dataset import read_arrays
from helijax.errors import HelijaxError
from helijax.version import __version__

FORMAT_VERSION = 2
MODEL_JSON = "model.json"
PARAMS_NPZ = "params.npz"


def data_hash(directory) -> str:
    """SHA-256 of a dataset directory's ``dataset.json`` and ``parts.npz`` (what runs record and compare)."""
    h = hashlib.sha256()
    for name in ("dataset.json", "parts.npz"):
        path = os.path.join(directory, name)
        if not os.path.isfile(path):
            raise HelijaxError(f"{path}: missing (is '{directory}' a helijax dataset directory?)")
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def file_hash(path) -> str:
    """SHA-256 of one file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# The fields of model.json that say how the parameters are read and what data they expect.
IDENTITY_FIELDS = ("model", "description", "arrays", "prepare", "rate_hz", "window_len", "controls", "params_sha256")


def identity_hash(meta: dict) -> str:
    """SHA-256 of :data:`IDENTITY_FIELDS` of a run's metadata (canonical JSON)."""
    doc = {k: meta.get(k) for k in IDENTITY_FIELDS}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def inside_run(directory: str, name, path_json: str, field: str) -> str:
    """``directory/name`` if ``name`` is a plain relative path that resolves inside the run, else one line."""
    if not isinstance(name, str) or not name:
        raise HelijaxError(f"{path_json}: '{field}' must name a file of the run, got {name!r}")
    root = os.path.realpath(directory)
    full = os.path.realpath(os.path.join(directory, name))
    if os.path.isabs(name) or os.path.commonpath([root, full]) != root or full == root:
        raise HelijaxError(f"{path_json}: '{field}' = {name!r} points outside the run directory; a run may only "
                           "name its own files (refusing to read another run's)")
    return os.path.join(directory, name)


def _check_finite(npz: str, arrays: dict) -> None:
    for key, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
            bad = int(np.sum(~np.isfinite(a)))
            kind = "NaN" if np.isnan(a).any() else "inf"
            raise HelijaxError(f"{npz}: array '{key}' holds {kind} ({bad} of {a.size} values are not finite); "
                               "the run is damaged or its fit diverged (refit it)")


def config_json(config) -> dict | None:
    if config is None:
        return None
    if isinstance(config, dict):  # already JSON (a config read back from the stage store)
        return json.loads(json.dumps(config))
    if dataclasses.is_dataclass(config):
        return json.loads(json.dumps(dataclasses.asdict(config)))
    return {"repr": repr(config)}


def save_run(directory, name: str, params, prepared, *, config=None, data: dict | None = None,
             fit: dict | None = None) -> str:
    """Write ``params`` of model ``name`` into the existing directory ``directory``; returns model.json's path.

    The arrays file is renamed into place first and ``model.json`` last, so a
    crash leaves no half-written run that reads as complete.
    """
    spec = models.get(name)
    arrays, description = spec.to_arrays(params)
    directory = os.fspath(directory)
    outputs.make_dir(directory)
    with outputs.atomic_file(os.path.join(directory, PARAMS_NPZ)) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # a file object: np.savez would append ".npz" to a name
    params_sha = file_hash(os.path.join(directory, PARAMS_NPZ))
    meta = {
        "format_version": FORMAT_VERSION,
        "helijax_version": __version__,
        "model": name,
        "description": description,
        "arrays": PARAMS_NPZ,
        "prepare": {"rate_hz": float(prepared.rate_hz), "horizon_s": float(prepared.horizon_s),
                    "seed": int(prepared.seed), "split": list(prepared.split_sizes),
                    "split_parts": {k: s.parts.num_parts for k, s in prepared.splits.items()},
                    "rollout_envelope": _envelope_json(prepared)},
        "rate_hz": float(prepared.rate_hz),
        "window_len": int(spec.num_lags(params)) + 1,
        "controls": list(prepared.control_names),
        "config": config_json(config),
        "data": data,
        "fit": fit or {},
        "params_sha256": params_sha,
    }
    meta = outputs.jsonable(meta)
    meta["run_sha256"] = identity_hash(meta)
    path = os.path.join(directory, MODEL_JSON)
    outputs.write_text_atomic(path, json.dumps(outputs.jsonable(meta), indent=1, allow_nan=False))
    return path


def _envelope_json(prepared) -> dict | None:
    """Where this run's free runs count as diverged (from its training split; the default multiple and margin)."""
    try:
        return dataclasses.asdict(rollout.data_envelope(prepared.splits["train"]))
    except (HelijaxError, KeyError):
        return None


def rollout_config_for(meta: dict, prepared, config):
    """``config`` with the envelope the run recorded at its fit, else the one of ``prepared``'s training split."""
    recorded = (meta.get("prepare") or {}).get("rollout_envelope")
    if config.envelope is None and recorded:
        return dataclasses.replace(config, envelope=Envelope(float(recorded["max_speed"]), float(recorded["max_rate"])))
    return rollout.with_envelope(config, prepared.splits["train"])


def read_meta(directory) -> dict:
    """A run's ``model.json``, checked; :class:`HelijaxError` (one line naming the file) otherwise."""
    directory = os.fspath(directory)
    path = os.path.join(directory, MODEL_JSON)
    if not os.path.isdir(directory):
        raise HelijaxError(f"{directory}: no such run directory")
    if not os.path.isfile(path):
        raise HelijaxError(f"{path}: missing (was '{directory}' written by 'helijax fit'?)")
    meta = outputs.read_json_object(path)
    if meta.get("format_version") != FORMAT_VERSION:
        raise HelijaxError(f"{path}: format_version {meta.get('format_version')!r}, expected {FORMAT_VERSION} "
                           "(refit the model with this helijax)")
    if meta.get("model") not in models.MODEL_NAMES:
        raise HelijaxError(f"{path}: unknown model {meta.get('model')!r} (known: {', '.join(models.MODEL_NAMES)})")
    prep = meta.get("prepare")
    if not isinstance(prep, dict):
        raise HelijaxError(f"{path}: missing 'prepare' (rate_hz, horizon_s, seed of the fit)")
    for key, kind in (("rate_hz", (int, float)), ("horizon_s", (int, float)), ("seed", int)):
        if isinstance(prep.get(key), bool) or not isinstance(prep.get(key), kind):
            raise HelijaxError(f"{path}: 'prepare.{key}' missing or not a number (got {prep.get(key)!r})")
    if not isinstance(meta.get("description"), dict):
        raise HelijaxError(f"{path}: missing 'description' of the parameters")
    return meta


def load_run(directory) -> tuple[models.ModelSpec, object, dict]:
    """``(spec, params, meta)`` of a run written by :func:`save_run`; every inconsistency is one line."""
    meta = read_meta(directory)
    directory = os.fspath(directory)
    path = os.path.join(directory, MODEL_JSON)
    npz = inside_run(directory, meta.get("arrays", PARAMS_NPZ), path, "arrays")
    if not os.path.isfile(npz):
        raise HelijaxError(f"{npz}: missing (the run's parameters)")
    spec = models.get(meta["model"])
    arrays = read_arrays(npz)
    _check_finite(npz, arrays)
    try:
        params = spec.from_arrays(arrays, meta["description"])
    except HelijaxError as e:
        raise HelijaxError(f"{npz}: {e}") from None
    except (KeyError, ValueError, TypeError, IndexError) as e:
        raise HelijaxError(f"{npz}: does not fit the description in {path} ({type(e).__name__}: {e})") from None
    prep = meta["prepare"]
    try:
        k_data = features.lags_for(float(prep["horizon_s"]), float(prep["rate_hz"]))
    except ValueError as e:
        raise HelijaxError(f"{path}: {e}") from None
    k_model = int(spec.num_lags(params))
    if k_model > k_data or (meta["model"] not in models.CLOSED_FORM and k_model != k_data):
        raise HelijaxError(f"{path}: horizon {prep['horizon_s']} s at {prep['rate_hz']} Hz is {k_data} lags, but "
                           f"the parameters in {os.path.basename(npz)} read {k_model}")
    if meta.get("window_len") not in (None, k_model + 1):
        raise HelijaxError(f"{path}: window_len {meta['window_len']} disagrees with the parameters ({k_model + 1})")
    if meta.get("rate_hz") not in (None, prep["rate_hz"]):
        raise HelijaxError(f"{path}: rate_hz {meta['rate_hz']} disagrees with prepare.rate_hz {prep['rate_hz']}")
    controls = meta.get("controls")
    if controls is not None and (not isinstance(controls, list) or len(controls) != spec.num_controls(params)):
        raise HelijaxError(f"{path}: controls {controls!r} disagree with the parameters "
                           f"({spec.num_controls(params)} control channels)")
    # last, so that a shape, lag or finiteness problem is named as such
    recorded = meta.get("params_sha256")
    if recorded is not None:
        if file_hash(npz) != recorded:
            raise HelijaxError(f"{npz}: does not match the params_sha256 recorded in {path} (the parameters were "
                               "replaced or damaged after the fit; refit the run)")
        if meta.get("run_sha256") != identity_hash(meta):
            raise HelijaxError(f"{path}: edited after the fit: one of {', '.join(IDENTITY_FIELDS)} no longer matches "
                               "its run_sha256 (an edited horizon, rate or control list would read the parameters "
                               "on other windows; refit the run)")
    return spec, params, meta
