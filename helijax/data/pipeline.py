"""From :class:`~helijax.data.dataset.Parts` to model-ready arrays: resample, split, index.

The protocol of Section V: data at 50 Hz, H = 0.5 s, 10 s parts split at
random *by part* into train / validation / test (318 / 152 / 159 of 629),
maneuver labels kept for reporting only.

Axis legend: P parts, T samples, E examples, F features per sample.
"""

from __future__ import annotations

import dataclasses
import hashlib

import jax.numpy as jnp
import numpy as np
from scipy import signal

from helijax import features
from helijax.configs import PROTOCOL
from helijax.data.dataset import ARRAY_FIELDS, Parts
from helijax.errors import HelijaxError

SPLIT_NAMES = ("train", "val", "test")


def continuous_sign(q_PxTx4):
    """Flip quaternion signs so consecutive samples lie in the same hemisphere (q ≡ −q)."""
    dots = np.sum(q_PxTx4[:, 1:] * q_PxTx4[:, :-1], axis=-1)
    flips = np.concatenate([np.zeros_like(dots[:, :1]), np.cumsum(dots < 0, axis=1)], axis=1)
    return np.where((flips % 2 == 1)[..., None], -q_PxTx4, q_PxTx4)


def anti_alias_taps(factor: int) -> np.ndarray:
    """Linear-phase low-pass FIR for decimation by ``factor`` (cut-off at 80 % of the new Nyquist)."""
    numtaps = 8 * factor + 1
    return signal.firwin(numtaps, 0.8 / factor)


def anti_alias_delay_s(rate_in_hz: float, rate_out_hz: float) -> float:
    """Group delay [s] of :func:`resample` from ``rate_in_hz`` to ``rate_out_hz`` (0 when no filtering)."""
    if np.isclose(rate_in_hz, rate_out_hz):
        return 0.0
    taps = anti_alias_taps(int(round(rate_in_hz / rate_out_hz)))
    return 0.5 * (len(taps) - 1) / rate_in_hz


def resample(parts: Parts, rate_hz: float) -> Parts:
    """Anti-alias filter and decimate every channel to ``rate_hz`` (an integer divisor).

    The filter is *causal* (output at t uses inputs at or before t) and applied
    identically to states, controls and f̃, so the relations between channels
    are those of a zero-phase filter shifted by a constant delay — no feature
    ever sees the future. Timestamps are shifted back by that delay, and the
    filter's warm-up samples are dropped.
    """
    if np.isclose(rate_hz, parts.rate_hz):
        return parts
    factor = parts.rate_hz / rate_hz
    if factor < 1 or abs(factor - round(factor)) > 1e-6:
        raise ValueError(f"can only decimate by an integer factor: {parts.rate_hz} Hz -> {rate_hz} Hz")
    factor = int(round(factor))
    taps = anti_alias_taps(factor)
    warm = len(taps) - 1
    delay_s = anti_alias_delay_s(parts.rate_hz, rate_hz)  # = warm / 2 samples: linear phase

    def filt(a):
        y = signal.lfilter(taps, 1.0, np.asarray(a, np.float64), axis=1)
        return y[:, warm::factor]

    out = {k: filt(getattr(parts, k)).astype(np.float32) for k in ARRAY_FIELDS if k not in ("t", "q")}
    q = filt(continuous_sign(np.asarray(parts.q, np.float64)))
    out["q"] = (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)
    out["t"] = parts.t[:, warm::factor] - delay_s
    f_true = None if parts.f_true is None else filt(parts.f_true).astype(np.float32)
    length = np.maximum((parts.length - warm + factor - 1) // factor, 0).astype(np.int32)
    hidden = None if parts.hidden is None else {k: filt(a).astype(np.float32) for k, a in parts.hidden.items()}
    meta = dict(parts.meta, resampled_from_hz=parts.rate_hz, anti_alias_delay_s=delay_s)
    return dataclasses.replace(parts, rate_hz=rate_hz, f_true=f_true, length=length, hidden=hidden, meta=meta, **out)


def split_parts(num_parts: int, seed: int, sizes=PROTOCOL.split) -> dict[str, np.ndarray]:
    """Random split of part indices in the proportions ``sizes`` (train, val, test), seeded.

    With the paper's 629 parts this gives exactly 318 / 152 / 159.
    """
    total = sum(sizes)
    n_train = int(round(num_parts * sizes[0] / total))
    n_val = int(round(num_parts * sizes[1] / total))
    perm = np.random.default_rng(seed).permutation(num_parts)
    cuts = [perm[:n_train], perm[n_train : n_train + n_val], perm[n_train + n_val :]]
    return {name: np.sort(c) for name, c in zip(SPLIT_NAMES, cuts, strict=True)}


@dataclasses.dataclass(frozen=True)
class Split:
    """One split ready for models: per-sample features and the example index.

    ``xy`` is ``[P, T, F]`` (x_t then y_t, F = 7 + 2 C), ``f`` the targets ``[P, T, 6]``;
    ``index`` ``[E, 2]`` lists every (part, t) whose window fits the part.
    """

    xy: jnp.ndarray
    f: jnp.ndarray
    index: np.ndarray
    num_lags: int
    parts: Parts

    @property
    def num_examples(self) -> int:
        return int(self.index.shape[0])

    def example_maneuver(self) -> np.ndarray:
        """Maneuver id of each example ``[E]`` (for reporting only)."""
        return self.parts.maneuver[self.index[:, 0]]


def make_split(parts: Parts, num_lags: int) -> Split:
    """Features and example index of ``parts`` (already at the model rate)."""
    xy = features.sample_features(jnp.asarray(parts.v), jnp.asarray(parts.w), jnp.asarray(parts.u), parts.dt)
    return Split(
        xy=xy,
        f=jnp.asarray(parts.f_obs),
        index=features.example_index(parts.length, num_lags),
        num_lags=num_lags,
        parts=parts,
    )


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A dataset at the model rate, split by part; what every model's fit/evaluate takes."""

    splits: dict[str, Split]
    rate_hz: float
    horizon_s: float
    num_lags: int
    maneuver_names: tuple[str, ...]
    dropped_parts: int  # parts too short for the horizon, counted (not silently lost)
    seed: int = 0  # seed of the split by part
    split_sizes: tuple[int, int, int] = PROTOCOL.split  # the train / val / test proportions it was split with
    control_names: tuple[str, ...] = ()  # names of the control channels (columns of u)
    # closed-form work on these splits (normal equations, fits, relu-net's free-run base), filled through
    # :func:`memoised` so that each is done once however many models build on it; never copied by
    # dataclasses.replace (init=False), so a changed data set starts empty
    fits: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)


