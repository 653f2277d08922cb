"""Tests of the Stanford front end: round trip through the log files, frame checks, bad input, the CLI.

The generic pipeline it calls is tested on arrays in tests/test_trajectory.py.
"""

import dataclasses
import os
import re

import numpy as np
import pytest

from helijax import cli, dynamics
from helijax.data import load_dataset, pipeline, stanford, stanford_writer, trajectory
from helijax.data.stanford import ImportConfig, LogFormatError

from helpers import filtered_true_f_errors, tree_digest

IDLE_S = 12.0  # s of ground idle the writer puts before each flight
T_START = 1000.0  # s, log clock at the first row (Stanford logs do not start at 0)


# --------------------------------------------------------------------------- round trip on toy flights


@pytest.fixture(scope="module")
def toy_root(toy_parts, tmp_path_factory):
    """Three 4 s toy flights (Eq. 1 with known f) written in the Stanford layout."""
    root = tmp_path_factory.mktemp("stanford")
    stanford_writer.write_stanford_dataset(toy_parts.select([0, 1, 2]), root, idle_s=IDLE_S, t_start=T_START)
    return str(root)


@pytest.fixture(scope="module")
def imported_100(toy_root):
    """The toy flights imported without decimation, in 1 s parts (the toy flights are 4 s long)."""
    return stanford.import_flights(toy_root, rate_hz=100.0, part_s=1.0)


def _toy_index(parts, p, rate_in=100.0):
    """Flight number and toy sample index of every sample of imported part ``p``."""
    flight = int(parts.source[p].split("/")[0].rsplit("_", 1)[1])
    return flight, np.round((parts.t[p] - IDLE_S) * rate_in).astype(int)


def test_round_trip_gives_the_true_f_at_100hz(toy_parts, imported_100):
    parts, report = imported_100
    assert parts.num_parts == 9  # 3 flights × 3 whole seconds after the take-off rule
    err_obs, err_true = [], []
    for p in range(parts.num_parts):
        k, idx = _toy_index(parts, p)
        # the same Eq. 1 inverse on the in-memory states: only ASCII (10 digits) and float32 rounding differ
        err_obs.append(np.abs(parts.f_obs[p, 1:-1] - toy_parts.f_obs[k, idx[1:-1]]).max())
        err_true.append(parts.f_obs[p] - toy_parts.f_true[k, idx])
        np.testing.assert_allclose(parts.v[p], toy_parts.v[k, idx], atol=1e-5)  # body frame recovered
        np.testing.assert_allclose(parts.w[p], toy_parts.w[k, idx], atol=1e-5)
        np.testing.assert_allclose(parts.u[p], toy_parts.u[k, idx], atol=1e-6)
    assert max(err_obs) < 2e-3
    # against the true f the centred difference adds O(dt²) error: at dt = 10 ms it is a few mm/s²,
    # under 1 % of the RMS of f; 0.02 m/s² (rad/s²) leaves margin for the float32 arithmetic.
    rms = np.sqrt(np.mean(np.concatenate(err_true) ** 2, axis=0))
    assert np.all(rms < 0.02), rms
    assert np.all(rms < 0.01 * np.sqrt(np.mean(toy_parts.f_true**2, axis=(0, 1))))  # toy RMS f is 1.6–8.9


def test_round_trip_at_50hz_matches_filtered_true_f(toy_parts, toy_root):
    parts, report = stanford.import_flights(toy_root, rate_hz=50.0, part_s=1.0)
    assert parts.meta["anti_alias_delay_s"] == pytest.approx(0.08)  # 17 taps at 100 Hz: (17 − 1) / 2 samples
    errs = filtered_true_f_errors(parts, report, toy_parts, IDLE_S)
    assert len(errs) > 300  # most samples are compared
    rms = np.sqrt(np.mean(errs**2, axis=0))
    assert np.all(rms < 0.02), rms
    assert parts.rate_hz == 50.0 and parts.t.shape[1] == 50


def test_labels_sources_and_report(toy_parts, imported_100):
    parts, report = imported_100
    assert parts.maneuver_names == ("toy_a", "toy_b", "toy_c")  # trailing "_000" stripped
    assert [parts.maneuver_names[m] for m in parts.maneuver[:3]] == ["toy_a"] * 3
    assert re.fullmatch(r"toy_a_000/\d+\.\d\d", parts.source[0])
    assert all(f.dropped_s["start"] >= 12.0 for f in report.flights)  # idle start never modelled
    assert report.total("parts") == 9 and 0.0 < report.dropped("remainder") < 3.0
    assert report.total("rows") == 3 * (1200 + 400)
    text = report.summary()
    assert "parts: 9" in text and "v_world=" in text and "w_body=" in text


