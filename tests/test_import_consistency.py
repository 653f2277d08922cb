"""A log whose units or frames are mislabelled never imports silently (helijax.data.consistency).

One toy flight (Eq. 1 with a known f, tests/logwriters.py) is written once per unit and frame
variant; each test edits only the column map, so the CSV is exactly a good log's and every
refusal below is the map's mislabel, named with its cause and the residual the fix would give.
"""

import dataclasses
import json
import os
import re

import numpy as np
import pytest
from logwriters import csv_columns, toy_flight, write_csv

from helijax import cli
from helijax.data import consistency, csv_log
from helijax.data.streams import LogFormatError

from helpers import tree_digest

QUICK = dict(rate_hz=100.0, part_s=1.0)
# variant name -> the logwriters variant the CSV is written in
VARIANTS = {"ned": {}, "euler-deg": dict(angle="euler", angle_unit="deg", rate_unit="deg/s"),
            "euler-rad": dict(angle="euler"), "ft": dict(length_unit="ft"), "body": dict(velocity="body"),
            "enu": dict(world="ENU", velocity="ENU")}


@pytest.fixture(scope="module")
def logs(toy_parts, tmp_path_factory):
    """variant -> (directory holding toy_000.csv, the good map's text)."""
    out = {}
    for name, variant in VARIANTS.items():
        d = tmp_path_factory.mktemp(name)
        cols, toml = csv_columns(toy_flight(toy_parts, 0, idle_s=1.0), **variant)
        write_csv(d / "toy_000.csv", cols)
        out[name] = (d, toml)
    return out


def _section(toml: str, section: str, old: str, new: str) -> str:
    """The map with ``old`` -> ``new`` inside ``[section]`` only."""
    head, rest = toml.split(f"[{section}]\n", 1)
    body, sep, tail = rest.partition("\n\n")
    assert old in body, (section, old, body)
    return f"{head}[{section}]\n{body.replace(old, new, 1)}{sep}{tail}"


# (variant, section, what the good map says, the mislabel, a regex of the one line)
MISLABELS = [
    # time: each direction of the family
    ("ned", "time", 'unit = "s"', 'unit = "ms"', r"\[time\] .* spans only 4\.99 ms: looks like s labelled ms"),
    ("ned", "time", 'unit = "s"', 'unit = "us"', r"\[time\] .* looks like s labelled us"),
    ("ned", "time", 'unit = "s"', 'unit = "ns"', r"\[time\] .* looks like s labelled ns"),
    # length and speed: metric prefixes, imperial, km/h and knots
    ("ned", "position", 'unit = "m"', 'unit = "ft"', r"\[position\] looks like m labelled ft .*residual 2\.28"),
    ("ft", "position", 'unit = "ft"', 'unit = "m"', r"\[position\] looks like ft labelled m"),
    ("ned", "position", 'unit = "m"', 'unit = "mm"', r"\[position\] looks like m labelled mm"),
    ("ned", "position", 'unit = "m"', 'unit = "cm"', r"\[position\] looks like m labelled cm"),
    ("ned", "velocity", 'unit = "m/s"', 'unit = "ft/s"', r"\[velocity\] looks like m/s labelled ft/s"),
    ("ned", "velocity", 'unit = "m/s"', 'unit = "km/h"', r"\[velocity\] looks like m/s labelled km/h"),
    ("ned", "velocity", 'unit = "m/s"', 'unit = "kn"', r"\[velocity\] looks like m/s labelled kn"),
    ("ned", "velocity", 'unit = "m/s"', 'unit = "mph"', r"\[velocity\] looks like m/s labelled mph"),
    ("ft", "velocity", 'unit = "ft/s"', 'unit = "m/s"', r"\[velocity\] looks like ft/s labelled m/s"),
    # angles: an Euler attitude and the rates, each way
    ("euler-rad", "attitude", 'unit = "rad"', 'unit = "deg"', r"\[attitude\] looks like rad labelled deg"),
    ("euler-deg", "attitude", 'unit = "deg"', 'unit = "rad"',
     r"\[attitude\] looks like deg labelled rad \(q̇ against ω: residual 0\.995; read so it would be 0\.00178\)"),
    ("ned", "rates", 'unit = "rad/s"', 'unit = "deg/s"', r"\[rates\] looks like rad/s labelled deg/s"),
    ("euler-deg", "rates", 'unit = "deg/s"', 'unit = "rad/s"', r"\[rates\] looks like deg/s labelled rad/s"),
    ("ned", "attitude", 'order = "wxyz"', 'order = "xyzw"', r"\[attitude\] looks like order wxyz labelled order xyzw"),
    # frames: world/body and NED/ENU of velocity, position and rates
    ("ned", "velocity", 'frame = "NED"', 'frame = "ENU"', r"\[velocity\] looks like frame NED labelled frame ENU"),
    ("enu", "velocity", 'frame = "ENU"', 'frame = "NED"', r"\[velocity\] looks like frame ENU labelled frame NED"),
    ("ned", "velocity", 'frame = "NED"', 'frame = "body"', r"\[velocity\] looks like world-frame v labelled body"),
    ("body", "velocity", 'frame = "body"', 'frame = "NED"', r"\[velocity\] looks like body-frame v labelled world"),
    ("ned", "position", 'frame = "NED"', 'frame = "ENU"', r"\[position\] looks like frame NED labelled frame ENU"),
    ("ned", "rates", 'frame = "body"', 'frame = "NED"', r"\[rates\] looks like body-frame w labelled world"),
]


