"""Tests of the PX4 ULog front end: round trips with either set of controls, validity flags, gaps, bad logs.

Logs are written from toy flights by tests/logwriters.py (header, format and info messages, then
subscriptions and data messages in time order).
"""

import dataclasses
import os
import re
import struct

import numpy as np
import pytest
from logwriters import (
    ULOG_OLD_ATTITUDE,
    ULOG_TOPICS,
    armed_status,
    round_trip_errors,
    toy_flight,
    toy_index,
    ulog_data,
    ulog_old_layout,
    write_ulog,
)

from helijax.data import streams, ulog
from helijax.data.streams import LogFormatError

IDLE_S = 2.0


def _import(src, **kwargs):
    return ulog.import_ulog(src, rate_hz=100.0, part_s=1.0, **kwargs)


def write_flights(toy, root, ks=(0, 1, 2), controls="manual", change=None, **kwargs):
    for k in ks:
        data = ulog_data(toy_flight(toy, k, idle_s=IDLE_S), controls)
        write_ulog(root / f"toy_{k:03d}.ulg", change(data) if change else data, **kwargs)
    return root


def test_round_trip_recovers_v_w_u_and_f(toy_parts, tmp_path):
    parts, report = _import(write_flights(toy_parts, tmp_path))
    assert parts.num_parts == 9 and parts.control_names == ("roll", "pitch", "yaw", "throttle")
    err = round_trip_errors(parts, toy_parts, IDLE_S)
    assert max(err["v"], err["w"], err["u"]) < 1e-5, err
    assert err["f_obs"] < 2e-3 and np.all(err["f_true_rms"] < 0.02), err  # the Stanford round trip's tolerances
    m = report.flights[0].mapping
    # states at the time they were measured, controls at the time they were published (never earlier)
    assert m["q"] == "vehicle_attitude.q (w, x, y, z), body FRD -> NED, at timestamp_sample"
    assert m["u"].endswith("at timestamp") and not any(f.warnings for f in report.flights)