def test_saved_dataset_round_trips(toy_root, tmp_path):
    out = tmp_path / "ds"
    parts, _ = stanford.import_to_dataset(toy_root, out, rate_hz=50.0, part_s=1.0)
    back = load_dataset(out)
    np.testing.assert_allclose(back.f_obs, parts.f_obs)
    assert back.source == parts.source
    assert back.meta["import_report"]["flights"][0]["name"] == "toy_a_000"


# --------------------------------------------------------------------------- frames


def test_frame_evidence_on_the_documented_layout(imported_100):
    ev = imported_100[1].evidence()
    assert ev["v_world"] < 1e-3 < 0.3 < ev["v_body"]
    assert ev["a_world"] < 1e-3 < 0.3 < ev["a_body"]
    assert ev["w_body"] < 1e-2 < 0.3 < ev["w_world"]
    assert not any(f.warnings for f in imported_100[1].flights)


@pytest.fixture(scope="module")
def swapped_root(toy_parts, tmp_path_factory):
    """One toy flight written with body-frame velocity and world-frame rates (the other hypotheses)."""
    root = tmp_path_factory.mktemp("swapped")
    stanford_writer.write_stanford_dataset(toy_parts.select([0]), root, idle_s=IDLE_S, velocity_frame="body",
                                    rate_frame="world")
    return str(root)


def test_wrong_frames_are_refused_naming_the_fix(swapped_root):
    with pytest.raises(LogFormatError) as e:
        stanford.import_flights(swapped_root, rate_hz=100.0, part_s=1.0)
    assert "[velocity] looks like body-frame v labelled world" in str(e.value)
    assert "rerun with --velocity-frame body" in str(e.value) and "--accept-inconsistent" in str(e.value)
    cfg = dataclasses.replace(stanford.ImportConfig(), accept_inconsistent=True)
    _, report = stanford.import_flights(swapped_root, rate_hz=100.0, part_s=1.0, config=cfg)
    found = report.flights[0].inconsistent
    assert len(found) == 2 and "body-frame v" in found[0] and "world-frame w" in found[1]
    assert "--rate-frame world" in found[1]


def test_auto_frames_recover_body_states(toy_parts, swapped_root):
    cfg = ImportConfig(velocity_frame="auto", rate_frame="auto")
    parts, report = stanford.import_flights(swapped_root, rate_hz=100.0, part_s=1.0, config=cfg)
    assert (report.flights[0].velocity_frame, report.flights[0].rate_frame) == ("body", "world")
    k, idx = _toy_index(parts, 0)
    np.testing.assert_allclose(parts.v[0], toy_parts.v[k, idx], atol=1e-5)
    np.testing.assert_allclose(parts.w[0], toy_parts.w[k, idx], atol=1e-5)


# --------------------------------------------------------------------------- time handling


def test_a_state_gap_splits_and_no_part_crosses_it(toy_parts, tmp_path):
    stanford_writer.write_stanford_dataset(toy_parts.select([3]), tmp_path, idle_s=IDLE_S)
    path = tmp_path / "toy_a_000" / "smoother.txt"
    lines = path.read_text().splitlines(keepends=True)
    gap = slice(1200 + 150, 1200 + 180)  # drop 0.3 s in the middle of the flight (radio link)
    path.write_text("".join(lines[: gap.start] + lines[gap.stop :]))
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=1.0)
    assert report.flights[0].gaps == 1 and report.flights[0].segments == 2
    gap_t = (IDLE_S + 1.5, IDLE_S + 1.8)
    for p in range(parts.num_parts):
        assert parts.t[p, -1] < gap_t[0] or parts.t[p, 0] > gap_t[1] - 1e-6
        assert np.all(np.diff(parts.t[p]) == pytest.approx(0.01))