def _ids(m):
    return f"{m[0]}:{m[1]}:{m[3].split('= ')[1]}"


@pytest.mark.parametrize("mislabel", MISLABELS, ids=[_ids(m) for m in MISLABELS])
def test_each_mislabel_is_one_line_naming_cause_and_fix(logs, tmp_path, mislabel):
    variant, section, good, bad, pattern = mislabel
    d, toml = logs[variant]
    (tmp_path / "map.toml").write_text(_section(toml, section, good, bad))
    with pytest.raises(LogFormatError) as e:
        csv_log.import_csv(d / "toy_000.csv", tmp_path / "map.toml", **QUICK)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(d / "toy_000.csv")), msg
    assert re.search(pattern, msg), msg


def test_good_variants_pass_with_small_residuals(logs, tmp_path):
    """The thresholds leave room: a good log's residuals are far below them and its scales are 1."""
    for variant, (d, toml) in logs.items():
        (tmp_path / "map.toml").write_text(toml)
        _, report = csv_log.import_csv(d / "toy_000.csv", tmp_path / "map.toml", **QUICK)
        ev = report.flights[0].evidence
        assert ev["v_residual"] < 1e-3 and ev["w_residual"] < 1e-2, (variant, ev)
        assert abs(ev["v_scale"] - 1) < 1e-3 and abs(ev["w_scale"] - 1) < 1e-2, (variant, ev)
        assert not report.flights[0].inconsistent and not report.flights[0].warnings


def test_slow_position_and_attitude_streams_are_no_false_alarm(toy_parts, tmp_path):
    """r and q at 10 Hz against v and ω at 100 Hz: the interpolation is not read as a mislabel."""
    cols, toml = csv_columns(toy_flight(toy_parts, 3, idle_s=1.0))
    write_csv(tmp_path / "toy_003.csv", cols, every={"pos_": 10, "q_": 10})
    (tmp_path / "map.toml").write_text(toml)
    _, report = csv_log.import_csv(tmp_path / "toy_003.csv", tmp_path / "map.toml", **QUICK)
    ev = report.flights[0].evidence
    assert ev["v_residual"] < 0.02 and ev["w_residual"] < 0.05 and abs(ev["w_scale"] - 1) < 0.03, ev


def _cli(*argv) -> int:
    try:
        return cli.main(["import-log", "--format", "csv", *map(str, argv)])
    except SystemExit as e:
        return int(e.code)