def test_setpoint_controls_are_six_channels_held_together(toy_parts, tmp_path):
    fl = toy_flight(toy_parts, 0, idle_s=IDLE_S)
    t = fl.t - fl.t[0]
    extra = np.stack([0.1 * np.sin(2 * np.pi * 0.3 * t), -0.6 + 0.05 * np.cos(2 * np.pi * 0.5 * t)], axis=1)
    fl = dataclasses.replace(fl, u=np.concatenate([fl.u, extra], axis=1))
    data = ulog_data(fl, "setpoint")
    thrust = data["vehicle_thrust_setpoint"]
    # the thrust setpoint comes at half the rate, 3 ms after the torque: each is held onto the union of times
    data["vehicle_thrust_setpoint"] = {k: np.asarray(v)[::2] + (3000 if k == "timestamp" else 0) for k, v in
                                       thrust.items()}
    write_ulog(tmp_path / "toy_000.ulg", data)
    parts, report = _import(tmp_path, controls="setpoint")
    assert parts.control_names == ("torque_x", "torque_y", "torque_z", "thrust_x", "thrust_y", "thrust_z")
    for p in range(parts.num_parts):
        row = np.round(parts.t[p] * 100).astype(int)
        np.testing.assert_allclose(parts.u[p, :, :3], fl.u[row, :3], atol=1e-6)
        # the thrust of (even) row j is published 3 ms after row j: at row i the last one is of row 2⌊(i−1)/2⌋
        last = 2 * ((row - 1) // 2)
        np.testing.assert_allclose(parts.u[p, :, 3:], fl.u[last, 3:], atol=1e-6)
    assert "held onto the union" in report.flights[0].mapping["u"]


def test_deprecated_manual_control_fields(toy_parts, tmp_path):
    def old(data):
        new = data.pop("manual_control_setpoint")
        data["manual_control_setpoint"] = {"timestamp": new["timestamp"], "x": new["pitch"], "y": new["roll"],
                                           "r": new["yaw"], "z": 0.5 * (new["throttle"] + 1.0)}
        return data

    fields = [("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"), ("float", "r")]
    write_flights(toy_parts, tmp_path, ks=(1,), change=old, topics={"manual_control_setpoint": fields})
    parts, report = _import(tmp_path)
    assert round_trip_errors(parts, toy_parts, IDLE_S)["u"] < 1e-5
    assert "2 z - 1" in report.flights[0].mapping["u"]


def test_invalid_position_splits_and_is_reported(toy_parts, tmp_path):
    def blind(data):
        pos = data["vehicle_local_position"]
        pos["xy_valid"] = pos["xy_valid"].copy()
        pos["xy_valid"][400:430] = False  # 0.3 s without a valid horizontal position
        return data

    parts, report = _import(write_flights(toy_parts, tmp_path, ks=(2,), change=blind))
    f = report.flights[0]
    assert f.inputs["r (vehicle_local_position)"]["invalid"] == 30 and f.segments == 2
    assert f.dropped_s["invalid"] == pytest.approx(0.31, abs=0.011)


def test_lost_samples_split_and_a_dropout_is_a_warning(toy_parts, tmp_path):
    def lose(data):
        att = data["vehicle_attitude"]
        keep = np.ones(len(att["timestamp"]), bool)
        keep[400:425] = False  # 0.25 s of attitude lost
        data["vehicle_attitude"] = {k: np.asarray(v)[keep] for k, v in att.items()}
        return data

    parts, report = _import(write_flights(toy_parts, tmp_path, ks=(0,), change=lose, dropout_after=60000))
    f = report.flights[0]
    assert f.gaps == 1 and f.inputs["q (vehicle_attitude)"]["gaps"] == 1
    assert f.warnings == ["the logger dropped data 1 times (250 ms in all); gaps split the flight"]


# --------------------------------------------------------------------------- bad logs


def _expect(path, match, **kwargs):
    with pytest.raises(LogFormatError) as e:
        _import(path, **kwargs)
    msg = str(e.value)
    assert "\n" not in msg and re.fullmatch(match, msg), msg


def test_a_truncated_log_names_the_byte_and_skip_lists_it(toy_parts, tmp_path):
    write_flights(toy_parts, tmp_path, ks=(0,), truncate=9)
    path = tmp_path / "toy_000.ulg"
    _expect(path, r".*toy_000.ulg: byte \d+: the last message is cut off by the end of the file \(truncated log\) "
                  r"\(pass --skip-bad-rows .*\)")
    parts, report = _import(path, skip=True)
    assert parts.num_parts == 3 and "truncated log" in report.skipped[0][2]


def test_corrupt_data_is_an_error(toy_parts, tmp_path):
    bad = struct.pack("<HBH", 6, ord("D"), 77) + b"\x00" * 4  # a data message of a subscription that does not exist
    write_flights(toy_parts, tmp_path, ks=(0,), extra=bad)
    _expect(tmp_path / "toy_000.ulg", r".*toy_000.ulg: data section: pyulog found corrupt messages .*")


def test_missing_topics_and_fields_are_named(toy_parts, tmp_path):
    def no_rates(data):
        del data["vehicle_angular_velocity"]
        return data

    write_flights(toy_parts, tmp_path, ks=(0,), change=no_rates)
    _expect(tmp_path, r".*toy_000.ulg: no 'vehicle_angular_velocity' topic \(the body rates\); the log has "
                      r"manual_control_setpoint, vehicle_attitude, vehicle_local_position")
    write_flights(toy_parts, tmp_path, ks=(0,))
    _expect(tmp_path, r".*toy_000.ulg: no 'vehicle_torque_setpoint' topic \(the controller's setpoints\); .*",
            controls="setpoint")
    fields = [f for f in ULOG_TOPICS["vehicle_local_position"] if f[1] != "vz"]

    def no_vz(data):
        data["vehicle_local_position"].pop("vz")
        return data

    write_flights(toy_parts, tmp_path, ks=(0,), change=no_vz, topics={"vehicle_local_position": fields})
    _expect(tmp_path, r".*toy_000.ulg: topic 'vehicle_local_position' has no field 'vz' \(fields: timestamp, .*\)")


def test_files_that_are_not_ulog(tmp_path):
    (tmp_path / "a.ulg").write_bytes(b"")
    _expect(tmp_path / "a.ulg", r".*a.ulg: empty file")
    (tmp_path / "a.ulg").write_bytes(b"\x55\x4c\x6f\x67\x01\x12\x99" + bytes(9))
    _expect(tmp_path / "a.ulg", r".*a.ulg: byte 0: not a ULog file .*")
    _expect(tmp_path / "none", r".*none: no such file or directory")
    with pytest.raises(LogFormatError, match=r"--controls must be one of auto, manual, setpoint, motors, got 'sticks'"):
        _import(tmp_path, controls="sticks")


def test_a_nan_setpoint_names_its_topic_and_can_be_skipped(toy_parts, tmp_path):
    fl = toy_flight(toy_parts, 1, idle_s=IDLE_S)
    fl = dataclasses.replace(fl, u=np.concatenate([fl.u, np.zeros((len(fl.t), 2))], axis=1))
    data = ulog_data(fl, "setpoint")
    data["vehicle_thrust_setpoint"]["xyz"] = data["vehicle_thrust_setpoint"]["xyz"].copy()
    data["vehicle_thrust_setpoint"]["xyz"][250, 0] = np.nan  # the motors of the x axis stopped
    write_ulog(tmp_path / "toy_001.ulg", data)
    _expect(tmp_path, r".*toy_001.ulg: vehicle_thrust_setpoint sample 250: NaN/inf in the values \[nan, .*\] \(pass "
            r"--skip-bad-rows .*\)",
            controls="setpoint")
    parts, report = _import(tmp_path, controls="setpoint", skip=True)
    assert [s[1] for s in report.skipped] == ["vehicle_thrust_setpoint sample 250"] and parts.num_parts == 3


# --------------------------------------------------------------------------- every PX4 layout


def _six(fl):
    """``fl`` with six setpoint-like controls: the toy's roll, pitch, yaw torques, no x/y thrust, thrust_z < 0."""
    u = np.concatenate([fl.u[:, :3], np.zeros((len(fl.t), 2)), -0.5 - 0.2 * fl.u[:, 3:4]], axis=1)
    return dataclasses.replace(fl, u=u)


def test_older_px4_layout_rates_in_attitude_and_actuator_controls(toy_parts, tmp_path):
    """Before v1.11/v1.14: ω in vehicle_attitude's rollspeed..., the controller's outputs in actuator_controls_0."""
    fl = _six(toy_flight(toy_parts, 1, idle_s=IDLE_S))
    write_ulog(tmp_path / "toy_001.ulg", ulog_old_layout(ulog_data(fl, "setpoint"), fl),
               topics={"vehicle_attitude": ULOG_OLD_ATTITUDE})
    parts, report = _import(tmp_path)  # --controls auto: no sticks in the log, so the controller's outputs
    assert parts.control_names == ("torque_x", "torque_y", "torque_z", "thrust_x", "thrust_y", "thrust_z")
    for p in range(parts.num_parts):
        row = np.round(parts.t[p] * 100).astype(int)
        np.testing.assert_allclose(parts.u[p], fl.u[row], atol=1e-6)
        k, idx = toy_index(parts, p, IDLE_S)
        np.testing.assert_allclose(parts.w[p], toy_parts.w[k, idx], atol=1e-5)
    m = report.flights[0].mapping
    assert m["w"].startswith("vehicle_attitude.rollspeed, pitchspeed, yawspeed [rad/s]")
    assert m["controls"] == "--controls auto: setpoint (actuator_controls_0)"
    assert m["armed"].startswith("vehicle_status.arming_state ARMED (2) for ")


def test_rates_from_the_gyro_when_nothing_else_has_them(toy_parts, tmp_path):
    def gyro(data):
        rates = data.pop("vehicle_angular_velocity")
        data["sensor_combined"] = {"timestamp": rates["timestamp_sample"], "gyro_rad": rates["xyz"]}
        return data

    parts, report = _import(write_flights(toy_parts, tmp_path, ks=(0,), change=gyro))
    assert round_trip_errors(parts, toy_parts, IDLE_S)["w"] < 1e-5
    assert "sensor_combined.gyro_rad[0]" in report.flights[0].mapping["w"] and "bias not removed" in \
        report.flights[0].mapping["w"]


def test_a_vehicle_never_armed_is_one_line(toy_parts, tmp_path):
    def disarmed(data):
        data["vehicle_status"] = armed_status(data["vehicle_attitude"]["timestamp"], armed=False)
        return data

    write_flights(toy_parts, tmp_path, ks=(0,), change=disarmed)
    _expect(tmp_path, r".*toy_000.ulg: the vehicle was never armed \(vehicle_status.arming_state is never 2, ARMED, "
                      r"in its 12 samples over 5.5 s\): the log holds no flight")


def test_a_position_never_valid_names_its_flags(toy_parts, tmp_path):
    def no_gps(data):
        pos = data["vehicle_local_position"]
        pos["xy_valid"] = np.zeros_like(pos["xy_valid"])
        pos["v_xy_valid"] = np.zeros_like(pos["v_xy_valid"])
        return data

    write_flights(toy_parts, tmp_path, ks=(0,), change=no_gps)
    _expect(tmp_path, r".*toy_000.ulg: the local position is never valid: vehicle_local_position.xy_valid, "
                      r"v_xy_valid are false in all \d+ samples \(.* s; no GPS, optical flow or vision\?\), "
                      r"so nothing can be used")


def test_no_pilot_names_the_controls_that_would_work(toy_parts, tmp_path):
    """An autonomous flight logs one manual_control_setpoint: --controls manual names setpoint; auto takes it."""
    fl = _six(toy_flight(toy_parts, 2, idle_s=IDLE_S))
    data = ulog_data(fl, "setpoint")
    sticks = ulog_data(fl)["manual_control_setpoint"]
    data["manual_control_setpoint"] = {k: np.asarray(v)[:1] for k, v in sticks.items()}
    write_ulog(tmp_path / "toy_002.ulg", data)
    _expect(tmp_path, r".*toy_002.ulg: manual_control_setpoint: 1 usable sample: too few for the pilot's sticks "
                      r"\(a stream needs at least 2\); --controls setpoint would work \(vehicle_torque_setpoint, "
                      r"vehicle_thrust_setpoint\)", controls="manual")
    parts, report = _import(tmp_path)
    assert parts.control_names[0] == "torque_x" and report.flights[0].mapping["controls"] == \
        "--controls auto: setpoint (vehicle_torque_setpoint, vehicle_thrust_setpoint)"


def test_sticks_from_input_rc_through_the_rc_parameters(toy_parts, tmp_path):
    params = {"RC_MAP_ROLL": 1, "RC_MAP_PITCH": 2, "RC_MAP_YAW": 4, "RC_MAP_THROTTLE": 3, "RC2_REV": -1.0,
              "RC1_MIN": 1000.0, "RC1_TRIM": 1520.0, "RC1_MAX": 2000.0}

    def radio(data):
        sticks = data.pop("manual_control_setpoint")
        pwm = np.full((len(sticks["timestamp"]), 18), 1500.0)
        pwm[:, 0] = np.where(sticks["roll"] >= 0, 1520 + 480 * sticks["roll"], 1520 + 520 * sticks["roll"])
        pwm[:, 1] = 1500 - 500 * sticks["pitch"]  # reversed
        pwm[:, 3] = 1500 + 500 * sticks["yaw"]
        pwm[:, 2] = 1000 + 500 * (sticks["throttle"] + 1.0)
        data["input_rc"] = {"timestamp": sticks["timestamp"], "values": np.round(pwm), "rc_lost": np.zeros(len(pwm))}
        return data

    parts, report = _import(write_flights(toy_parts, tmp_path, ks=(0,), change=radio, params=params))
    assert parts.control_names == ("roll", "pitch", "yaw", "throttle")
    assert round_trip_errors(parts, toy_parts, IDLE_S)["u"] < 3e-3  # whole microseconds
    m = report.flights[0].mapping
    assert m["controls"] == "--controls auto: manual (input_rc)" and "pitch values[1] (RC_MAP_PITCH 2; angle, " \
        "min/trim/max 1000/1500/2000, reversed" in m["u"]


def test_motor_commands_use_the_configured_motors(toy_parts, tmp_path):
    def motors(data):
        sticks = data["manual_control_setpoint"]
        control = np.full((len(sticks["timestamp"]), 12), np.nan)  # PX4: NaN where no motor is configured
        control[:, :4] = 0.5 + 0.25 * np.stack([sticks[k] for k in ("roll", "pitch", "yaw", "throttle")], axis=1)
        data["actuator_motors"] = {"timestamp": sticks["timestamp"], "timestamp_sample": sticks["timestamp"],
                                   "control": control}
        return data

    parts, report = _import(write_flights(toy_parts, tmp_path, ks=(0,), change=motors), controls="motors")
    assert parts.control_names == ("motor_0", "motor_1", "motor_2", "motor_3")
    assert report.flights[0].mapping["u"].startswith("actuator_motors.control[0], control[1], control[2], "
                                                     "control[3] (normalised)")


def test_a_real_px4_sitl_flight_imports_with_the_defaults():
    """PX4's simulator, autonomous (cut from pyulog's sample_px4_events.ulg by tests/data/px4/cut_sample.py).

    Its rates agree with its attitude to 0.012 at a best-fit factor of 0.82: no evidence of a unit error.
    """
    path = os.path.join(os.path.dirname(__file__), "data", "px4", "px4_sitl_flight.ulg")
    parts, report = ulog.import_ulog(path)
    f = report.flights[0]
    assert parts.num_parts == 1 and parts.control_names[0] == "torque_x" and not f.inconsistent
    assert f.evidence["w_residual"] < 0.02 and abs(f.evidence["w_scale"] - 0.82) < 0.01, f.evidence
    assert f.mapping["controls"] == "--controls auto: setpoint (vehicle_torque_setpoint, vehicle_thrust_setpoint)"
    with pytest.raises(LogFormatError, match=r"manual_control_setpoint: 0 usable samples: too few for the pilot's "
                                             r"sticks .*; --controls setpoint would work"):
        ulog.import_ulog(path, controls="manual")


def test_no_segment_long_enough_names_how_long_each_was(toy_parts, tmp_path):
    def flicker(data):
        pos = data["vehicle_local_position"]
        pos["xy_valid"] = (np.arange(len(pos["xy_valid"])) % 60) >= 5  # 0.05 s lost every 0.6 s
        return data

    write_flights(toy_parts, tmp_path, ks=(0,), change=flicker)
    with pytest.raises(LogFormatError) as e:
        streams.import_to_dataset(ulog.import_ulog, tmp_path, tmp_path / "out", rate_hz=100.0, part_s=1.0)
    msg = str(e.value)
    assert "\n" not in msg and not (tmp_path / "out").exists(), msg
    assert re.search(r"no part survived the import \(.*\): no continuous segment after the start is long enough, "
                     r"the longest is 0\.5\d s \(segments \[s\]: toy_000 0\.5\d, 0\.5\d, ", msg), msg
