"""Tests of the shared trajectory pipeline on in-memory arrays (no files): time handling, frames, controls, report."""

import dataclasses

import numpy as np
import pytest

from helijax import dynamics
from helijax.data import load_dataset, save_dataset, trajectory
from helijax.data.trajectory import TrajectoryConfig, TrajectoryError

# Toy parts log body-frame v (as Parts do); they start from rest but move within 0.1 s, so the
# default start rule (auto) drops nothing.
ARRAYS = TrajectoryConfig(velocity_frame="body")


def _toy(toy_parts, k=0):
    """Part ``k`` of the toy set as a log: t, r, q, v (body), ω (body), u on the state clock."""
    return (toy_parts.t[k] + 50.0, toy_parts.r[k], toy_parts.q[k], toy_parts.v[k], toy_parts.w[k], toy_parts.u[k])


def _index(parts, p, t0=50.0, rate=100.0):
    return np.round(parts.t[p] * rate).astype(int)


# --------------------------------------------------------------------------- time handling


def test_segments_split_at_gaps_and_invalid_rows():
    t = np.arange(10) * 0.01
    t[6:] += 0.05  # a 60 ms step between rows 5 and 6
    valid = np.ones(10, bool)
    valid[2] = False
    assert trajectory.segments(t, valid, 0.015) == [(0, 2), (3, 6), (6, 10)]


def test_hold_controls_never_uses_a_later_sample():
    t_c = np.array([0.0, 0.1, 0.2])
    u = np.arange(12.0).reshape(3, 4)
    held, age = trajectory.hold_controls(np.array([-0.05, 0.0, 0.15, 0.3]), t_c, u)
    np.testing.assert_array_equal(held[1:, 0], [0.0, 4.0, 8.0])
    np.testing.assert_allclose(age, [np.inf, 0.0, 0.05, 0.1])


def test_ground_start_rule():
    cfg = TrajectoryConfig()
    t = np.arange(0, 20, 0.01)
    z = np.where(t > 14.0, -(t - 14.0), 0.0)  # climbs (NED z decreases) from 14 s
    v = np.zeros((t.size, 3))
    i = trajectory.ground_start(t, z, v, cfg)
    assert t[i] == pytest.approx(14.31, abs=0.011)  # 0.3 m above ground
    v[1200, 0] = 1.0  # moving at 12 s: off the ground by speed
    assert t[trajectory.ground_start(t, z, v, cfg)] == pytest.approx(12.0)
    v[500, 0] = 1.0  # movement inside the 10 s idle window does not count
    assert t[trajectory.ground_start(t, z, v, cfg)] == pytest.approx(12.0)


def _still_then_moving(still_s=3.0, n=600, noise=0.03):
    """A vehicle at rest (noise below the thresholds) for ``still_s``, then accelerating at 1 m/s² along x."""
    rng = np.random.default_rng(1)
    t = np.arange(n) * 0.01
    moving = np.maximum(t - still_s, 0.0)
    r = np.stack([0.5 * moving**2, 0 * t, 0 * t], axis=1) + rng.normal(0, 0.3 * noise, (n, 3))
    v = np.stack([moving, 0 * t, 0 * t], axis=1) + rng.normal(0, noise / 2, (n, 3))
    w = rng.normal(0, noise / 2, (n, 3))
    return t, r, v, w


def test_auto_start_drops_a_stretch_at_rest_only():
    cfg = TrajectoryConfig()
    t, r, v, w = _still_then_moving()
    valid = np.ones(len(t), bool)
    k = trajectory.rest_end(t, r, v, w, valid, cfg)
    assert 3.0 <= t[k] <= 3.0 + 0.1 / 1.0 + 0.011  # speed passes 0.1 m/s (plus noise) 0.1 s after the start
    # shorter than rest_min_s (1 s): a moment of stillness proves nothing, nothing dropped
    t2, r2, v2, w2 = _still_then_moving(still_s=0.5)
    assert trajectory.rest_end(t2, r2, v2, w2, valid, cfg) == 0
    # leading invalid rows do not end the stretch; they are dropped with it
    valid[:50] = False
    assert trajectory.rest_end(t, r, v, w, valid, cfg) == k
    # creeping at 0.05 m/s (slow, but not at rest): the stretch ends when r leaves its 0.1 m ball, at 2 s
    r3 = np.stack([0.05 * t, 0 * t, 0 * t], axis=1)
    v3 = np.tile([0.05, 0, 0], (len(t), 1))
    assert t[trajectory.rest_end(t, r3, v3, 0 * v3, np.ones(len(t), bool), cfg)] == pytest.approx(2.01)
    # rotating in place at 0.2 rad/s is not at rest
    w4 = np.tile([0, 0, 0.2], (len(t), 1))
    assert trajectory.rest_end(t, 0 * r3, 0 * v3, w4, np.ones(len(t), bool), cfg) == 0


