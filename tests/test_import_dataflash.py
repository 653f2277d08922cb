"""Tests of the ArduPilot DataFlash front end: round trips, the RC mapping, message choices, bad logs.

Logs are written from toy flights by tests/logwriters.py (FMT, PARM, then ATT or XKQ, XKF1, RATE, RCIN).
RCIN carries integer PWM, so the known sticks are put on the PWM grid first (1/400 per µs at the default
calibration): the imported sticks must then be the written ones exactly.
"""

import dataclasses
import os
import re

import numpy as np
import pytest
from logwriters import DF_FORMATS, DataFlashWriter, round_trip_errors, toy_flight, write_dataflash

from helijax.data import dataflash
from helijax.data.dataflash import DataFlashOptions
from helijax.data.streams import LogFormatError

IDLE_S = 2.0


@pytest.fixture(scope="module")
def pwm_u(toy_parts):
    """The toy sticks on the PWM grid of the default calibration (1100/1500/1900 µs): k / 400."""
    return np.round(np.asarray(toy_parts.u, np.float64) * 400.0) / 400.0


def flight(toy, pwm_u, k, idle_s=IDLE_S):
    fl = toy_flight(toy, k, idle_s=idle_s)
    m = int(round(idle_s * 100))
    u = np.concatenate([np.repeat(pwm_u[k, :1], m, axis=0), pwm_u[k]])
    return dataclasses.replace(fl, u=u)


def write_flights(toy, pwm_u, root, ks=(0, 1, 2), **kwargs):
    os.makedirs(root, exist_ok=True)
    for k in ks:
        write_dataflash(os.path.join(root, f"toy_{k:03d}.bin"), flight(toy, pwm_u, k), **kwargs)
    return root


def _import(src, **kwargs):
    return dataflash.import_dataflash(src, rate_hz=100.0, part_s=1.0, **kwargs)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("attitude", ["XKQ", "ATT"])
def test_round_trip_recovers_v_w_u_and_f(toy_parts, pwm_u, tmp_path, attitude):
    write_flights(toy_parts, pwm_u, tmp_path, attitude=attitude)
    parts, report = _import(tmp_path)
    assert parts.num_parts == 9 and parts.control_names == ("roll", "pitch", "yaw", "collective")
    err = round_trip_errors(parts, toy_parts, IDLE_S, u_true=pwm_u)
    assert max(err["v"], err["w"], err["u"]) < 1e-5, err
    assert err["f_obs"] < 2e-3 and np.all(err["f_true_rms"] < 0.02), err  # the Stanford round trip's tolerances
    flight0 = report.flights[0]
    assert flight0.mapping["q"].startswith(f"{attitude}{'[C=0].Q1..Q4' if attitude == 'XKQ' else '.Roll'}")
    assert flight0.mapping["v"] == "XKF1[C=0].VN, VE, VD [m/s], NED" and (flight0.velocity_frame,
                                                                         flight0.rate_frame) == ("world", "body")
    assert not any(f.warnings for f in report.flights) and flight0.dropped_s["start"] >= IDLE_S


def test_the_rc_mapping_follows_rcmap_and_the_calibration(toy_parts, pwm_u, tmp_path):
    params = {"RC2_REVERSED": 1.0, "RC1_TRIM": 1520.0, "RC4_MIN": 1000.0, "RC4_MAX": 2000.0}
    fl = flight(toy_parts, pwm_u, 0)
    write_dataflash(tmp_path / "toy_000.bin", fl, rcmap=(2, 1, 4, 3), params=params)  # roll, pitch, throttle, yaw
    parts, report = _import(tmp_path)
    log = dataflash.open_log(tmp_path / "toy_000.bin")
    t, got, _, _ = dataflash.messages(log, "RCIN", ["C1", "C2", "C3", "C4"])
    # ArduPilot's normalisation, written out here: angle channels about trim, the throttle channel over min..max
    expect = np.stack([-(got["C2"] - 1500) / 400,  # roll on C2, reversed
                       np.where(got["C1"] >= 1520, (got["C1"] - 1520) / 380, (got["C1"] - 1520) / 420),  # pitch
                       (got["C3"] - 1500) / 400,  # yaw on C3
                       2 * (got["C4"] - 1000) / 1000 - 1], axis=1)  # collective on C4, 1000..2000 µs
    for p in range(parts.num_parts):
        row = np.round(parts.t[p] * 100).astype(int)
        np.testing.assert_allclose(parts.u[p], np.clip(expect[row], -1, 1), atol=1e-6)
        np.testing.assert_allclose(parts.u[p], fl.u[row], atol=1.01 / 380)  # within a PWM step of the truth
    m = report.flights[0].mapping
    assert m["u.roll"].startswith("RCIN.C2 (RCMAP_ROLL 2), angle stick, PWM min/trim/max 1100/1500/1900, reversed")
    assert m["u.collective"].startswith("RCIN.C4 (RCMAP_THROTTLE 4), range stick, PWM min/trim/max 1000/1500/2000")
    assert "defaults: RC4_TRIM, RC4_REVERSED" in m["u.collective"]