def test_cli_refuses_writes_nothing_and_accept_records_it(logs, tmp_path, capsys):
    d, toml = logs["euler-deg"]
    (tmp_path / "map.toml").write_text(_section(toml, "attitude", 'unit = "deg"', 'unit = "rad"'))
    os.makedirs(tmp_path / "ds")
    (tmp_path / "ds" / "mine.txt").write_text("a user's file")  # not a dataset: refused before any work
    argv = [d / "toy_000.csv", "--columns", tmp_path / "map.toml", "--rate", "100", "--part-seconds", "1"]
    before = tree_digest(tmp_path)
    assert _cli(*argv, "--out", tmp_path / "new") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "[attitude] looks like deg labelled rad" in err
    assert "--accept-inconsistent" in err and tree_digest(tmp_path) == before
    assert _cli(*argv, "--out", tmp_path / "new", "--accept-inconsistent") == 0
    meta = json.loads((tmp_path / "new" / "dataset.json").read_text())
    assert "looks like deg labelled rad" in meta["meta"]["import_report"]["flights"][0]["inconsistent"][0]
    assert meta["meta"]["config"]["accept_inconsistent"] is True


def test_frames_auto_never_chooses_a_frame_that_does_not_fit(logs, tmp_path, capsys):
    """NED velocity labelled ENU: body axes fit better than the labelled world axes, but not well; auto refuses."""
    d, toml = logs["ned"]
    (tmp_path / "map.toml").write_text(_section(toml, "velocity", 'frame = "NED"', 'frame = "ENU"'))
    rc = _cli(d / "toy_000.csv", "--columns", tmp_path / "map.toml", "--rate", "100", "--part-seconds", "1",
              "--frames", "auto", "--out", tmp_path / "ds")
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and not (tmp_path / "ds").exists()
    assert "[velocity] looks like frame NED labelled frame ENU" in err and "--frames auto" not in err


@pytest.mark.parametrize("case", ["header", "section", "two-sections"])
def test_ambiguous_columns_are_refused(logs, tmp_path, case):
    d, toml = logs["ned"]
    csv = (d / "toy_000.csv").read_text()
    if case == "header":  # a second vel_x column: which one does the map mean?
        lines = csv.splitlines()
        lines = [f"{ln},vel_x" if i == 0 else f"{ln},{ln.split(',')[1]}" for i, ln in enumerate(lines)]
        (tmp_path / "toy_000.csv").write_text("\n".join(lines) + "\n")
        want = r"toy_000.csv:1: column 'vel_x' appears twice in the header"
    else:
        (tmp_path / "toy_000.csv").write_text(csv)
        if case == "section":
            toml = toml.replace('["vel_x", "vel_y", "vel_z"]', '["vel_x", "vel_x", "vel_z"]')
            want = r"\[velocity\] names column 'vel_x' twice"
        else:
            toml = toml.replace('["gyro_x", "gyro_y", "gyro_z"]', '["vel_x", "gyro_y", "gyro_z"]')
            want = r"\[rates\] names column 'vel_x' and so does \[velocity\]"
    (tmp_path / "map.toml").write_text(toml)
    with pytest.raises(LogFormatError, match=want) as e:
        csv_log.import_csv(tmp_path / "toy_000.csv", tmp_path / "map.toml", **QUICK)
    assert "\n" not in str(e.value)


def test_without_unit_labels_the_factor_is_named():
    """A front end that labels no units (DataFlash, ULog, Stanford) still gets the factor and its likely unit."""
    rng = np.random.default_rng(0)
    v = rng.normal(size=(500, 3)) * 3
    kin = consistency.Kinematics(r_dot=v * 0.3048, v_world={"world": v, "body": v[:, ::-1]},
                                 w_q=v, w_body={"body": v, "world": v})
    lim = consistency.Limits(0.2, 0.05, 0.05, {"v": "--vf", "w": "--wf"})
    found = consistency.check(kin, "world", "body", {}, {}, lim, None, {})
    assert len(found) == 1 and "disagree by a factor 0.3048 (ft vs m): a unit error" in found[0].message