def test_slow_control_log_is_held(toy_parts, tmp_path):
    stanford_writer.write_stanford_dataset(toy_parts.select([4]), tmp_path, idle_s=IDLE_S, control_every=4)
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=1.0)
    assert parts.num_parts == 3 and report.total("control_rows") == 400
    _, idx = _toy_index(parts, 0)
    np.testing.assert_allclose(parts.u[0], toy_parts.u[4, idx - idx % 4], atol=1e-6)  # last logged value


# --------------------------------------------------------------------------- bad input (hand-written files)


def _row(t, q=(0.0, 0.0, 0.0, 1.0), v=(0.0, 0.0, 0.0), tag="0"):
    """One smoother.txt line: tag, t, r, q (x y z w), v, ω, a, α, euler; r moves with v (ṙ = v, a consistent log)."""
    vals = [t, v[0] * t, v[1] * t, -1.0 + v[2] * t, *q, *v] + [0.0] * 12
    return " ".join([tag] + [f"{x:.6f}" for x in vals])


def _flight(root, smoother=None, controls=None, n=30, name="hover1"):
    """A hand-written 0.3 s flight at 100 Hz (controls at 50 Hz); lines may be replaced by the caller."""
    d = os.path.join(root, name)
    os.makedirs(d, exist_ok=True)
    sm = smoother or [_row(0.01 * i, v=(1.5, 0.0, 0.0)) for i in range(n)]
    ct = controls or [f"0 {0.02 * i:.6f} 0.1 0.2 0.3 0.4" for i in range(n // 2 + 1)]
    for name, lines in (("smoother.txt", sm), ("controls.txt", ct)):
        with open(os.path.join(d, name), "w") as fh:
            fh.write("\n".join(lines) + "\n")
    return d


QUICK = ImportConfig()  # hand-written flights move from their first row: the default start rule keeps it all
GROUND_QUICK = ImportConfig(start="ground", idle_skip_s=0.0, ground_window_s=0.0)  # the protocol, no idle


def _lines(n=30):
    return [_row(0.01 * i, v=(1.5, 0.0, 0.0)) for i in range(n)]


def _expect(tmp_path, match, smoother=None, controls=None, file="smoother.txt"):
    _flight(tmp_path, smoother, controls)
    with pytest.raises(LogFormatError) as e:
        stanford.import_flights(tmp_path, part_s=0.1, config=QUICK)
    msg = str(e.value)
    assert "\n" not in msg
    assert re.fullmatch(rf".*hover1/{file}:{match}", msg), msg
    return msg


def test_hand_written_flight_imports(tmp_path):
    _flight(tmp_path)
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK)
    assert parts.num_parts == 3  # all 30 rows are airborne (speed 1.5 m/s): 3 parts of 10 samples
    np.testing.assert_allclose(parts.u[0, 0], [0.1, 0.2, 0.3, 0.4])
    # level flight at 1.5 m/s forward: f̃_v = −C12ᵀ g, i.e. the thrust that holds the weight
    np.testing.assert_allclose(parts.f_obs[0], np.tile([0, 0, -dynamics.GRAVITY, 0, 0, 0], (10, 1)), atol=1e-4)


def test_missing_file(tmp_path):
    d = _flight(tmp_path)
    os.remove(os.path.join(d, "controls.txt"))
    with pytest.raises(LogFormatError, match=r"hover1/controls.txt: missing file$"):
        stanford.import_flights(tmp_path, config=QUICK)


def test_wrong_column_count(tmp_path):
    sm = _lines()
    sm[6] = sm[6].rsplit(" ", 1)[0]
    _expect(tmp_path, r"7: expected 24 columns, found 23", smoother=sm)


def test_non_numeric_token(tmp_path):
    sm = _lines()
    sm[4] = sm[4].replace("-1.000000", "-1.0o0", 1)
    _expect(tmp_path, r"5: non-numeric token '-1.0o0' in column 4", smoother=sm)


def test_text_record_tag_is_allowed(tmp_path):
    _flight(tmp_path, smoother=[_row(0.01 * i, v=(1.5, 0, 0), tag="SMOOTH") for i in range(30)])
    parts, _ = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK)
    assert parts.num_parts == 3


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf"])
def test_nan_inf(tmp_path, bad):
    sm = _lines()
    sm[9] = sm[9].replace(" 1.500000", f" {bad}", 1)
    _expect(tmp_path, r"10: NaN/inf in column 9", smoother=sm)


