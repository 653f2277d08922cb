"""`helijax import-log`: each format end to end, --out and --overwrite, flags checked by name, one-line errors."""

import json
import os
import re

import numpy as np
import pytest
from logwriters import csv_columns, toy_flight, ulog_data, write_csv, write_dataflash, write_ulog

from helijax import cli
from helijax.data import load_dataset

from helpers import tree_digest


@pytest.fixture(scope="module")
def logs(toy_parts, tmp_path_factory):
    """One toy flight (2 s idle first) in each format: ``{format: (src, extra argv)}``."""
    root = tmp_path_factory.mktemp("logs")
    fl = toy_flight(toy_parts, 0, idle_s=2.0)
    cols, toml = csv_columns(fl)
    (root / "csv").mkdir()
    write_csv(root / "csv" / "toy_000.csv", cols)
    (root / "map.toml").write_text(toml)
    write_dataflash(root / "toy_000.bin", fl)
    write_ulog(root / "toy_000.ulg", ulog_data(fl))
    return {"csv": (root / "csv", ["--columns", str(root / "map.toml")]), "dataflash": (root / "toy_000.bin", []),
            "ulog": (root / "toy_000.ulg", [])}


QUICK = ["--rate", "100", "--part-seconds", "1"]


@pytest.fixture(scope="module")
def existing(logs, tmp_path_factory):
    """A dataset already imported (which a rejected command must leave as it is)."""
    root = tmp_path_factory.mktemp("existing")
    assert _run("ulog", logs["ulog"][0], root / "ds", *QUICK) == 0
    return root


def _run(fmt, src, out, *argv):
    return cli.main(["import-log", "--format", fmt, str(src), "--out", str(out), *argv])


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err.strip()


@pytest.mark.parametrize("fmt, controls", [("csv", ["aileron", "elevator", "rudder", "collective"]),
                                           ("dataflash", ["roll", "pitch", "yaw", "collective"]),
                                           ("ulog", ["roll", "pitch", "yaw", "throttle"])])
def test_each_format_imports_and_summarises(logs, tmp_path, capsys, fmt, controls):
    src, extra = logs[fmt]
    assert _run(fmt, src, tmp_path / "ds", *QUICK, *extra) == 0
    text = capsys.readouterr().out
    assert "flights: 1" in text and "parts: 3 of 1 s at 100 Hz" in text and "frame evidence" in text
    assert f"controls {', '.join(controls)}" in text and "read q (" in text
    parts = load_dataset(tmp_path / "ds")
    assert parts.num_parts == 3 and list(parts.control_names) == controls
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert meta["control_names"] == controls and meta["meta"]["format"] == fmt
    assert meta["meta"]["import_report"]["flights"][0]["mapping"]["q"]


def test_an_error_is_one_line_exit_2_and_writes_nothing(logs, tmp_path, capsys):
    src, extra = logs["csv"]
    bad = tmp_path / "bad"
    bad.mkdir()
    lines = (src / "toy_000.csv").read_text().splitlines()
    lines[9] = lines[9].replace(",", ",x", 1)
    (bad / "toy_000.csv").write_text("\n".join(lines) + "\n")
    assert _run("csv", bad, tmp_path / "out", *extra) == 2
    assert re.search(r"bad/toy_000.csv:10: non-numeric cell 'x.*' in column 'pos_x'$", _one_line_error(capsys))
    assert not (tmp_path / "out").exists() and sorted(os.listdir(tmp_path)) == ["bad"]


def test_out_is_checked_before_any_work_and_replaced_only_with_overwrite(logs, tmp_path, capsys):
    src, extra = logs["ulog"]
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "mine.txt").write_text("keep me")
    # the target is refused before the (missing) log is even looked at
    assert _run("ulog", tmp_path / "missing.ulg", tmp_path / "notes") == 2
    assert "notes: exists and is not a helijax output" in _one_line_error(capsys)
    assert (tmp_path / "notes" / "mine.txt").read_text() == "keep me"
    assert _run("ulog", src, tmp_path / "ds", *QUICK) == 0
    before = tree_digest(tmp_path / "ds")
    assert _run("ulog", src, tmp_path / "ds", *QUICK) == 2
    assert "already holds a helijax dataset; pass --overwrite to replace it" in _one_line_error(capsys)
    assert tree_digest(tmp_path / "ds") == before
    assert _run("ulog", src, tmp_path / "ds", "--rate", "100", "--part-seconds", "0.5", "--overwrite") == 0
    assert load_dataset(tmp_path / "ds").num_parts == 7


