"""Real ArduPilot DataFlash logs (tests/data/ardupilot, see its README): what each gives, to the byte and second.

Both are fragments of real logs, the newer message set (ArduCopter 4.6.2, EKF3: XKF1, XKQ) and the older
(ArduPlane 3.8.2, EKF2: NKF1, ATT, IMU): neither holds a flight, and each must say why in one line.
"""

import os

import pytest

from helijax import cli
from helijax.data import dataflash
from helijax.data.streams import LogFormatError

DATA = os.path.join(os.path.dirname(__file__), "data", "ardupilot")
COPTER = os.path.join(DATA, "copter-4.6.2-fragment.bin")
PLANE = os.path.join(DATA, "plane-3.8.2-fragment.bin")


def _error(path, **kwargs) -> str:
    with pytest.raises(LogFormatError) as e:
        dataflash.import_dataflash(path, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    return msg.removeprefix(f"{path}: ")


def test_the_messages_of_arducopter_4_6():
    log = dataflash.open_log(COPTER, skip=True)
    counts = {n: int(log.offsets[n].size) for n in ("XKF1", "XKQ", "ATT", "RATE", "IMU", "RCIN", "GPS", "PARM")}
    assert counts == {"XKF1": 10, "XKQ": 9, "ATT": 5, "RATE": 5, "IMU": 20, "RCIN": 4, "GPS": 2, "PARM": 1077}
    params, _ = dataflash.parameters(log)
    assert params["AHRS_EKF_TYPE"] == 3 and dataflash.passenger_note(params, "XKF1") == ""
    assert dataflash.events(log) is None and log.formats["XKF1"].columns[:2] == ["TimeUS", "C"]


# Each fragment: its one line as read, and with --skip-bad-rows. pymavlink's test.BIN (the plane) was refused with
# --skip-bad-rows as inconsistent (ṙ against v) before issue 36.
FRAGMENTS = {
    "copter-4.6.2": (COPTER, "byte 81918: 2 bytes after the last message are not a DataFlash message (pass "
                     "--skip-bad-rows to leave it out; it is then listed in the report)",
                     "the state data cover only 0.41 s (r XKF1[C=0] 140.19-140.59 s, q XKQ[C=0] 140.19-140.59 s, v "
                     "XKF1[C=0] 140.19-140.59 s, w RATE 140.18-140.59 s), less than the shortest part, 3 s "
                     "(--min-part-seconds): the log holds no flight long enough"),
    "plane-3.8.2": (PLANE, "byte 65512: the last message (AHR2, 45 bytes) is cut off after 24 bytes (truncated log) "
                    "(pass --skip-bad-rows to leave it out; it is then listed in the report)",
                    "the state data cover only 0.76 s (r NKF1 81.80-82.77 s, q ATT 81.80-82.77 s, v NKF1 "
                    "81.80-82.77 s, w IMU 81.79-82.77 s), less than the shortest part, 3 s (--min-part-seconds): the "
                    "log holds no flight long enough"),
}


@pytest.mark.parametrize("name", sorted(FRAGMENTS))
def test_a_fragment_names_its_bad_bytes_then_says_it_is_too_short(name):
    path, as_read, skipped = FRAGMENTS[name]
    assert _error(path) == as_read
    assert _error(path, skip=True) == skipped


def test_the_command_line_prints_only_that_line(tmp_path, capsys):
    argv = ["import-log", "--format", "dataflash", PLANE, "--out", str(tmp_path / "ds"), "--skip-bad-rows"]
    assert cli.main(argv) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the state data cover only 0.76 s" in err, err
    assert not (tmp_path / "ds").exists()