def test_empty_file(tmp_path):
    _flight(tmp_path, controls=["", "   "])
    # the default controls list is replaced by blank lines only
    with pytest.raises(LogFormatError, match=r"hover1/controls.txt:1: empty file"):
        stanford.import_flights(tmp_path, config=QUICK)


def test_duplicate_timestamp(tmp_path):
    sm = _lines()
    sm[12] = _row(0.11, v=(1.5, 0, 0))
    _expect(tmp_path, r"13: duplicate timestamp 0.110000 s .*", smoother=sm)


def test_decreasing_timestamp(tmp_path):
    sm = _lines()
    sm[20] = _row(0.05, v=(1.5, 0, 0))
    _expect(tmp_path, r"21: decreasing timestamp 0.050000 s .*", smoother=sm)


def test_non_unit_quaternion(tmp_path):
    sm = _lines()
    sm[3] = _row(0.03, q=(0.0, 0.0, 0.5, 1.0), v=(1.5, 0, 0))
    _expect(tmp_path, r"4: non-unit quaternion \(\|q\| = 1.11803\)", smoother=sm)


def test_controls_do_not_cover_the_state_span(tmp_path):
    ct = [f"0 {0.02 * i:.6f} 0.1 0.2 0.3 0.4" for i in range(8)]  # ends at 0.14 s, states at 0.29 s
    msg = _expect(tmp_path, r"8: controls end at t = 0.140 s, before .* ends at t = 0.290 s .*", controls=ct,
                  file="controls.txt")
    assert "smoother.txt:30" in msg


def test_error_line_numbers_count_blank_lines(tmp_path):
    sm = _lines()
    sm.insert(2, "")
    sm[8] = sm[8].replace("1.500000", "nan", 1)
    _expect(tmp_path, r"9: NaN/inf in column 9", smoother=sm)


def test_skip_bad_rows_reports_what_and_where(tmp_path):
    sm = _lines()
    sm[4] = sm[4].rsplit(" ", 1)[0]
    sm[9] = sm[9].replace("1.500000", "nan", 1)
    sm[15] = _row(0.14, v=(1.5, 0, 0))
    _flight(tmp_path, smoother=sm)
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK,
                                            skip_bad_rows=True)
    lines = [(os.path.basename(f), ln) for f, ln, _ in report.skipped]
    assert lines == [("smoother.txt", 5), ("smoother.txt", 10), ("smoother.txt", 16)]
    assert "skipped rows: 3" in report.summary() and "smoother.txt:16: duplicate timestamp" in report.summary()
    assert report.flights[0].rows == 27


def test_cli_error_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys):
    sm = _lines()
    sm[9] = sm[9].replace("1.500000", "nan", 1)
    _flight(tmp_path / "src", smoother=sm)
    out = tmp_path / "out"
    rc = cli.main(["import-stanford", str(tmp_path / "src"), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and "Traceback" not in err
    assert re.search(r"hover1/smoother.txt:10: NaN/inf in column 9$", err.strip())
    assert not out.exists() and os.listdir(tmp_path) == ["src"]  # no half-written dataset, no temp dir


def test_cli_imports_and_summarises(toy_root, tmp_path, capsys):
    out = tmp_path / "ds"
    rc = cli.main(["import-stanford", toy_root, "--out", str(out), "--rate", "50", "--part-seconds", "1"])
    text = capsys.readouterr().out
    assert rc == 0 and "flights: 3" in text and "frame evidence" in text
    assert load_dataset(out).num_parts == 9


def test_custom_column_map(tmp_path):
    # a log with two extra trailing columns, read through an overridden table
    _flight(tmp_path, smoother=[_row(0.01 * i, v=(1.5, 0, 0)) + " 7 7" for i in range(30)])
    cols = dataclasses.replace(stanford.DEFAULT_COLUMNS,
                               smoother=dataclasses.replace(stanford.DEFAULT_COLUMNS.smoother, width=26))
    parts, _ = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK, columns=cols)
    assert parts.num_parts == 3
    with pytest.raises(LogFormatError, match=r"smoother.txt:1: expected 24 columns, found 26"):
        stanford.import_flights(tmp_path, config=QUICK)


def test_rows_marked_invalid_split_the_flight(tmp_path):
    # an optional position-variance column (1000 = out of the vision system's view) added to the table
    var = [1000.0 if 10 <= i < 15 else 0.01 for i in range(30)]
    _flight(tmp_path, smoother=[_row(0.01 * i, v=(1.5, 0, 0)) + f" {var[i]}" for i in range(30)])
    sm = stanford.DEFAULT_COLUMNS.smoother
    cols = dataclasses.replace(stanford.DEFAULT_COLUMNS, smoother=dataclasses.replace(
        sm, width=25, fields={**sm.fields, "pos_var": (24, 25)}))
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK, columns=cols)
    assert report.flights[0].segments == 2 and parts.num_parts == 2
    assert report.dropped("remainder") == pytest.approx(0.05) and report.dropped("invalid") == pytest.approx(0.05)
    assert parts.t[0, -1] < 0.1 and parts.t[1, 0] == pytest.approx(0.15)


