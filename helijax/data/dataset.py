"""The one in-memory (and on-disk) representation of trajectory data.

Every source — the embedded simulator, the Stanford importer, a user's own
logs — produces :class:`Parts`; every model consumes it (through
:mod:`helijax.features` and :mod:`helijax.data.pipeline`).

Axis legend: P parts, T samples per part (padded to the longest part;
``length[p]`` samples of part p are real), F = 6 acceleration components.

On disk a dataset is a directory (specified in ``data_specs/dataset.md``)::

    DIR/dataset.json   metadata: format version, rate, maneuver names, units, provenance
    DIR/parts.npz      the arrays below, float32 unless stated
    DIR/hidden.npz     optional simulator hidden states, for analysis only
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from typing import Mapping

import numpy as np

from helijax.errors import HelijaxError

FORMAT_VERSION = 1

# name -> trailing size; the order is the order in parts.npz and in the spec.
ARRAY_FIELDS = {
    "t": 0,  # [P, T] time since the start of the source flight, s
    "r": 3,  # [P, T, 3] position, world NED, m
    "q": 4,  # [P, T, 4] attitude quaternion, scalar-first, body -> world
    "v": 3,  # [P, T, 3] velocity, body frame, m/s
    "w": 3,  # [P, T, 3] angular rate, body frame, rad/s
    "u": 4,  # [P, T, 4] controls: aileron, elevator, rudder (yaw), collective; normalised
    "f_obs": 6,  # [P, T, 6] observed f̃ (Eq. 1 inverse), body frame, m/s² and rad/s²
}
OPTIONAL_FIELDS = {"f_true": 6}  # [P, T, 6] the simulator's true f, when known


class DatasetError(HelijaxError, ValueError):
    """A dataset directory or array set that does not satisfy the format."""


@dataclasses.dataclass(frozen=True)
class Parts:
    """Trajectory parts sampled on one clock of ``rate_hz``.

    Arrays are NumPy; models convert what they need. ``maneuver[p]`` indexes
    ``maneuver_names``; labels are for reporting only and never enter training.
    """

    rate_hz: float
    t: np.ndarray
    r: np.ndarray
    q: np.ndarray
    v: np.ndarray
    w: np.ndarray
    u: np.ndarray
    f_obs: np.ndarray
    length: np.ndarray  # [P] int32, valid samples per part
    maneuver: np.ndarray  # [P] int32
    maneuver_names: tuple[str, ...]
    source: tuple[str, ...]  # [P] provenance of each part (flight and start time)
    f_true: np.ndarray | None = None
    hidden: Mapping[str, np.ndarray] | None = None  # name -> [P, T, k]; analysis only
    meta: Mapping[str, object] = dataclasses.field(default_factory=dict)

    @property
    def num_parts(self) -> int:
        return int(self.length.shape[0])

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def select(self, idx) -> "Parts":
        """The parts ``idx`` (an index array), in that order."""
        idx = np.asarray(idx, dtype=np.int64)
        take = lambda a: None if a is None else a[idx]  # noqa: E731
        return dataclasses.replace(
            self,
            **{k: take(getattr(self, k)) for k in list(ARRAY_FIELDS) + ["f_true", "length", "maneuver"]},
            source=tuple(self.source[i] for i in idx),
            hidden=None if self.hidden is None else {k: a[idx] for k, a in self.hidden.items()},
        )

    def valid_mask(self) -> np.ndarray:
        """``[P, T]`` True where a sample is real (not padding)."""
        return np.arange(self.t.shape[1])[None, :] < self.length[:, None]


def validate(parts: Parts) -> None:
    """Raise :class:`DatasetError` naming the first field that breaks the format."""
    P = parts.length.shape[0]
    T = parts.t.shape[1] if parts.t.ndim == 2 else -1
    for name, k in list(ARRAY_FIELDS.items()) + list(OPTIONAL_FIELDS.items()):
        a = getattr(parts, name)
        if a is None and name in OPTIONAL_FIELDS:
            continue
        want = (P, T) if k == 0 else (P, T, k)
        if a.shape != want:
            raise DatasetError(f"field '{name}' has shape {a.shape}, expected {want}")
        valid = parts.valid_mask()
        if not np.all(np.isfinite(a[valid])):
            p = int(np.argwhere(~np.isfinite(a[valid]))[0][0]) if a.ndim else 0
            raise DatasetError(f"field '{name}' has NaN/inf values (first in valid sample {p})")
    if np.any(parts.length < 1) or np.any(parts.length > T):
        raise DatasetError(f"'length' must lie in [1, {T}]")
    if parts.maneuver.shape != (P,) or np.any(parts.maneuver < 0) or np.any(
        parts.maneuver >= len(parts.maneuver_names)
    ):
        raise DatasetError("'maneuver' must index 'maneuver_names' for every part")
    if len(parts.source) != P:
        raise DatasetError(f"'source' has {len(parts.source)} entries for {P} parts")
    if not parts.rate_hz > 0:
        raise DatasetError(f"rate_hz must be positive, got {parts.rate_hz}")
    norms = np.linalg.norm(parts.q[parts.valid_mask()], axis=-1)
    if norms.size and np.max(np.abs(norms - 1.0)) > 1e-3:
        raise DatasetError(f"quaternions are not unit (max | |q| - 1 | = {np.max(np.abs(norms - 1)):.3g})")


def save_dataset(parts: Parts, directory: str | os.PathLike) -> None:
    """Write ``parts`` to ``directory`` atomically (a temp dir renamed into place)."""
    validate(parts)
    directory = os.fspath(directory)
    parent = os.path.dirname(os.path.abspath(directory)) or "."
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-dataset-", dir=parent)
    try:
        arrays = {k: np.asarray(getattr(parts, k), np.float32) for k in ARRAY_FIELDS}
        arrays["t"] = np.asarray(parts.t, np.float64)
        if parts.f_true is not None:
            arrays["f_true"] = np.asarray(parts.f_true, np.float32)
        arrays["length"] = np.asarray(parts.length, np.int32)
        arrays["maneuver"] = np.asarray(parts.maneuver, np.int32)
        np.savez(os.path.join(tmp, "parts.npz"), **arrays)
        if parts.hidden:
            np.savez(os.path.join(tmp, "hidden.npz"), **{k: np.asarray(v, np.float32) for k, v in parts.hidden.items()})
        meta = {
            "format_version": FORMAT_VERSION,
            "rate_hz": float(parts.rate_hz),
            "maneuver_names": list(parts.maneuver_names),
            "source": list(parts.source),
            "meta": dict(parts.meta),
        }
        with open(os.path.join(tmp, "dataset.json"), "w") as fh:
            json.dump(meta, fh, indent=1, sort_keys=True)
        # Move any old dataset aside before renaming the new one in, so a crash
        # at any point leaves either the old or the new directory, never neither.
        old = None
        if os.path.exists(directory):
            old = tempfile.mkdtemp(prefix=".old-dataset-", dir=parent)
            os.replace(directory, os.path.join(old, "d"))
        os.replace(tmp, directory)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def load_dataset(directory: str | os.PathLike, with_hidden: bool = False) -> Parts:
    """Read a dataset directory written by :func:`save_dataset` (or by hand, per the spec)."""
    directory = os.fspath(directory)
    meta_path = os.path.join(directory, "dataset.json")
    npz_path = os.path.join(directory, "parts.npz")
    for path in (meta_path, npz_path):
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: missing (is '{directory}' a helijax dataset directory?)")
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{meta_path}:{e.lineno}: invalid JSON ({e.msg})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{meta_path}: format_version {meta.get('format_version')!r}, expected {FORMAT_VERSION}")
    with np.load(npz_path) as z:
        missing = [k for k in list(ARRAY_FIELDS) + ["length", "maneuver"] if k not in z]
        if missing:
            raise DatasetError(f"{npz_path}: missing arrays {missing}")
        arrays = {k: z[k] for k in z.files}
    hidden = None
    hidden_path = os.path.join(directory, "hidden.npz")
    if with_hidden and os.path.isfile(hidden_path):
        with np.load(hidden_path) as z:
            hidden = {k: z[k] for k in z.files}
    parts = Parts(
        rate_hz=float(meta["rate_hz"]),
        **{k: arrays[k] for k in ARRAY_FIELDS},
        length=arrays["length"].astype(np.int32),
        maneuver=arrays["maneuver"].astype(np.int32),
        maneuver_names=tuple(meta["maneuver_names"]),
        source=tuple(meta["source"]),
        f_true=arrays.get("f_true"),
        hidden=hidden,
        meta=meta.get("meta", {}),
    )
    try:
        validate(parts)
    except DatasetError as e:
        raise DatasetError(f"{directory}: {e}") from None
    return parts