def test_a_multirotor_log_names_throttle_and_defaults_are_reported(toy_parts, pwm_u, tmp_path):
    write_dataflash(tmp_path / "quad_001.bin", flight(toy_parts, pwm_u, 1), heli=False)
    parts, _ = _import(tmp_path)
    assert parts.control_names == ("roll", "pitch", "yaw", "throttle")
    write_dataflash(tmp_path / "quad_001.bin", flight(toy_parts, pwm_u, 1), write_params=False)
    parts, report = _import(tmp_path)
    assert any("no PARM messages" in w for w in report.flights[0].warnings)
    assert "RCMAP_ROLL 1 default" in report.flights[0].mapping["u.roll"]


def test_ekf_core_imu_rates_and_their_choices(toy_parts, pwm_u, tmp_path):
    write_flights(toy_parts, pwm_u, tmp_path, ks=(0,), cores=(0, 1), imu=True)
    parts, report = _import(tmp_path, options=DataFlashOptions(ekf_core=1, rates="IMU"))
    assert report.flights[0].mapping["r"].startswith("XKF1[C=1].PN")
    assert report.flights[0].mapping["w"].startswith("IMU[I=0].GyrX")
    assert round_trip_errors(parts, toy_parts, IDLE_S, u_true=pwm_u)["w"] < 1e-5
    with pytest.raises(LogFormatError, match=r"toy_000.bin: no XKF1 message with C = 2 \(the log has C = 0, 1\)$"):
        _import(tmp_path, options=DataFlashOptions(ekf_core=2))
    with pytest.raises(LogFormatError, match=r"--attitude must be one of auto, XKQ, NKQ, ATT, got 'EKF'"):
        _import(tmp_path, options=DataFlashOptions(attitude="EKF"))


def test_slower_messages_are_resampled_and_held(toy_parts, pwm_u, tmp_path):
    fl = flight(toy_parts, pwm_u, 2)
    write_dataflash(tmp_path / "toy_002.bin", fl, every={"RCIN": 20, "XKF1": 2})  # RCIN at 5 Hz, XKF1 at 50 Hz
    parts, report = _import(tmp_path)
    f = report.flights[0]
    assert f.inputs["u (RCIN)"]["rate_hz"] == 5.0 and f.inputs["r (XKF1[C=0])"]["rate_hz"] == 50.0
    assert f.mapping["controls held"] == "up to 0.3 s after each RCIN sample"  # 1.5 of its 0.2 s steps
    for p in range(parts.num_parts):
        row = np.round(parts.t[p] * 100).astype(int)
        np.testing.assert_allclose(parts.u[p], fl.u[row - row % 20], atol=1e-6)  # the last RCIN at or before t


# --------------------------------------------------------------------------- bad logs


@pytest.fixture
def good(toy_parts, pwm_u, tmp_path):
    return lambda **kw: write_dataflash(tmp_path / "toy_000.bin", flight(toy_parts, pwm_u, 0), **kw) or \
        tmp_path / "toy_000.bin"


