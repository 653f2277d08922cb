"""Tests of the CSV front end: round trips in unit and frame variants, quantities at their own rates, bad input.

The logs are written from toy flights (Eq. 1 with a known f) by tests/logwriters.py.
"""

import dataclasses
import os
import pathlib
import re
import tomllib

import numpy as np
import pytest
from logwriters import csv_columns, round_trip_errors, toy_flight, write_csv

from helijax.data import csv_log
from helijax.data.streams import LogConfig, LogFormatError

from helpers import filtered_true_f_errors

IDLE_S = 2.0  # s at rest on the ground before each flight (the auto start rule drops it)
VARIANTS = {
    "ned-m-quaternion": {},
    "enu-ft-euler-deg": dict(world="ENU", velocity="ENU", length_unit="ft", angle="euler", angle_unit="deg",
                             rate_unit="deg/s"),
    "body-velocity-xyzw": dict(velocity="body", order="xyzw"),
    "enu-flu-body-velocity": dict(world="ENU", velocity="body"),
}


def write_flights(toy, root, ks=(0, 1, 2), idle_s=IDLE_S, name="toy", **variant):
    """Toy flights ``ks`` as ``root/<name>_<k>.csv`` and the map ``root/map.toml``; returns the map's path."""
    os.makedirs(root, exist_ok=True)
    for k in ks:
        cols, toml = csv_columns(toy_flight(toy, k, idle_s=idle_s), **variant)
        write_csv(os.path.join(root, f"{name}_{k:03d}.csv"), cols)
    path = os.path.join(root, "map.toml")
    with open(path, "w") as fh:
        fh.write(toml)
    return path


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("variant", list(VARIANTS), ids=list(VARIANTS))
def test_round_trip_recovers_v_w_u_and_f(toy_parts, tmp_path, variant):
    cmap = write_flights(toy_parts, tmp_path, **VARIANTS[variant])
    parts, report = csv_log.import_csv(tmp_path, cmap, rate_hz=100.0, part_s=1.0)
    assert parts.num_parts == 9 and parts.control_names == ("aileron", "elevator", "rudder", "collective")
    err = round_trip_errors(parts, toy_parts, IDLE_S)
    assert max(err["v"], err["w"], err["u"]) < 1e-5, err
    # the same tolerances as the Stanford round trip: ASCII and float32 rounding, then O(dt²) of the centred
    # differences against the true f (under 1 % of its RMS)
    assert err["f_obs"] < 2e-3 and np.all(err["f_true_rms"] < 0.02), err
    assert all(IDLE_S <= f.dropped_s["start"] <= IDLE_S + 0.1 for f in report.flights)  # the idle start dropped
    assert not any(f.warnings for f in report.flights)  # frames as the map says, confirmed by the evidence


def test_round_trip_at_50hz_matches_filtered_true_f(toy_parts, tmp_path):
    cmap = write_flights(toy_parts, tmp_path)
    parts, report = csv_log.import_csv(tmp_path, cmap, rate_hz=50.0, part_s=1.0)
    errs = filtered_true_f_errors(parts, report, toy_parts, IDLE_S)
    assert len(errs) > 300
    assert np.all(np.sqrt(np.mean(errs**2, axis=0)) < 0.02)


def test_report_names_what_was_read(toy_parts, tmp_path):
    cmap = write_flights(toy_parts, tmp_path, ks=(0,), **VARIANTS["enu-ft-euler-deg"])
    parts, report = csv_log.import_csv(tmp_path, cmap, rate_hz=100.0, part_s=1.0)
    flight = report.flights[0]
    assert flight.inputs["v (velocity)"] == {"samples": 600, "rate_hz": 100.0, "gaps": 0, "gap_s": 0.0}
    assert flight.mapping["r"] == "pos_x, pos_y, pos_z [ft], ENU"
    assert flight.mapping["q"] == "roll, pitch, yaw [deg], Euler Z-Y-X, body FLU to ENU"
    text = report.summary()
    assert "read u (controls): samples 600" in text and "v <- vel_x, vel_y, vel_z [ft/s], ENU" in text
    assert parts.meta["column_map"]["position"]["unit"] == "ft" and parts.meta["format"] == "csv"


# --------------------------------------------------------------------------- clocks