def _small_rates(k_true: float, noise: float, degrees: bool = False):
    """Kinematics of a hovering log: ω about 0.01 rad/s, q̇'s rates ``k_true`` ω with ``noise`` rad/s added."""
    rng = np.random.default_rng(1)
    w = rng.normal(size=(2000, 3)) * 0.01
    w_q = k_true * w + rng.normal(size=w.shape) * noise
    w_log = np.degrees(w) if degrees else w
    v = rng.normal(size=(2000, 3))
    return consistency.Kinematics(r_dot=v, v_world={"world": v, "body": v}, w_q=w_q,
                                  w_body={"body": w_log, "world": w_log})


def test_a_consistent_log_with_small_rates_is_no_unit_error():
    """A factor off 1 that barely lowers the residual (PX4's simulator: 0.81, 0.012 -> 0.011) is not evidence."""
    lim = consistency.Limits(0.2, 0.08, 0.05, {"v": "--vf", "w": "--wf"})
    evidence = {}
    assert consistency.check(_small_rates(0.81, 0.01), "world", "body", {}, {}, lim, None, evidence) == []
    k, res = evidence["w_scale"], evidence["w_residual"]
    assert abs(k - 0.81) < 0.05 and res < 0.2, evidence  # the factor is far off 1, and still no refusal


def test_small_rates_in_degrees_labelled_radians_are_refused():
    lim = consistency.Limits(0.2, 0.08, 0.05, {"v": "--vf", "w": "--wf"})
    found = consistency.check(_small_rates(1.0, 0.002, degrees=True), "world", "body", {}, {}, lim, None, {})
    assert len(found) == 1 and "disagree by a factor 0.01745 (deg vs rad): a unit error" in found[0].message, found
    # as noisy as the consistent log above: still refused, as a fit at no scale
    found = consistency.check(_small_rates(1.0, 0.01, degrees=True), "world", "body", {}, {}, lim, None, {})
    assert len(found) == 1 and "q̇ against ω fit neither in body (residual 4.3" in found[0].message, found


def test_an_unknown_factor_that_halves_the_residual_is_a_unit_error():
    rng = np.random.default_rng(2)
    w = rng.normal(size=(2000, 3))
    kin = consistency.Kinematics(r_dot=w, v_world={"world": w, "body": w}, w_q=0.7 * w + 0.001 * w[::-1],
                                 w_body={"body": w, "world": w})
    lim = consistency.Limits(0.5, 0.08, 0.05, {"v": "--vf", "w": "--wf"})
    found = consistency.check(kin, "world", "body", {}, {}, lim, None, {})
    assert len(found) == 1 and "[attitude]/[rates] disagree by a factor 0.7: a unit error" in found[0].message, found


def test_an_estimate_at_rest_most_of_the_time_is_no_unit_or_frame_error():
    """ArduCopter 3.3's passenger EKF1 sits still for most of a flight (erlerobot/logs pxf/copter/7-9-2014/12.BIN):
    ṙ = v = 0 on most rows makes the residual 0, and a fit of the few moving rows at a factor 1.23 cut "0 to 0"."""
    rng = np.random.default_rng(3)
    v = np.zeros((2000, 3))
    v[:600] = rng.normal(size=(600, 3))
    kin = consistency.Kinematics(r_dot=1.23 * v, v_world={"world": v, "body": v[:, ::-1]}, w_q=v,
                                 w_body={"body": v, "world": v})
    lim = consistency.Limits(0.2, 0.08, 0.05, {"v": "--vf", "w": "--wf"})
    evidence = {}
    assert consistency.check(kin, "world", "body", {}, {}, lim, None, evidence) == []
    assert evidence["v_residual"] == 0.0 and evidence["v_scale"] == pytest.approx(1.23), evidence
    # nor a known ratio (7-9-2014/16.BIN fits best at 0.468, near mph vs m/s, 0.447)
    kin = dataclasses.replace(kin, r_dot=0.468 * v)
    assert consistency.check(kin, "world", "body", {}, {}, lim, None, evidence) == []