def _expect(path, match, **kwargs):
    with pytest.raises(LogFormatError) as e:
        _import(path, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg and re.fullmatch(match, msg), msg


def test_a_truncated_log_names_the_byte_and_skip_lists_it(good):
    path = good(truncate=10)
    _expect(path, r".*toy_000.bin: byte \d+: the last message \(RCIN, 39 bytes\) is cut off after 29 bytes "
                  r"\(truncated log\) \(pass --skip-bad-rows .*\)")
    parts, report = _import(path, skip=True)
    assert parts.num_parts == 3 and len(report.skipped) == 1 and "truncated log" in report.skipped[0][2]
    assert "skipped rows: 1" in report.summary()


def test_bytes_that_are_not_messages(good, tmp_path):
    _expect(good(extra=b"\x00" * 5), r".*toy_000.bin: byte \d+: 5 bytes after the last message are not a .*")
    path = good()
    data = path.read_bytes()
    at = len(data) // 2
    at = data.index(bytes([0xA3, 0x95]), at)  # a message boundary in the middle
    path.write_bytes(data[:at] + b"junk" + data[at:])
    _expect(path, rf".*toy_000.bin: byte {at}: 4 bytes between two messages are not a DataFlash message "
                  r"\(corrupt log\).*")
    (tmp_path / "x.bin").write_bytes(b"not a log at all")
    _expect(tmp_path / "x.bin", r".*x.bin: byte 0: not a DataFlash log \(it does not start with a message header .*")
    (tmp_path / "x.bin").write_bytes(b"")
    _expect(tmp_path / "x.bin", r".*x.bin: empty file")


@pytest.mark.parametrize("omit, match", [
    ("XKF1", r".*toy_000.bin: no XKF1 or NKF1 message \(the EKF's NED position and velocity; .*\)"),
    ("RCIN", r".*toy_000.bin: no RCIN message \(the RC input, for the sticks\)"),
    ("RATE", r".*toy_000.bin: no RATE or IMU message \(the body rates\)"),
])
def test_a_missing_message_is_named(good, omit, match):
    _expect(good(omit=(omit,)), match)


def _nan_vn(name, cols):
    if name == "XKF1":
        cols["VN"] = np.array(cols["VN"], np.float64)
        cols["VN"][321] = np.nan
    return cols


def _time_back(name, cols):
    """RATE 400 gets the time of RATE 398 (the writer sorts by time: it is then the 399th, a duplicate)."""
    if name == "RATE":
        cols["TimeUS"] = np.array(cols["TimeUS"])
        cols["TimeUS"][400] = cols["TimeUS"][398]
    return cols


def test_bad_values_name_the_message(good):
    _expect(good(edit=_nan_vn), r".*toy_000.bin: XKF1 message 321 \(byte \d+\): NaN/inf in the values \[nan, .*\] "
                                  r"\(pass --skip-bad-rows to leave it out; it is then listed in the report\)")
    _expect(good(edit=_time_back), r".*toy_000.bin: RATE message 399 \(byte \d+\): duplicate timestamp 103.980000 s .*")
    parts, report = _import(good(edit=_time_back), skip=True)
    assert len(report.skipped) == 1 and report.skipped[0][1].startswith("RATE message 399 (byte ")
    assert report.flights[0].gaps == 1 and parts.num_parts == 2  # the skipped sample is a gap, not interpolated


def test_no_rc_signal_is_not_a_stick(good):
    def lost(name, cols):
        if name == "RCIN":
            cols["C3"] = np.array(cols["C3"])
            cols["C3"][300:360] = 0  # the receiver lost the signal for 0.6 s
        return cols

    parts, report = _import(good(edit=lost))
    f = report.flights[0]
    assert f.inputs["u (RCIN)"]["invalid"] == 60 and f.inputs["u (RCIN)"]["marked_invalid"] == 60
    assert f.segments == 2 and f.dropped_s["stale_controls"] == pytest.approx(0.5, abs=0.02)
    assert np.all(parts.u >= -1) and np.all(parts.u <= 1)


def test_a_parameter_that_changes_is_a_warning(good):
    path = good(params={"RC1_MIN": 1100.0})
    data = path.read_bytes()
    parm = DataFlashWriter().message("PARM", [0, b"RC1_MIN", 1000.0, 0.0])
    at = data.index(bytes([0xA3, 0x95, DF_FORMATS["XKQ"][0]]))  # before the first data message
    path.write_bytes(data[:at] + parm + data[at:])
    _, report = _import(path)
    assert any("PARM RC1_MIN changes during the log (1100 -> 1000)" in w for w in report.flights[0].warnings)


def test_rc_that_never_carries_a_signal_is_named(good):
    def dead(name, cols):
        if name == "RCIN":
            cols = {k: (v if k == "TimeUS" else np.zeros(len(v))) for k, v in cols.items()}
        return cols

    _expect(good(edit=dead), r".*toy_000.bin: RCIN never carries an RC signal: in all \d+ messages some mapped "
                             r"channel \(C1, C2, C3, C4\) is outside 800..2200 µs \(values seen: 0; 0 is no receiver "
                             r"signal\), so the log has no pilot's sticks")


def test_the_first_ekf_of_older_arducopter(toy_parts, pwm_u, tmp_path):
    """ArduPilot before 3.6 logged the EKF's position and velocity as EKF1 (no core field), its attitude in ATT."""
    write_flights(toy_parts, pwm_u, tmp_path, ks=(0,), attitude="ATT", ekf="EKF1")
    parts, report = _import(tmp_path)
    m = report.flights[0].mapping
    assert round_trip_errors(parts, toy_parts, IDLE_S, u_true=pwm_u)["v"] < 1e-5
    assert m["r"].startswith("EKF1.PN, PE, PD [m]") and m["q"].startswith("ATT.")


def test_a_message_written_twice_is_one_sample(good):
    """ArduCopter 3.3 sometimes writes an EKF1/ATT message twice, byte for byte: the copy is left out, named."""
    def twice(name, cols):
        if name in ("XKF1", "XKQ"):
            cols = {k: np.insert(np.asarray(v), [300, 301, 500], np.asarray(v)[[300, 301, 500]])
                    for k, v in cols.items()}
        return cols

    parts, report = _import(good(edit=twice))
    w = report.flights[0].warnings
    assert any("left out as byte-for-byte copies of the message before (written twice): " in x
               and "3 XKQ" in x and "3 XKF1" in x for x in w), w
    assert parts.num_parts == 3 and report.flights[0].gaps == 0 and not report.skipped


def test_a_position_that_never_moves_is_no_local_position(good):
    """EKF2 without GPS (constant-position mode) logs PN = PE = 0 throughout: no valid local position."""
    def no_gps(name, cols):
        if name == "XKF1":
            cols["PN"] = np.zeros(len(cols["PN"]))
            cols["PE"] = np.zeros(len(cols["PE"]))
        return cols

    _expect(good(edit=no_gps), r".*toy_000.bin: XKF1\[C=0\] PN, PE are 0, 0 m in all \d+ messages: the EKF never had "
                               r"a horizontal position \(no GPS or other position source; the log has no GPS "
                               r"message\), so the log has no valid local position")


# --------------------------------------------------------------------------- is there a flight? (EV events)

# The toy flight: 2 s at rest from t = 100 s, then 4 s of flight (100 Hz), as ArduCopter logs its events.
ARMED, DISARMED, LAND_COMPLETE, NOT_LANDED = 10, 11, 18, 28
EVENTS = [(100.5, ARMED), (102.2, NOT_LANDED), (104.0, LAND_COMPLETE), (104.3, NOT_LANDED), (105.6, LAND_COMPLETE),
          (105.8, DISARMED)]


def test_only_the_armed_airborne_time_is_imported(good):
    """EV NOT_LANDED to LAND_COMPLETE while armed: 102.2-104.0 and 104.3-105.6 s; nothing else is a part."""
    parts, report = _import(good(events=EVENTS, firmware="ArduCopter V3.3"))
    f = report.flights[0]
    assert f.mapping["flight"] == ("armed 5.3 s (EV ARMED to DISARMED, 1 windows); airborne 3.1 s (EV NOT_LANDED to "
                                   "LAND_COMPLETE while armed, 2 windows: 1.8, 1.3 s); only that time is imported")
    # part times count from the first instant kept, 102.2 s: the parts start at 102.2 and 104.3 s
    start = [float(parts.t[p][0]) + 102.2 for p in range(parts.num_parts)]
    ends = [float(parts.t[p][int(parts.length[p]) - 1]) + 102.2 for p in range(parts.num_parts)]
    np.testing.assert_allclose(start, [102.2, 104.3], atol=1e-6)
    inside = [(a >= 102.2 and b <= 104.0) or (a >= 104.3 and b <= 105.6) for a, b in zip(start, ends, strict=True)]
    assert parts.num_parts == 2 and all(inside), (start, ends)
    assert f.segments == 2 and f.kept_s == pytest.approx(2.0, abs=1e-6)  # one 1 s part from each window


def test_events_of_older_arducopter_have_no_time(good):
    """ArduCopter 3.3's EV had no TimeMS: an event takes the time of the message before it in the file."""
    parts, report = _import(good(events=EVENTS, firmware="ArduCopter V3.3", old=("EV", "RATE")))
    assert report.flights[0].mapping["flight"].startswith("armed 5.3 s (EV ARMED to DISARMED, 1 windows); airborne "
                                                          "3.1 s")
    assert report.flights[0].mapping["w"].startswith("RATE.Rll, Pit, Yaw [deg/s], body")
    assert parts.num_parts == 2


@pytest.mark.parametrize("events, match", [
    ([(101.0, NOT_LANDED)], r".*toy_000.bin: the vehicle was never armed \(EV never reports ARMED \(10\) in its 1 "
                            r"events over 6.0 s of log\): the log holds no flight"),
    ([(100.5, ARMED), (105.0, DISARMED)], r".*toy_000.bin: the vehicle never left the ground \(armed for 4.5 s, "
                                          r"but EV never reports NOT_LANDED \(28\)\): the log holds no flight"),
    ([(100.5, ARMED), (103.0, NOT_LANDED), (103.7, LAND_COMPLETE), (104.0, NOT_LANDED), (104.4, DISARMED)],
     r".*toy_000.bin: the vehicle was airborne while armed \(EV NOT_LANDED to LAND_COMPLETE\) for 0.7, 0.4 s, none "
     r"as long as the shortest part, 1 s \(--part-seconds\): the log holds no flight long enough"),
])
def test_a_log_without_a_flight_says_why_in_its_events(good, events, match):
    _expect(good(events=events, firmware="ArduCopter V3.3"), match)


def test_a_log_armed_from_its_start_and_a_plane_without_landing_events(good):
    """A first DISARMED means armed from the start; a Plane logs no NOT_LANDED: its armed time is kept."""
    _, report = _import(good(events=[(104.5, DISARMED)], firmware="ArduPlane V3.8"))
    assert report.flights[0].mapping["flight"] == ("armed 4.5 s (EV ARMED to DISARMED, 1 windows); no NOT_LANDED or "
                                                   "LAND_COMPLETE events: the armed time is kept")


def test_a_fragment_is_too_short_before_any_check(toy_parts, pwm_u, tmp_path):
    fl = flight(toy_parts, pwm_u, 0)
    short = dataclasses.replace(fl, **{k: getattr(fl, k)[200:280] for k in ("t", "r", "q", "v", "w", "u")})
    write_dataflash(tmp_path / "toy_000.bin", short)
    _expect(tmp_path / "toy_000.bin", r".*toy_000.bin: the state data cover only 0.80 s \(r XKF1\[C=0\] 102.00-102.79 "
                                      r"s, q XKQ\[C=0\] 102.00-102.79 s, v XKF1\[C=0\] 102.00-102.79 s, w RATE "
                                      r"102.00-102.79 s\), less than the shortest part, 1 s \(--part-seconds\): "
                                      r"the log holds no flight long enough")


def _drifting(name, cols):
    """The EKF's velocity 0.8 m/s north of its position's rate: a drift, not a unit or frame."""
    if name == "XKF1":
        cols["VN"] = np.asarray(cols["VN"], np.float64) + 0.8
    return cols


def test_an_ekf_that_was_only_a_passenger_is_named(good):
    msg = r"fit neither in world .* \(ṙ − v has medians -0.8, 0, 0 m/s along N, E, D\): check the frames .*"
    _expect(good(edit=_drifting), rf".*toy_000.bin: \[position\]/\[velocity\] ṙ against v {msg}; if the log really "
                                  r"disagrees with itself, pass --accept-inconsistent")
    _expect(good(edit=_drifting, params={"AHRS_EKF_USE": 0.0}),
            rf".*toy_000.bin: .*{msg}; PARM AHRS_EKF_USE is 0: the vehicle flew on DCM and its inertial navigation, "
            r"and XKF1, whose position and velocity these are, ran only as a passenger; if the log really disagrees "
            r"with itself, pass --accept-inconsistent")


def test_an_ekf_at_its_state_limit_diverged(good):
    """A passenger EKF1 of ArduCopter 3.3 falls at ArduPilot's limit of 500 m/s while PD follows: self-consistent,
    so only the limit shows it."""
    def diverging(name, cols):
        if name == "XKF1":
            cols["VD"] = np.asarray(cols["VD"], np.float64)
            cols["VD"][450:] = 500.0
        return cols

    _expect(good(edit=diverging, params={"AHRS_EKF_USE": 0.0}),
            r".*toy_000.bin: XKF1\[C=0\] diverged: VD reaches 500 m/s at t = 104.50 s \(25 % of its messages of the "
            r"flight at ArduPilot's EKF limit of 500 m/s\); PARM AHRS_EKF_USE is 0: the vehicle flew on DCM and its "
            r"inertial navigation, and XKF1, whose position and velocity these are, ran only as a passenger, so the "
            r"log has no valid local position")


def test_an_ekf_that_stops_updating_has_no_position(good):
    """PN..VD held from 2.4 s on, after the toy's 2 s at rest (exactly still too): 93 % of the messages repeat the one
    before; the EKF was not running (erlerobot's 7-9-2014/16.BIN: 86 % of its flight)."""
    def frozen(name, cols):
        if name == "XKF1":
            cols = {k: np.asarray(v, np.float64).copy() for k, v in cols.items()}
            for c in ("PN", "PE", "PD", "VN", "VE", "VD"):
                cols[c][240:] = cols[c][240]
        return cols

    _expect(good(edit=frozen), r".*toy_000.bin: XKF1\[C=0\] PN, PE, PD, VN, VE, VD repeat the message before "
                               r"unchanged in 93 % of its 600 messages: the EKF was not updating, so the log has no "
                               r"valid local position")