def test_quantities_at_their_own_rates(toy_parts, tmp_path):
    """Controls on every 4th row (25 Hz, cells empty between) are held; a 50 Hz position is interpolated."""
    fl = toy_flight(toy_parts, 3, idle_s=IDLE_S)
    cols, toml = csv_columns(fl)
    write_csv(tmp_path / "toy_003.csv", cols, every={"stick_": 4, "pos_": 2})
    (tmp_path / "map.toml").write_text(toml)
    parts, report = csv_log.import_csv(tmp_path / "toy_003.csv", tmp_path / "map.toml", rate_hz=100.0, part_s=1.0)
    assert report.flights[0].inputs["u (controls)"]["rate_hz"] == 25.0
    for p in range(parts.num_parts):
        row = np.round(parts.t[p] * 100).astype(int)  # the flight's row of each sample
        # the last control row at or before each state: never a later one, never interpolated
        np.testing.assert_allclose(parts.u[p], fl.u[row - row % 4], atol=1e-6)
        logged = row % 2 == 0  # the rows that log a position give it exactly; the others interpolate
        np.testing.assert_allclose(parts.r[p, logged], fl.r[row[logged]], atol=1e-5)
        mid = 0.5 * (fl.r[row[~logged] - 1] + fl.r[row[~logged] + 1])
        np.testing.assert_allclose(parts.r[p, ~logged], mid, atol=1e-5)


def test_a_gap_splits_and_no_part_crosses_it(toy_parts, tmp_path):
    cmap = write_flights(toy_parts, tmp_path, ks=(4,))
    path = tmp_path / "toy_004.csv"
    lines = path.read_text().splitlines(keepends=True)
    start = 1 + int(IDLE_S * 100) + 150  # header, idle, then 1.5 s into the flight
    path.write_text("".join(lines[:start] + lines[start + 30:]))  # 0.3 s lost
    parts, report = csv_log.import_csv(path, cmap, rate_hz=100.0, part_s=0.5)
    flight = report.flights[0]
    assert flight.gaps == 1 and flight.segments == 2 and flight.inputs["q (attitude)"]["gaps"] == 1
    gap = (IDLE_S + 1.49, IDLE_S + 1.80)
    for p in range(parts.num_parts):
        assert parts.t[p, -1] < gap[0] or parts.t[p, 0] > gap[1] - 1e-6
        assert np.allclose(np.diff(parts.t[p]), 0.01)


# --------------------------------------------------------------------------- bad input


@pytest.fixture
def good(toy_parts, tmp_path):
    """One good flight (toy_000.csv) and its map; tests break one of them."""
    return tmp_path / "toy_000.csv", pathlib.Path(write_flights(toy_parts, tmp_path, ks=(0,)))


def _edit_line(path, line, old, new):
    lines = path.read_text().splitlines()
    assert old in lines[line - 1]
    lines[line - 1] = lines[line - 1].replace(old, new, 1)
    path.write_text("\n".join(lines) + "\n")