@pytest.mark.parametrize("fmt, argv, match", [
    ("ulog", ["--rate", "0"], r"--rate must be a finite number of Hz > 0, got 0.0"),
    ("ulog", ["--rate", "30"], r"--rate must be a whole divisor of the 100 Hz state rate \(Hz\), got 30.0"),
    ("ulog", ["--state-rate", "0"], r"--state-rate must be a finite number of Hz > 0, got 0.0"),
    ("ulog", ["--state-rate", "nan"], r"--state-rate must be a finite number of Hz > 0, got nan"),
    ("ulog", ["--state-rate", "200", "--rate", "80"],
     r"--rate must be a whole divisor of the 200 Hz state rate \(Hz\), got 80.0"),
    ("ulog", ["--gap-factor", "1"], r"--gap-factor must be a finite number > 1, got 1.0"),
    ("ulog", ["--gap-factor", "inf"], r"--gap-factor must be a finite number > 1, got inf"),
    ("csv", ["--part-seconds", "nan"], r"--part-seconds must be a finite number of seconds > 0, got nan"),
    ("csv", ["--part-seconds", "0.011"], r"--part-seconds must be a whole number of samples at 50 Hz \(s\), got 0.011"),
    ("dataflash", ["--min-part-seconds", "-1"],
     r"--min-part-seconds must be a finite number of seconds >= 0, got -1.0"),
    ("dataflash", ["--idle-seconds", "inf", "--start", "ground"],
     r"--idle-seconds must be a finite number >= 0, got inf"),
    ("dataflash", ["--idle-seconds", "5"], r"--idle-seconds applies to --start ground only \(got --start auto\)"),
    ("dataflash", ["--ekf-core", "-1"], r"--ekf-core must be an integer in \[0, 255\], got -1"),
    ("ulog", ["--ekf-core", "1"], r"--ekf-core applies to --format dataflash only \(got --format ulog\)"),
    ("dataflash", ["--controls", "manual"], r"--controls applies to --format ulog only \(got --format dataflash\)"),
    ("ulog", ["--columns", "m.toml"], r"--columns applies to --format csv only \(got --format ulog\)"),
    ("csv", ["--no-map"], r"--format csv needs --columns MAP.toml \(the column map; data_specs/logs.md\)"),
])
def test_flags_outside_their_domain_are_named_and_nothing_changes(logs, existing, capsys, fmt, argv, match):
    src, extra = logs[fmt]
    before = tree_digest(existing)
    if argv == ["--no-map"]:
        argv, extra = [], []
    assert _run(fmt, src, existing / "ds", "--overwrite", *extra, *argv) == 2
    err = _one_line_error(capsys)
    assert re.fullmatch(rf"helijax import-log: error: {match}", err), err
    assert tree_digest(existing) == before  # the dataset at --out untouched, even with --overwrite


def test_a_flag_that_is_not_a_number(logs, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        _run("ulog", logs["ulog"][0], tmp_path / "ds", "--ekf-core", "one")
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "argument --ekf-core: invalid int value: 'one'" in err
    assert not (tmp_path / "ds").exists()


def test_frames_auto_follows_the_evidence(toy_parts, tmp_path, capsys):
    fl = toy_flight(toy_parts, 5)
    cols, toml = csv_columns(fl, velocity="body")
    write_csv(tmp_path / "toy_005.csv", cols)
    (tmp_path / "map.toml").write_text(toml.replace('frame = "body"\n\n[rates]', 'frame = "NED"\n\n[rates]'))
    argv = ["--columns", str(tmp_path / "map.toml"), *QUICK]
    assert _run("csv", tmp_path / "toy_005.csv", tmp_path / "a", *argv) == 2  # the map says NED; the data disagree
    err = capsys.readouterr().err
    assert "[velocity] looks like body-frame v labelled world" in err and "--frames auto to use body" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "a").exists()
    assert _run("csv", tmp_path / "toy_005.csv", tmp_path / "b", *argv, "--frames", "auto") == 0
    parts = load_dataset(tmp_path / "b")
    idx = np.round(parts.t[0] * 100).astype(int)
    np.testing.assert_allclose(parts.v[0], toy_parts.v[5, idx], atol=1e-5)


def _corrupt(data: bytes, rng, kind: int) -> bytes:
    """A damaged copy of a log: bytes flipped, cut short, a chunk lost, or junk inserted."""
    data = bytearray(data)
    at = int(rng.integers(0, len(data)))
    if kind == 0:
        for i in rng.integers(0, len(data), 5):
            data[i] = int(rng.integers(0, 256))
    elif kind == 1:
        data = data[:at]
    elif kind == 2:
        data = data[:at] + data[at + int(rng.integers(1, 200)):]
    else:
        data = data[:at] + rng.integers(0, 256, int(rng.integers(1, 50))).astype(np.uint8).tobytes() + data[at:]
    return bytes(data)


@pytest.mark.parametrize("fmt", ["csv", "dataflash", "ulog"])
def test_damaged_logs_never_give_a_traceback(logs, tmp_path, capfd, fmt):
    """Whatever the damage, import-log succeeds or says one line (at the file descriptors: no parser noise)."""
    src, extra = logs[fmt]
    path = src / "toy_000.csv" if fmt == "csv" else src
    rng = np.random.default_rng(14)
    for trial in range(16):
        bad = tmp_path / f"bad{path.suffix}"
        bad.write_bytes(_corrupt(path.read_bytes(), rng, trial % 4))
        rc = _run(fmt, bad, tmp_path / f"out{trial}", *QUICK, *extra)
        out, err = capfd.readouterr()
        assert rc in (0, 2) and "Traceback" not in err + out
        if rc == 2:
            assert err.count("\n") == 1 and err.startswith("helijax import-log: error: "), err
            assert not (tmp_path / f"out{trial}").exists()