def test_start_rules_and_their_notes():
    t, r, v, w = _still_then_moving()
    valid = np.ones(len(t), bool)
    k, note = trajectory.start_index(t, r, v, w, valid, TrajectoryConfig())
    assert k > 300 and note.startswith("auto: at rest for the first 3.")
    airborne = TrajectoryConfig(start="airborne")
    assert trajectory.start_index(t, r, v, w, valid, airborne) == (0, "airborne: nothing dropped")
    k, note = trajectory.start_index(t, r, v, w, valid, TrajectoryConfig(start="ground", idle_skip_s=1.0))
    assert t[k] == pytest.approx(3.3, abs=0.02) and note.startswith("ground: 3.")  # speed passes 0.3 m/s


def test_part_slices_keep_a_remainder_of_at_least_min_samples():
    assert trajectory.part_slices(1230, 500, 150) == [(0, 500), (500, 1000), (1000, 1230)]
    assert trajectory.part_slices(1100, 500, 150) == [(0, 500), (500, 1000)]
    assert trajectory.part_slices(1150, 500, 150) == [(0, 500), (500, 1000), (1000, 1150)]
    assert trajectory.part_slices(100, 500, 50) == [(0, 100)]
    assert trajectory.part_slices(0, 500, 1) == []


# --------------------------------------------------------------------------- the pipeline on arrays