def test_column_map_missing_a_required_field(tmp_path):
    _flight(tmp_path)
    sm = stanford.DEFAULT_COLUMNS.smoother
    fields = {k: v for k, v in sm.fields.items() if k != "v"}
    cols = dataclasses.replace(stanford.DEFAULT_COLUMNS, smoother=dataclasses.replace(sm, fields=fields))
    with pytest.raises(stanford.HelijaxError, match=r"smoother: missing fields \['v'\]"):
        stanford.import_flights(tmp_path, config=QUICK, columns=cols)


def test_no_part_long_enough_is_an_error_and_writes_nothing(tmp_path):
    _flight(tmp_path / "src")  # 0.3 s of flight
    match = r"no part survived the import \(parts of 10 s, or shorter of >= 3 s; 1 flights; dropped remainder 0.3 s"
    with pytest.raises(stanford.HelijaxError, match=match):
        stanford.import_to_dataset(tmp_path / "src", tmp_path / "out", rate_hz=100.0, config=QUICK)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- flights that give no part


def _parked(root, name="parked2", n=200):
    """A hand-written 2 s flight that never leaves the ground: at rest at one spot."""
    return _flight(root, smoother=[_row(0.01 * i) for i in range(n)], name=name)


def _only_hover1(parts):
    return {s.split("/")[0] for s in parts.source} == {"hover1"}


@pytest.mark.parametrize("config", [QUICK, GROUND_QUICK], ids=["auto", "ground"])
def test_a_flight_that_never_leaves_the_ground_is_reported_and_skipped(tmp_path, config):
    _flight(tmp_path)
    _parked(tmp_path)
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=config)
    assert parts.num_parts == 3 and _only_hover1(parts)
    parked = next(f for f in report.flights if f.name == "parked2")
    assert parked.parts == 0 and parked.dropped_s["start"] == pytest.approx(2.0)
    assert parked.start_note.endswith("the whole log") or "never left the ground" in parked.start_note
    assert parked.no_part_reason.startswith("no valid row")
    assert re.search(r"parked2: 0 parts.*no valid row", report.summary())


def test_a_flight_with_every_row_marked_invalid_is_skipped(tmp_path):
    _flight(tmp_path, smoother=[_row(0.01 * i, v=(1.5, 0, 0)) + " 0.01" for i in range(30)])
    _flight(tmp_path, smoother=[_row(0.01 * i, v=(1.5, 0, 0)) + " 1000" for i in range(30)], name="unseen2")
    sm = stanford.DEFAULT_COLUMNS.smoother
    cols = dataclasses.replace(stanford.DEFAULT_COLUMNS, smoother=dataclasses.replace(
        sm, width=25, fields={**sm.fields, "pos_var": (24, 25)}))
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK, columns=cols)
    assert parts.num_parts == 3 and _only_hover1(parts)
    unseen = next(f for f in report.flights if f.name == "unseen2")
    assert unseen.dropped_s["invalid"] == pytest.approx(0.3) and unseen.parts == 0
    assert unseen.no_part_reason == "no valid row (dropped invalid 0.3 s)"


def test_a_flight_whose_rows_are_all_skipped_is_skipped(tmp_path):
    _flight(tmp_path)
    _flight(tmp_path, smoother=[_row(0.01 * i, v=(np.nan, 0, 0)) for i in range(30)], name="broken2")
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK, skip_bad_rows=True)
    assert parts.num_parts == 3 and _only_hover1(parts)
    broken = next(f for f in report.flights if f.name == "broken2")
    assert broken.rows == 0 and len(broken.skipped) == 30 and broken.no_part_reason == "no rows"


