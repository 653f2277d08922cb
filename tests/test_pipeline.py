"""Tests of the pipeline (Section V-A): resampling, splits by part, prepared windows."""

import dataclasses

import numpy as np
import pytest

from helijax import features
from helijax.data import pipeline
from helijax.data.dataset import ARRAY_FIELDS, Parts, field_size


def _parts(P=4, T=400, rate=100.0, lengths=None, signal_fn=None):
    """Synthetic parts whose every channel (except q) carries ``signal_fn(t)``."""
    t = np.broadcast_to(np.arange(T) / rate, (P, T)).copy()
    sig = signal_fn(t) if signal_fn else np.zeros((P, T))
    arrays = {k: np.repeat(sig[..., None], field_size(k, 4), axis=-1) for k in ARRAY_FIELDS if k not in ("t", "q")}
    q = np.zeros((P, T, 4))
    q[..., 0] = 1.0
    return Parts(rate_hz=rate, t=t, q=q, **arrays,
                 length=np.asarray(lengths if lengths is not None else [T] * P, np.int32),
                 maneuver=np.arange(P, dtype=np.int32) % 2, maneuver_names=("a", "b"),
                 source=tuple(f"s/{p}" for p in range(P)))


def test_paper_split_sizes():
    idx = pipeline.split_parts(629, seed=0)
    assert [idx[k].size for k in pipeline.SPLIT_NAMES] == [318, 152, 159]
    union = np.concatenate(list(idx.values()))
    assert np.array_equal(np.sort(union), np.arange(629))  # disjoint and complete


def test_split_is_deterministic_and_seeded():
    a, b, c = (pipeline.split_parts(629, seed=s) for s in (3, 3, 4))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["test"], c["test"])


def test_split_proportions_for_other_sizes():
    idx = pipeline.split_parts(100, seed=0)
    assert [idx[k].size for k in pipeline.SPLIT_NAMES] == [51, 24, 25]


def test_resample_delay_is_compensated():
    """A ramp x = t through the linear-phase filter, with t shifted by the delay, still reads x = t."""
    parts = _parts(signal_fn=lambda t: 2.0 * t + 1.0)
    out = pipeline.resample(parts, 50.0)
    assert out.meta["anti_alias_delay_s"] == pytest.approx(0.08)
    np.testing.assert_allclose(out.v[..., 0], 2.0 * out.t + 1.0, atol=1e-5)
    assert out.rate_hz == 50.0
    np.testing.assert_allclose(np.diff(out.t, axis=1), 0.02)


def test_resample_treats_channels_identically_and_filters():
    slow = lambda t: np.sin(2 * np.pi * 2.0 * t)  # 2 Hz: passes
    fast = lambda t: np.sin(2 * np.pi * 40.0 * t)  # 40 Hz: above the new 25 Hz Nyquist, would alias
    out = pipeline.resample(_parts(signal_fn=slow), 50.0)
    for name in ("r", "w", "u", "f_obs"):
        np.testing.assert_array_equal(getattr(out, name)[..., 0], out.v[..., 0])
    np.testing.assert_allclose(out.v[..., 0], slow(out.t), atol=0.02)
    out_fast = pipeline.resample(_parts(signal_fn=fast), 50.0)
    assert np.max(np.abs(out_fast.v)) < 0.01


def test_resample_is_causal():
    base = _parts(P=1, signal_fn=lambda t: np.sin(3 * t))
    changed = dataclasses.replace(base, v=base.v.copy())
    changed.v[0, 300:] += 5.0  # change the future after raw sample 300 (t = 3.0 s)
    a, b = pipeline.resample(base, 50.0), pipeline.resample(changed, 50.0)
    raw_time = a.t[0] + a.meta["anti_alias_delay_s"]  # the raw sample each output was computed at
    before = raw_time < 3.0 - 1e-9
    np.testing.assert_array_equal(a.v[0, before], b.v[0, before])
    assert not np.allclose(a.v[0, ~before], b.v[0, ~before])


def test_resample_lengths_of_padded_parts():
    out = pipeline.resample(_parts(lengths=[400, 100, 16, 17]), 50.0)
    # 16 warm-up samples are dropped, then every second one is kept
    np.testing.assert_array_equal(out.length, [192, 42, 0, 1])


def test_prepare_windows_never_cross_parts():
    lengths = [400, 300, 60, 50]  # the last two have 22 and 17 samples at 50 Hz: too short for K = 25
    prep = pipeline.prepare(_parts(lengths=lengths), rate_hz=50.0, horizon_s=0.5, seed=0, sizes=(1, 1, 0))
    assert prep.num_lags == 25 and prep.dropped_parts == 2
    kept = sum(s.parts.num_parts for s in prep.splits.values())
    assert kept == 2
    for split in prep.splits.values():
        p, t = split.index[:, 0], split.index[:, 1]
        assert np.all(t >= prep.num_lags) and np.all(t < split.parts.length[p])
        # the window of every example lies in one part: its time stamps are consecutive
        times = features.window(split.parts.t[..., None], split.index, prep.num_lags)[..., 0]
        np.testing.assert_allclose(np.diff(np.asarray(times), axis=1), 0.02, atol=1e-6)
        assert split.xy.shape[-1] == features.row_size(4)


def test_prepare_on_toy_parts_uses_paper_protocol(toy_parts):
    prep = pipeline.prepare(toy_parts, seed=0)
    sizes = [prep.splits[k].parts.num_parts for k in pipeline.SPLIT_NAMES]
    assert sizes == [6, 3, 3] and prep.rate_hz == 50.0 and prep.dropped_parts == 0
    per_part = (400 - 16) // 2 - prep.num_lags  # examples per 4 s part at 50 Hz with H = 0.5 s
    assert prep.splits["train"].num_examples == 6 * per_part
    labels = prep.splits["test"].example_maneuver()
    assert labels.shape == (3 * per_part,) and labels.max() < len(prep.maneuver_names)


def test_parts_all_shorter_than_the_window_name_h_and_the_longest():
    from helijax.errors import HelijaxError

    parts = _parts(P=3, T=40, rate=50.0, lengths=[10, 20, 12])
    with pytest.raises(HelijaxError) as e:
        pipeline.prepare(parts, rate_hz=50.0, horizon_s=0.5)
    assert str(e.value) == ("every part is shorter than the window: H = 0.5 s needs parts of more than 25 samples "
                            "at 50 Hz, and the longest of the 3 parts has 20 (0.4 s); import longer parts or choose "
                            "a shorter H")