def memoised(prepared, key, compute, splits=("train", "val")):
    """``compute()`` once per data set: kept in ``prepared.fits[key]`` while ``splits`` are the same objects.

    ``prepared`` without a memo (any object lacking ``fits``) computes every time.
    """
    memo = getattr(prepared, "fits", None)
    held = tuple(prepared.splits.get(s) for s in splits)
    hit = None if memo is None else memo.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], held, strict=True)):
        return hit[1]
    value = compute()
    if memo is not None:
        memo[key] = (held, value)
    return value


def without_fits(prepared: Prepared) -> Prepared:
    """``prepared`` with an empty memo of closed-form fits: a fit timed on it pays for its own base, as a fit
    run alone would (benchmarks and the generality table's fit times)."""
    return dataclasses.replace(prepared)


def prepare(parts: Parts, rate_hz: float = PROTOCOL.rate_hz, horizon_s: float = PROTOCOL.horizon_s, seed: int = 0,
            sizes=PROTOCOL.split) -> Prepared:
    """Resample to ``rate_hz``, split by part with ``seed``, and index windows of ``horizon_s``."""
    parts = resample(parts, rate_hz)
    num_lags = features.lags_for(horizon_s, rate_hz)
    keep = np.flatnonzero(parts.length > num_lags)
    dropped = parts.num_parts - keep.size
    if parts.num_parts and not keep.size:
        longest = int(parts.length.max())
        raise HelijaxError(f"every part is shorter than the window: H = {horizon_s:g} s needs parts of more than "
                           f"{num_lags} samples at {rate_hz:g} Hz, and the longest of the {parts.num_parts} parts "
                           f"has {longest} ({longest / rate_hz:g} s); import longer parts or choose a shorter H")
    parts = parts.select(keep)
    idx = split_parts(parts.num_parts, seed, sizes)
    return Prepared(
        splits={name: make_split(parts.select(i), num_lags) for name, i in idx.items()},
        rate_hz=rate_hz,
        horizon_s=horizon_s,
        num_lags=num_lags,
        maneuver_names=parts.maneuver_names,
        dropped_parts=int(dropped),
        seed=int(seed),
        split_sizes=tuple(int(n) for n in sizes),
        control_names=tuple(parts.control_names),
    )


def fingerprint(prepared: Prepared) -> str:
    """SHA-256 of what training sees: protocol, controls, and the train/val examples and arrays."""
    h = hashlib.sha256(repr((prepared.rate_hz, prepared.horizon_s, prepared.num_lags, prepared.seed,
                             tuple(prepared.control_names))).encode())
    for name in ("train", "val"):
        split = prepared.splits.get(name)
        if split is None:
            continue
        for a in (split.index, split.xy, split.f):
            h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.hexdigest()


def window_moments(split: Split, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
    """Mean and 1/std (float32, ``[D]``) of every flat-window column over ``split``'s examples.

    The standardisation every network sees. A constant column (std below 1e-6 of
    its scale, e.g. the 1 of x_t) gets 1/std = 1: it is then exactly 0 after
    centring, so it carries nothing and divides by nothing.
    """
    mean, std = window_mean_std(split, chunk)
    inv_std = np.where(std > 1e-6 * (1.0 + np.abs(mean)), 1.0 / np.maximum(std, 1e-30), 1.0)
    return mean.astype(np.float32), inv_std.astype(np.float32)


def window_mean_std(split: Split, chunk: int = 16384) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (float64, ``[D]``) of every flat-window column over ``split``'s examples.

    Accumulated over chunks of examples so no split's windows are ever all in memory.
    """
    total, total_sq = 0.0, 0.0
    for s in range(0, split.num_examples, chunk):
        p = np.asarray(features.flat_window(split.xy, split.index[s : s + chunk], split.num_lags), np.float64)
        total, total_sq = total + p.sum(0), total_sq + (p**2).sum(0)
    mean = total / split.num_examples
    return mean, np.sqrt(np.maximum(total_sq / split.num_examples - mean**2, 0.0))