def _cell(path, line, column, value):
    """Replace one cell of a CSV (by header name)."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _expect(csv, cmap, match, **kwargs):
    with pytest.raises(LogFormatError) as e:
        csv_log.import_csv(csv, cmap, rate_hz=100.0, part_s=1.0, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg and re.fullmatch(match, msg), msg
    return msg


@pytest.mark.parametrize("column, value, match", [
    ("vel_y", "1.2.3", r".*toy_000.csv:17: non-numeric cell '1.2.3' in column 'vel_y'"),
    ("gyro_x", "nan", r".*toy_000.csv:17: \[rates\]: NaN/inf in the values \[nan, .*"),
    ("time_s", "100.0", r".*toy_000.csv:17: \[position\]: decreasing timestamp 100.000000 s .*"),
    ("q_w", "0.5", r".*toy_000.csv:17: \[attitude\]: non-unit quaternion \(\|q\| = .*\)"),
    ("vel_x", "1e300", r".*toy_000.csv:17: \[velocity\]: value 1e\+300 is out of range .*"),
    ("time_s", "", r".*toy_000.csv:17: empty time cell \(column 'time_s'\)"),
    ("pos_y", "", r".*toy_000.csv:17: \[position\] column 'pos_y' is empty but other \[position\] columns are not "
                  r"\(a quantity's columns are logged together\)"),
])
def test_a_bad_cell_names_its_line(good, column, value, match):
    csv, cmap = good
    _cell(csv, 17, column, value)
    _expect(csv, cmap, match)


def test_a_row_with_the_wrong_width_names_its_line(good):
    csv, cmap = good
    _edit_line(csv, 9, ",", ",,")
    _expect(csv, cmap, r".*toy_000.csv:9: expected 18 columns \(as the header\), found 19")


def test_skip_bad_rows_lists_them(good):
    csv, cmap = good
    _cell(csv, 17, "vel_y", "x")
    _cell(csv, 30, "gyro_x", "inf")
    parts, report = csv_log.import_csv(csv, cmap, rate_hz=100.0, part_s=1.0, skip=True)
    assert [(os.path.basename(f), str(ln)) for f, ln, _ in report.skipped] == [("toy_000.csv", "17"),
                                                                             ("toy_000.csv", "30: [rates]")]
    assert "skipped rows: 2" in report.summary() and parts.num_parts == 3


@pytest.mark.parametrize("edit, match", [
    (lambda t: t.replace('unit = "m/s"', 'unit = "furlong/s"'),
     r".*map.toml: \[velocity\] unit 'furlong/s' is not one of m/s, cm/s, mm/s, ft/s, km/h, kn, mph"),
    (lambda t: t.replace('frame = "body"', 'frame = "FLU"'),
     r".*map.toml: \[rates\] frame 'FLU' is not one of body, NED, ENU"),
    (lambda t: t.replace("[velocity]", "[velocty]"), r".*map.toml: unknown section or key 'velocty' .*"),
    (lambda t: t.replace('columns = ["vel_x"', 'colums = ["vel_x"'),
     r".*map.toml: \[velocity\] unknown key 'colums' .*"),
    (lambda t: t.replace('"vel_x", ', ""), r".*map.toml: \[velocity\] 'columns' must be a list of 3 column names, .*"),
    (lambda t: t.replace('order = "wxyz"', 'order = "wzyx"'),
     r".*map.toml: \[attitude\] order 'wzyx' is not one of .*"),
    (lambda t: t.replace('order = "wxyz"', 'order = "wxyz"\neuler = ["a", "b", "c"]'),
     r".*map.toml: \[attitude\] needs exactly one of 'quaternion' \(4 columns\) and 'euler' .*"),
    (lambda t: t.split("[controls]")[0], r".*map.toml: missing section \[controls\] .*"),
    (lambda t: t.replace('column = "time_s"', 'column = "time_s'), r".*map.toml: invalid TOML: .*\(at line 3, .*\)"),
])
def test_a_bad_column_map_names_the_map_and_section(good, edit, match):
    csv, cmap = good
    cmap.write_text(edit(cmap.read_text()))
    _expect(csv, cmap, match)


def test_a_column_missing_from_the_header(good):
    csv, cmap = good
    cmap.write_text(cmap.read_text().replace('"gyro_y"', '"gyro_Y"'))
    _expect(csv, cmap, r".*toy_000.csv:1: column 'gyro_Y' \(\[rates\] in .*map.toml\) is not in the header "
                       r"\(time_s, pos_x, .*")


def test_missing_and_empty_files(good, tmp_path):
    csv, cmap = good
    _expect(tmp_path / "none.csv", cmap, r".*none.csv: no such file or directory")
    _expect(csv, tmp_path / "none.toml", r".*none.toml: missing column map")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "e.csv").write_text("")
    _expect(tmp_path / "empty", cmap, r".*e.csv:1: empty file \(no header row\)")
    (tmp_path / "head").mkdir()
    (tmp_path / "head" / "h.csv").write_text(csv.read_text().splitlines()[0] + "\n")
    _expect(tmp_path / "head", cmap, r".*h.csv:2: no data rows")
    _expect(tmp_path / "empty" / "e.txt", cmap, r".*e.txt: no such file or directory")
    (tmp_path / "none").mkdir()
    _expect(tmp_path / "none", cmap, r".*none: no CSV logs \(.csv files\) in this directory")


def test_a_flight_that_stays_at_rest_is_reported_and_skipped(toy_parts, tmp_path):
    cmap = write_flights(toy_parts, tmp_path, ks=(0,))
    rest = dataclasses.replace(toy_flight(toy_parts, 1, idle_s=3.0))
    n = int(3.0 * 100)
    cols, _ = csv_columns(dataclasses.replace(rest, **{k: getattr(rest, k)[:n] for k in "trqvwu"}))
    write_csv(tmp_path / "parked_001.csv", cols)
    parts, report = csv_log.import_csv(tmp_path, cmap, rate_hz=100.0, part_s=1.0)
    parked = next(f for f in report.flights if f.name == "parked_001")
    assert parked.parts == 0 and parked.no_part_reason.startswith("no valid row")
    assert {s.split("/")[0] for s in parts.source} == {"toy_000"}


def test_state_rate_and_its_domain(toy_parts, tmp_path):
    cmap = write_flights(toy_parts, tmp_path, ks=(0,))
    parts, _ = csv_log.import_csv(tmp_path, cmap, rate_hz=50.0, part_s=1.0, config=LogConfig(state_rate_hz=50.0))
    assert parts.rate_hz == 50.0 and parts.meta["anti_alias_delay_s"] == 0.0  # f̃ computed at 50 Hz directly
    with pytest.raises(csv_log.streams.HelijaxError, match=r"--state-rate must be a finite number of Hz > 0"):
        csv_log.import_csv(tmp_path, cmap, config=LogConfig(state_rate_hz=0.0))


def test_the_documented_column_map_is_valid():
    """The annotated example of data_specs/logs.md parses, and reads as it says."""
    text = (pathlib.Path(__file__).resolve().parents[1] / "data_specs" / "logs.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    cmap = csv_log.parse_map("logs.md", tomllib.loads(block))
    assert cmap.attitude_kind == "quaternion" and cmap.order == "wxyz" and cmap.velocity.frame == "NED"
    assert [n for n, _ in cmap.controls] == ["aileron", "elevator", "rudder", "collective"]