def test_cli_imports_the_other_flights_and_fails_only_when_no_part_survives(tmp_path, capsys):
    quick = ["--rate", "100", "--part-seconds", "0.1"]
    _flight(tmp_path / "both")
    _parked(tmp_path / "both")
    rc = cli.main(["import-stanford", str(tmp_path / "both"), "--out", str(tmp_path / "ds")] + quick)
    assert rc == 0 and "parked2: 0 parts" in capsys.readouterr().out
    assert load_dataset(tmp_path / "ds").num_parts == 3
    _parked(tmp_path / "parked_only")
    before = tree_digest(tmp_path / "ds")
    rc = cli.main(["import-stanford", str(tmp_path / "parked_only"), "--out", str(tmp_path / "ds"), "--overwrite"]
                  + quick)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert re.search(r"no part survived the import \(parts of 0.1 s; 1 flights; dropped start 2.0 s", err)
    assert tree_digest(tmp_path / "ds") == before  # the dataset already there is kept


# --------------------------------------------------------------------------- the start rule


def _hover(seconds=25.0, rate=100.0):
    """A hover at 10 m altitude, moving at 0.1–0.2 m/s within 5 cm and yawing by ±0.1 rad: r, q, v, ω (body), u."""
    t = np.arange(int(round(seconds * rate))) / rate
    ph = 2 * np.pi * 0.5 * t
    r = np.stack([0.05 * np.sin(ph), 0.05 * np.cos(0.7 * ph) - 0.05, -10.0 + 0.02 * np.sin(1.3 * ph)], axis=1)
    r_dot = np.pi * np.stack([0.05 * np.cos(ph), -0.035 * np.sin(0.7 * ph), 0.026 * np.cos(1.3 * ph)], axis=1)
    yaw = 0.1 * np.sin(2 * np.pi * 0.3 * t)
    q = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=1)
    w = np.stack([0 * t, 0 * t, 0.06 * np.pi * np.cos(2 * np.pi * 0.3 * t)], axis=1)  # d(yaw)/dt, body z
    return t, r, q, trajectory.rotate_rows_inverse(q, r_dot), w, np.zeros((t.size, 4))


def test_a_log_that_starts_in_the_air_keeps_its_start(toy_parts, tmp_path):
    k = slice(50, None)  # the toy flight from 0.5 s on: already moving at the first row
    t = T_START + np.arange(350) / 100.0
    stanford_writer.write_stanford_flight(tmp_path / "airborne1", t, *(getattr(toy_parts, f)[5, k] for f in "rqvwu"))
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=1.0)
    flight = report.flights[0]
    assert parts.num_parts == 3 and parts.t[0, 0] == pytest.approx(0.0)  # the protocol's 10 s would drop it all
    assert flight.dropped_s["start"] == 0 and flight.start_note.startswith("auto: not at rest")
    assert any("--start ground" in w for w in flight.warnings)  # the Stanford README documents an idle start


def test_a_hover_at_altitude_is_kept(tmp_path):
    stanford_writer.write_stanford_flight(tmp_path / "hover1", T_START + _hover()[0], *_hover()[1:])
    parts, report = stanford.import_flights(tmp_path)
    flight = report.flights[0]
    assert flight.dropped_s["start"] == 0 and flight.kept_s == pytest.approx(24.84) and parts.num_parts == 3
    # the ground protocol would never see a take-off (height and speed stay under 0.3) and drop it all
    _, ground = stanford.import_flights(tmp_path, config=ImportConfig(start="ground"))
    assert ground.flights[0].parts == 0 and "never left the ground" in ground.flights[0].start_note


@pytest.mark.parametrize("start, dropped", [("auto", (12.0, 12.1)), ("ground", (12.0, 12.5)), ("airborne", (0, 0))])
def test_start_rules_on_the_logs_idle_start(toy_root, start, dropped):
    parts, report = stanford.import_flights(toy_root, rate_hz=100.0, part_s=1.0, config=ImportConfig(start=start))
    for f in report.flights:
        assert dropped[0] <= f.dropped_s["start"] <= dropped[1] and f.start_rule == start and not f.warnings
    if start == "airborne":  # the idle is kept: the first part is the vehicle sitting still
        assert parts.t[0, 0] == 0.0 and np.abs(parts.v[0]).max() == 0.0
        assert report.total("parts") == 3 * 16  # 12 s idle + 4 s flight, all kept