def test_from_trajectory_gives_the_in_memory_f(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    parts, rep = trajectory.from_trajectory(t, r, q, v, w, u, rate_hz=100.0, part_s=1.0, config=ARRAYS,
                                            source="toy7", maneuver="toy")
    assert parts.num_parts == 4 and parts.control_names == ("aileron", "elevator", "rudder", "collective")
    assert parts.source[0].startswith("toy7/") and parts.maneuver_names == ("toy",)
    for p in range(parts.num_parts):
        idx = _index(parts, p)
        # the same Eq. 1 inverse on the same states: only float32 rounding differs (ends are one-sided there)
        np.testing.assert_allclose(parts.f_obs[p, 1:-1], toy_parts.f_obs[0, idx[1:-1]], atol=2e-3)
        np.testing.assert_allclose(parts.v[p], v[idx], atol=1e-6)
        np.testing.assert_array_equal(parts.u[p], u[idx])
    # every state row is either kept or charged to one reason
    assert rep.kept_s + sum(rep.dropped_s.values()) == pytest.approx(rep.rows / 100.0)
    assert rep.dropped_s["start"] == 0 and rep.kept_s == pytest.approx(4.0) and rep.start_note.startswith("auto: not")


def test_any_number_of_named_controls_on_their_own_clock(toy_parts, tmp_path):
    t, r, q, v, w, _ = _toy(toy_parts)
    rng = np.random.default_rng(0)
    t_c = t[0] - 0.01 + np.cumsum(rng.uniform(0.03, 0.05, 120))  # ~25 Hz, jittered, from before the states
    t_c = t_c[t_c < t[-1] + 0.01]
    u_c = np.stack([np.sin(t_c), np.cos(t_c)], axis=1)
    names = ("throttle", "steer")
    parts, rep = trajectory.from_trajectory(t, r, q, v, w, u_c, control_times=t_c, control_names=names,
                                            rate_hz=100.0, part_s=1.0, config=ARRAYS)
    assert parts.control_names == names and parts.u.shape == (3, 100, 2) and rep.control_names == list(names)
    assert 0 < rep.dropped_s["uncovered"] <= 0.05  # states before the first control are never modelled
    for p in range(parts.num_parts):
        t_abs = parts.t[p] + t[0]
        last = np.searchsorted(t_c, t_abs + 1e-6, side="right") - 1  # last control at or before each state
        assert np.all(t_c[last] <= t_abs + 1e-6)
        np.testing.assert_allclose(parts.u[p], u_c[last], atol=1e-6)
    save_dataset(parts, tmp_path / "ds")
    assert load_dataset(tmp_path / "ds").control_names == names


def test_stale_controls_split_and_are_reported(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    keep = (t < t[150]) | (t >= t[190])  # the control log loses 0.4 s
    parts, rep = trajectory.from_trajectory(t, r, q, v, w, u[keep], control_times=t[keep], rate_hz=100.0,
                                            part_s=0.5, config=ARRAYS)
    assert rep.segments == 2
    # states 150–189 hold the control of row 149; rows 160–189 are older than 0.1 s (row 159, at
    # 0.1 s, goes either way with the rounding of the clock)
    assert rep.dropped_s["stale_controls"] == pytest.approx(0.30, abs=0.011)
    for p in range(parts.num_parts):
        assert not np.any((parts.t[p] > 1.595) & (parts.t[p] < 1.895))


def test_world_rates_are_converted_and_auto_finds_them(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    w_world = trajectory.rotate_rows(q, w)
    v_world = trajectory.rotate_rows(q, v)
    for cfg in (dataclasses.replace(ARRAYS, velocity_frame="world", rate_frame="world"),
                dataclasses.replace(ARRAYS, velocity_frame="auto", rate_frame="auto")):
        parts, rep = trajectory.from_trajectory(t, r, q, v_world, w_world, u, rate_hz=100.0, part_s=1.0, config=cfg)
        assert (rep.velocity_frame, rep.rate_frame) == ("world", "world") and not rep.warnings
        idx = _index(parts, 0)
        np.testing.assert_allclose(parts.w[0], w[idx], atol=1e-5)
        np.testing.assert_allclose(parts.v[0], v[idx], atol=1e-5)


def test_the_wrong_frame_is_refused_with_the_callers_setting_name(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    cfg = dataclasses.replace(ARRAYS, velocity_frame="world")  # the log's v is body-frame
    names = {"velocity_frame": "--vf", "accept_inconsistent": "--ok"}
    with pytest.raises(trajectory.InconsistentLogError) as e:
        trajectory.from_trajectory(t, r, q, v, w, u, rate_hz=100.0, part_s=1.0, config=cfg, names=names)
    msg = str(e.value)
    assert "[velocity] looks like body-frame v labelled world" in msg and "rerun with --vf body" in msg
    assert msg.endswith("pass --ok") and "\n" not in msg
    # accepted on request: imported as configured, the problem recorded in the report
    _, rep = trajectory.from_trajectory(t, r, q, v, w, u, rate_hz=100.0, part_s=1.0, names=names,
                                        config=dataclasses.replace(cfg, accept_inconsistent=True))
    assert rep.velocity_frame == "world" and len(rep.inconsistent) == 1 and "body-frame v" in rep.inconsistent[0]


def test_invalid_rows_split_and_may_hold_anything(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    r = r.copy()
    r[200:210] = np.nan  # e.g. out of view: the log marks these rows invalid
    valid = np.ones(len(t), bool)
    valid[200:210] = False
    parts, rep = trajectory.from_trajectory(t, r, q, v, w, u, valid=valid, rate_hz=100.0, part_s=0.5, config=ARRAYS)
    assert rep.segments == 2 and rep.dropped_s["invalid"] == pytest.approx(0.1)
    assert all(np.isfinite(parts.r[p, : parts.length[p]]).all() for p in range(parts.num_parts))


@pytest.mark.parametrize("row, change, match", [
    (5, lambda a: a["v"].__setitem__((5, 1), np.nan), r"flt: state row 5: NaN/inf in the state"),
    (7, lambda a: a["t"].__setitem__(7, a["t"][6]), r"flt: state row 7: state time .* does not increase"),
    (9, lambda a: a["q"].__setitem__(9, a["q"][9] * 1.1), r"flt: state row 9: non-unit quaternion"),
    (4, lambda a: a["w"].__setitem__((4, 2), 1e20), r"flt: state row 4: value 1e\+20 is out of range"),
    (3, lambda a: a["u"].__setitem__((3, 0), -1e300), r"flt: state row 3: control value -1e\+300 is out of range"),
])
def test_bad_rows_are_named(toy_parts, row, change, match):
    t, r, q, v, w, u = (np.array(a, np.float64) for a in _toy(toy_parts))
    arrays = dict(t=t, r=r, q=q, v=v, w=w, u=u)
    change(arrays)
    with pytest.raises(TrajectoryError, match=match):
        trajectory.from_trajectory(**arrays, rate_hz=100.0, part_s=1.0, config=ARRAYS, source="flt")


def test_shape_and_name_errors(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    with pytest.raises(trajectory.HelijaxError, match=r"'r' has shape \(400, 2\), expected \[N, 3\]"):
        trajectory.from_trajectory(t, r[:, :2], q, v, w, u, config=ARRAYS)
    with pytest.raises(trajectory.HelijaxError, match=r"2 control names for 4 control columns"):
        trajectory.from_trajectory(t, r, q, v, w, u, control_names=("a", "b"), config=ARRAYS)


def test_a_flight_without_a_valid_row_gives_an_empty_parts(toy_parts):
    t, r, q, v, w, u = _toy(toy_parts)
    parts, rep = trajectory.from_trajectory(t, r, q, v, w, u, valid=np.zeros(len(t), bool), config=ARRAYS)
    assert parts.num_parts == 0 and parts.u.shape == (0, 0, 4) and rep.segments == 0
    assert rep.no_part_reason == "no valid row (dropped invalid 4.0 s)" and rep.kept_s == 0
    empty, _ = trajectory.from_trajectory(t[:0], r[:0], q[:0], v[:0], w[:0], u[:0], config=ARRAYS)
    assert empty.num_parts == 0
    one, _ = trajectory.from_trajectory(t, r, q, v, w, u, rate_hz=100.0, part_s=1.0, config=ARRAYS)
    assert trajectory.stack_flights([parts, one, empty], 100.0).num_parts == one.num_parts


def test_stack_flights_pads_and_merges(toy_parts):
    one, _ = trajectory.from_trajectory(*_toy(toy_parts, 0), rate_hz=100.0, part_s=1.0, config=ARRAYS,
                                        source="a", maneuver="m2")
    two, _ = trajectory.from_trajectory(*_toy(toy_parts, 1), rate_hz=100.0, part_s=2.0, config=ARRAYS,
                                        source="b", maneuver="m1")
    both = trajectory.stack_flights([one, two], 100.0, {"k": 1})
    assert both.num_parts == one.num_parts + two.num_parts and both.maneuver_names == ("m1", "m2")
    assert both.t.shape[1] == 200 and both.length.tolist() == [100] * one.num_parts + [200] * two.num_parts
    assert np.all(both.f_obs[0, 100:] == 0.0)  # padding is zeros (data_specs/dataset.md)
    np.testing.assert_array_equal(both.f_obs[0, :100], one.f_obs[0])
    assert [both.maneuver_names[m] for m in both.maneuver] == ["m2"] * one.num_parts + ["m1"] * two.num_parts
    other = dataclasses.replace(two, control_names=("a", "b", "c", "d"))
    with pytest.raises(trajectory.HelijaxError, match="flights name different controls"):
        trajectory.stack_flights([one, other], 100.0)


def test_join_flights_reports_every_flight(toy_parts):
    results = [trajectory.from_trajectory(*_toy(toy_parts, k), rate_hz=100.0, part_s=1.0, config=ARRAYS,
                                          source=f"f{k}", maneuver="toy") for k in (0, 1)]
    parts, report = trajectory.join_flights(results, src="mem", rate_hz=100.0, part_s=1.0, meta={"generator": "t"})
    assert parts.num_parts == report.total("parts") == 8 and report.total("kept_s") == pytest.approx(8.0)
    assert parts.meta["import_report"]["flights"][1]["name"] == "f1" and parts.meta["generator"] == "t"
    assert "parts: 8 of 1 s at 100 Hz" in report.summary() and "f1: 4 parts, kept 4.0 s" in report.summary()


def test_observed_f_is_eq1_inverse_on_a_level_flight():
    # straight and level at 2 m/s: f̃_v = −C12ᵀ g (the thrust holding the weight), f̃_ω = 0
    n = 40
    t = np.arange(n) * 0.01
    r = np.stack([2.0 * t, 0 * t, 0 * t - 5.0], axis=1)
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    v = np.tile([2.0, 0, 0], (n, 1))
    parts, _ = trajectory.from_trajectory(t, r, q, v, np.zeros((n, 3)), np.zeros((n, 4)), rate_hz=100.0,
                                          part_s=0.2, config=TrajectoryConfig())
    np.testing.assert_allclose(parts.f_obs[0], np.tile([0, 0, -dynamics.GRAVITY, 0, 0, 0], (20, 1)), atol=1e-4)


@pytest.mark.parametrize("kwargs, match", [
    ({"rate_hz": 0.0}, r"rate_hz must be a finite number of Hz > 0, got 0.0"),
    ({"part_s": float("nan")}, r"part_s must be a finite number of seconds > 0, got nan"),
    ({"min_part_s": -1.0}, r"min_part_s must be a finite number of seconds >= 0, got -1.0"),
    ({"config": TrajectoryConfig(rest_min_s=float("nan"))}, r"rest_min_s must be a finite number >= 0, got nan"),
    ({"config": TrajectoryConfig(start="air")}, r"start must be one of \('auto', 'ground', 'airborne'\), got 'air'"),
])
def test_settings_outside_their_domain_are_rejected_by_name(toy_parts, kwargs, match):
    with pytest.raises(trajectory.HelijaxError, match=match):
        trajectory.from_trajectory(*_toy(toy_parts), **kwargs)