def test_cli_start_flag(toy_root, tmp_path, capsys):
    argv = ["import-stanford", toy_root, "--rate", "100", "--part-seconds", "1"]
    assert cli.main(argv + ["--out", str(tmp_path / "a"), "--start", "ground", "--idle-seconds", "11"]) == 0
    meta = load_dataset(tmp_path / "a").meta["import_report"]["flights"][0]
    assert meta["start_rule"] == "ground" and meta["dropped_s"]["start"] >= 12.0
    rc = cli.main(argv + ["--out", str(tmp_path / "b"), "--idle-seconds", "11"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--idle-seconds applies to --start ground only" in err
    assert not (tmp_path / "b").exists()


# --------------------------------------------------------------------------- shorter parts


def test_a_flight_of_two_parts_gives_two_parts(tmp_path):
    t, *rest = _hover(seconds=20.0)
    stanford_writer.write_stanford_flight(tmp_path / "hover1", T_START + t, *rest)
    parts, report = stanford.import_flights(tmp_path)
    # 20 s less the 0.16 s filter warm-up: one 10 s part and a 9.84 s one (the grid used to drop it)
    assert parts.length.tolist() == [500, 492] and parts.t.shape == (2, 500)
    assert np.all(parts.f_obs[1, 492:] == 0) and np.all(np.isfinite(parts.f_obs))  # zero padding
    flight = report.flights[0]
    assert (flight.parts, flight.short_parts) == (2, 1) and flight.kept_s == pytest.approx(19.84)
    assert flight.dropped_s["warmup"] == pytest.approx(0.16) and flight.dropped_s["remainder"] == 0
    assert flight.kept_s + sum(flight.dropped_s.values()) == pytest.approx(flight.rows / 100.0)
    # the shorter part is long enough for the paper's 0.5 s history: prepare keeps it
    assert pipeline.prepare(parts, rate_hz=50.0, horizon_s=0.5).dropped_parts == 0


def test_a_remainder_under_min_part_seconds_is_dropped_and_reported(tmp_path, capsys):
    t, *rest = _hover(seconds=22.0)
    stanford_writer.write_stanford_flight(tmp_path / "src" / "hover1", T_START + t, *rest)
    parts, report = stanford.import_flights(tmp_path / "src")
    assert parts.length.tolist() == [500, 500] and report.dropped("remainder") == pytest.approx(1.84)
    rc = cli.main(["import-stanford", str(tmp_path / "src"), "--out", str(tmp_path / "ds"), "--min-part-seconds", "1"])
    assert rc == 0 and "kept 21.8 s" in capsys.readouterr().out
    assert load_dataset(tmp_path / "ds").length.tolist() == [500, 500, 92]


# --------------------------------------------------------------------------- values out of range


@pytest.mark.parametrize("bad", ["1e300", "-1e300", "1e20"])
def test_a_value_out_of_range_names_its_line(tmp_path, bad):
    # 1e300 is finite in float64 but inf in the float32 a dataset stores; 1e20 fits float32, but not
    # the products f̃ forms from v and ω
    sm = _lines()
    sm[9] = sm[9].replace(" 1.500000", f" {bad}", 1)
    _expect(tmp_path, rf"10: value {re.escape(f'{float(bad):g}')} in column 9 is out of range \(\|x\| > 1e\+15.*\)",
            smoother=sm)


def test_a_control_out_of_range_names_its_line(tmp_path):
    ct = [f"0 {0.02 * i:.6f} 0.1 0.2 0.3 0.4" for i in range(16)]
    ct[3] = "0 0.060000 0.1 1e300 0.3 0.4"
    _expect(tmp_path, r"4: value 1e\+300 in column 3 is out of range .*", controls=ct, file="controls.txt")


def test_several_bad_rows_name_the_first(tmp_path):
    sm = _lines()
    sm[7] = sm[7].replace(" 1.500000", " 1e300", 1)  # line 8: out of range
    sm[11] = sm[11].replace(" 1.500000", " nan", 1)  # line 12: NaN
    sm[19] = sm[19].rsplit(" ", 1)[0]  # line 20: a column short (the parser meets this one first)
    _expect(tmp_path, r"8: value 1e\+300 in column 9 is out of range .*", smoother=sm)


def test_skip_bad_rows_lists_values_out_of_range(tmp_path):
    sm = _lines()
    sm[7] = sm[7].replace(" 1.500000", " 1e300", 1)
    sm[11] = sm[11].replace(" 1.500000", " nan", 1)
    sm[19] = sm[19].rsplit(" ", 1)[0]
    _flight(tmp_path, smoother=sm)
    parts, report = stanford.import_flights(tmp_path, rate_hz=100.0, part_s=0.1, config=QUICK, skip_bad_rows=True)
    assert [(ln, p.split(" ")[0]) for _, ln, p in report.skipped] == [(8, "value"), (12, "NaN/inf"), (20, "expected")]
    assert np.all(np.isfinite(parts.v)) and np.abs(parts.v).max() < 2.0


def test_cli_value_out_of_range_is_one_line_and_writes_nothing(tmp_path, capsys):
    sm = _lines()
    sm[9] = sm[9].replace(" 1.500000", " 1e300", 1)
    _flight(tmp_path / "src", smoother=sm)
    rc = cli.main(["import-stanford", str(tmp_path / "src"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert re.search(r"hover1/smoother.txt:10: value 1e\+300 in column 9 is out of range", err)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- arguments


@pytest.fixture(scope="module")
def existing_dataset(tmp_path_factory):
    """A flight and a dataset already imported from it (which a rejected command must leave as it is)."""
    root = tmp_path_factory.mktemp("existing")
    _flight(root / "src")
    stanford.import_to_dataset(root / "src", root / "ds", rate_hz=100.0, part_s=0.1)
    return root


@pytest.mark.parametrize("argv, match", [
    (["--rate", "0"], r"--rate must be a finite number of Hz > 0, got 0.0"),
    (["--rate", "-5"], r"--rate must be a finite number of Hz > 0, got -5.0"),
    (["--rate", "nan"], r"--rate must be a finite number of Hz > 0, got nan"),
    (["--rate", "inf"], r"--rate must be a finite number of Hz > 0, got inf"),
    (["--rate", "30"], r"--rate must be a whole divisor of the 100 Hz state rate \(Hz\), got 30.0"),
    (["--part-seconds", "nan"], r"--part-seconds must be a finite number of seconds > 0, got nan"),
    (["--part-seconds", "0"], r"--part-seconds must be a finite number of seconds > 0, got 0.0"),
    (["--part-seconds=-inf"], r"--part-seconds must be a finite number of seconds > 0, got -inf"),
    (["--part-seconds", "0.011"], r"--part-seconds must be a whole number of samples at 50 Hz \(s\), got 0.011"),
    (["--min-part-seconds", "-1"], r"--min-part-seconds must be a finite number of seconds >= 0, got -1.0"),
    (["--min-part-seconds", "nan"], r"--min-part-seconds must be a finite number of seconds >= 0, got nan"),
    (["--gap-seconds", "0"], r"--gap-seconds must be a finite number > 0, got 0.0"),
    (["--gap-seconds", "nan"], r"--gap-seconds must be a finite number > 0, got nan"),
    (["--gap-seconds", "0.005"], r"--gap-seconds must be longer than the 0.01 s state step .*, got 0.005"),
    (["--idle-seconds", "-5", "--start", "ground"], r"--idle-seconds must be a finite number >= 0, got -5.0"),
    (["--idle-seconds", "inf", "--start", "ground"], r"--idle-seconds must be a finite number >= 0, got inf"),
])
def test_cli_rejects_numbers_outside_their_domain(existing_dataset, argv, match, capsys):
    out = existing_dataset / "ds"
    before = tree_digest(existing_dataset)
    rc = cli.main(["import-stanford", str(existing_dataset / "src"), "--out", str(out), "--overwrite"] + argv)
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert re.fullmatch(rf"helijax import-stanford: error: {match}\n", err), err
    assert tree_digest(existing_dataset) == before  # the dataset at --out (and the logs) untouched


def test_cli_rejects_a_flag_that_is_not_a_number(existing_dataset, capsys):
    before = tree_digest(existing_dataset)
    with pytest.raises(SystemExit) as e:  # argparse's error, as one line naming the flag
        cli.main(["import-stanford", str(existing_dataset / "src"), "--out", str(existing_dataset / "ds"),
                  "--rate", "fast"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "error: argument --rate: invalid float value: 'fast'" in err
    assert tree_digest(existing_dataset) == before
