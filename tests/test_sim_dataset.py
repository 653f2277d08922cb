"""The simulator's data set: the tiny preset (Stanford measurement chain), simulated once for this
module, and its exact-state twin for the f̃-vs-f test of the rotor vibration."""

import numpy as np
import pytest

from helijax import rotations
from helijax.data import load_dataset, save_dataset
from helijax.errors import HelijaxError
from helijax.sim import PRESETS, SensorParams, VehicleParams, generate, maneuvers, simulate

G = 9.81


@pytest.fixture(scope="module")
def tiny():
    return simulate(PRESETS["tiny"], seed=0, progress=False)


@pytest.fixture(scope="module")
def tiny_exact():
    return simulate(PRESETS["tiny-exact"], seed=0, progress=False)


def _of(parts, name):
    return np.flatnonzero(parts.maneuver == maneuvers.NAMES.index(name))


def test_all_19_maneuvers_present_finite_and_in_range(tiny):
    assert tiny.maneuver_names == maneuvers.NAMES and len(set(maneuvers.NAMES)) == 19
    np.testing.assert_array_equal(np.bincount(tiny.maneuver, minlength=19), 2)
    assert tiny.rate_hz == 100.0 and tiny.u.shape == (38, 1000, 4) and tiny.f_true.shape == (38, 1000, 6)
    for a in [tiny.r, tiny.q, tiny.v, tiny.w, tiny.u, tiny.f_obs, tiny.f_true, *tiny.hidden.values()]:
        assert np.all(np.isfinite(a))
    assert np.all(np.abs(tiny.u) <= 1.0)
    # never on the ground: the skids stay above it (true CG height > skid height)
    assert np.all(-tiny.hidden["true_r"][..., 2] > VehicleParams().skid_height)
    np.testing.assert_allclose(np.diff(tiny.t, axis=1), 0.01, atol=1e-9)
    assert tiny.meta["preset"] == "tiny" and tiny.meta["seed"] == 0
    # a part regenerated in round r was discarded r times (once in each round before it): the count adds up
    rounds = [int(src.rsplit("/round", 1)[1]) for src in tiny.source]
    assert tiny.meta["discarded"] == sum(rounds)
    assert tiny.meta["vehicle"] == "n9" and tiny.meta["measurement"] == "smoother"
    assert set(tiny.hidden) >= {"servo", "swash", "flapping", "inflow", "rotor_speed", "gyro_int", "engine_power",
                                "throttle", "ct_sigma", "true_r", "true_q", "true_v", "true_w", "vision_variance"}
    assert set(tiny.meta["hidden_units"]) == set(tiny.hidden)


def test_same_seed_is_bit_identical_and_round_trips(tiny, tmp_path):
    again = simulate("tiny", seed=0, progress=False)
    for name in ["r", "q", "v", "w", "u", "f_obs", "f_true"]:
        assert np.array_equal(getattr(tiny, name), getattr(again, name)), name
    for name in tiny.hidden:
        assert np.array_equal(tiny.hidden[name], again.hidden[name]), name
    save_dataset(tiny, tmp_path / "a")
    save_dataset(again, tmp_path / "b")
    a, b = load_dataset(tmp_path / "a", with_hidden=True), load_dataset(tmp_path / "b", with_hidden=True)
    for name in ["t", "r", "q", "v", "w", "u", "f_obs", "f_true", "length", "maneuver"]:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.meta == b.meta and a.meta["config_hash"] == tiny.meta["config_hash"]
    other = simulate("tiny", seed=1, progress=False)
    assert not np.allclose(other.u, tiny.u)


def test_observed_f_matches_true_f_with_exact_states(tiny_exact):
    """f̃ (central differences at 100 Hz of the *true* states) vs the true f.

    Tolerance: the rotor vibration (1/rev ≈ 30 Hz, 2/rev ≈ 60 Hz, aliased) is seen by a
    central difference with gain sin(ωΔt)/(ωΔt) (0.50 at 1/rev, −0.16 at 2/rev), so f̃
    misses a predictable part of it. On top of that, O(Δt²) truncation: sticks are held
    for 10 ms and reach f through 20-30 ms servos, so f has kinks at every sample that a
    ±10 ms difference smooths; allowed as 8 % of each component's RMS.
    """
    p = VehicleParams()
    w1 = p.omega_nom * 0.01
    gain = lambda x: np.sin(x) / x  # noqa: E731
    e1, e2 = abs(1 - gain(w1)) / np.sqrt(2), abs(1 - gain(2 * w1)) / np.sqrt(2)
    vib = np.array([p.vib_force * e1, p.vib_force * e1, p.vib_force_2rev * e2,
                    p.vib_moment * e1, p.vib_moment * e1, 0.0])
    tiny = tiny_exact
    np.testing.assert_array_equal(tiny.r, tiny.hidden["true_r"])
    err = np.sqrt(np.mean((tiny.f_obs - tiny.f_true) ** 2, axis=(0, 1)))
    scale = np.sqrt(np.mean(tiny.f_true**2, axis=(0, 1)))
    assert np.all(err <= 1.25 * vib + 0.08 * scale + 0.02), (err, vib, scale)
    # Up-down (the paper's hardest component) agrees to better than 3 % of its RMS.
    assert err[2] < 0.03 * scale[2]


def test_logged_states_are_the_smoother_estimates(tiny):
    """Smoothed r, q, v, ω track the truth to within the sensors' accuracy, better than the onboard filter."""
    h, sp = tiny.hidden, SensorParams()
    rms = lambda a, b: float(np.sqrt(np.mean((a - b) ** 2)))  # noqa: E731
    assert 0.005 < rms(tiny.r, h["true_r"]) < 0.3 * sp.vision_sigma
    assert rms(tiny.r, h["true_r"]) < rms(h["filter_r"], h["true_r"])
    assert 0.005 < rms(tiny.v, h["true_v"]) < 0.15 and rms(tiny.v, h["true_v"]) < rms(h["filter_v"], h["true_v"])
    att = np.abs(np.sum(tiny.q * h["true_q"], axis=-1))  # |cos(angle/2)|
    assert np.degrees(2 * np.arccos(np.clip(att, 0, 1))).mean() < 1.0
    sigma_g = sp.gyro_noise_density * np.sqrt(1000.0 / 3.0)
    assert 0.3 * sigma_g < rms(tiny.w, h["true_w"]) < 2.0 * np.hypot(sigma_g, sp.vib_engine_gyro)
    # Some vision gaps (variance 1000, as logged), and IMU samples lost over the link.
    gaps = np.mean(h["vision_variance"] == 1000.0)
    assert 0.01 < gaps < 0.3
    assert 3.0 < h["imu_samples"].mean() < 10.0 / 3.0


def test_observed_f_from_smoothed_states_carries_the_sensor_errors(tiny, tiny_exact):
    """f̃ of the smoothed states vs the true f: the gyro's noise and vibration, differentiated, dominate f̃_ω."""
    sp = SensorParams()
    err = np.sqrt(np.mean((tiny.f_obs - tiny.f_true) ** 2, axis=(0, 1)))
    exact = np.sqrt(np.mean((tiny_exact.f_obs - tiny_exact.f_true) ** 2, axis=(0, 1)))
    sigma_g = sp.gyro_noise_density * np.sqrt(1000.0 / 3.0)
    predicted_w = np.hypot(sigma_g, sp.vib_engine_gyro / np.sqrt(2)) / (np.sqrt(2) * 0.01)  # central difference
    assert np.all(err[3:] > 0.5 * predicted_w) and np.all(err[3:] < 1.5 * predicted_w), (err, predicted_w)
    assert np.all(err[:3] > exact[:3] + 0.1) and np.all(err[:3] < 1.0)  # accelerometer noise and vibration


def test_flips_and_rolls_go_upside_down_at_several_rad_s(tiny):
    for name, axis in [("flips", 1), ("rolls", 0)]:
        for p in _of(tiny, name):
            c33 = np.asarray(rotations.rotation_matrix(tiny.q[p]))[:, 2, 2]  # body z · world down
            assert c33.min() < -0.9 and c33.max() > 0.9, name  # upright and inverted in one part
            assert np.abs(tiny.w[p, :, axis]).max() > 4.0, name


def test_aggressive_maneuvers_reach_several_g(tiny):
    idx = np.concatenate([_of(tiny, n) for n in ("loops", "freestyle_aggressive", "chaos")])
    assert np.abs(tiny.f_true[idx, :, 2]).max() > 2.5 * G
    hover = _of(tiny, "hover")
    # Hover hangs at ~1 g; gusts (0.6 m/s RMS) move a lightly loaded rotor by ~10 % of its thrust.
    assert np.abs(tiny.f_true[hover, :, 2] + G).mean() < 0.15 * G


def test_free_fall_chop_has_low_collective_and_small_specific_force(tiny):
    hover_u4 = tiny.u[_of(tiny, "hover"), :, 3].mean()
    for p in _of(tiny, "free_fall"):
        prm = generate.part_parameters(0, p, int(tiny.source[p].split("round")[-1]))
        t_c, t_f, _ = (float(x) for x in maneuvers.free_fall_timing(prm))
        t = tiny.t[p] - tiny.meta["warmup_s"]
        chop = (t > t_c + 0.25) & (t < t_c + t_f)  # after stick, servo and inflow lags
        assert chop.sum() > 40
        fv = np.linalg.norm(tiny.f_true[p, chop, :3], axis=-1)
        # 0.5 g: besides the pilot's zero-thrust estimate, collective play and servo deadband leave ~1 m/s²
        assert np.sqrt(np.mean(fv**2)) < 0.5 * G
        assert tiny.u[p, chop, 3].mean() < hover_u4 - 0.3  # collective chopped to zero thrust
        assert np.abs(tiny.f_true[p, :, 2]).max() > 1.5 * G  # and a hard recovery


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(HelijaxError, match="unknown simulator preset 'huge'"):
        simulate("huge", seed=0)


def test_cli_writes_the_same_dataset(tiny, tmp_path, capsys):
    from helijax.cli import main

    assert main(["simulate", "--preset", "tiny", "--seed", "0", "--out", str(tmp_path / "d"), "--no-progress",
                 "--vehicle", "n9"]) == 0
    out = capsys.readouterr().out
    assert "38 parts" in out and "discarded and regenerated" in out and "vehicle n9" in out
    back = load_dataset(tmp_path / "d")
    np.testing.assert_array_equal(back.f_obs, tiny.f_obs.astype(np.float32))
    assert back.maneuver_names == maneuvers.NAMES
    assert main(["simulate", "--preset", "huge", "--out", str(tmp_path / "e")]) == 2
    assert "unknown simulator preset 'huge'" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse refuses an unknown vehicle
        main(["simulate", "--vehicle", "bell206", "--out", str(tmp_path / "f")])


def test_simulated_flights_through_the_stanford_import_path(tiny, tmp_path, capsys):
    """simulate --format stanford -> import-stanford gives the simulator's own parts at 50 Hz (the study's route)."""
    from helijax.cli import main
    from helijax.data import pipeline
    from helijax.sim import cache

    logs = tmp_path / "logs"
    assert main(["simulate", "--preset", "tiny", "--format", "stanford", "--out", str(logs), "--no-progress"]) == 0
    assert (logs / "logs.json").is_file() and len([d for d in logs.iterdir() if d.is_dir()]) == tiny.num_parts
    assert main(["import-stanford", str(logs), "--out", str(tmp_path / "imp")]) == 0
    imported = load_dataset(tmp_path / "imp")
    direct = pipeline.resample(tiny, 50.0)
    assert imported.num_parts == tiny.num_parts and set(imported.maneuver_names) == set(tiny.maneuver_names)
    for p in (0, 17, 37):
        name = f"{tiny.maneuver_names[tiny.maneuver[p]]}_{p:03d}/"
        i = [k for k, s in enumerate(imported.source) if s.startswith(name)][0]
        n = min(imported.length[i], direct.length[p])
        assert n >= direct.length[p] - 1
        # ASCII to 10 digits, and one-sided differences at the flight's two ends: f̃ agrees to 3e-3 of its
        # scale at worst (the ends), 3e-4 in RMS
        scale = 1 + np.abs(direct.f_obs[p, :n]).max(0)
        d = imported.f_obs[i, :n] - direct.f_obs[p, :n]
        assert np.all(np.abs(d).max(0) < 3e-3 * scale) and np.all(np.sqrt((d**2).mean(0)) < 3e-4 * scale), d
        np.testing.assert_allclose(imported.v[i, :n], direct.v[p, :n], atol=1e-4)
    # the cache route the study takes writes the logs and the imported dataset next to the simulated one
    parts, path = cache.load_or_simulate("tiny", 0, root=str(tmp_path / "cache"), progress=False, via="stanford")
    assert path.endswith("-imported") and parts.num_parts == tiny.num_parts
    assert (tmp_path / "cache" / (path.split("/")[-1].replace("-imported", "-stanford-logs")) / "logs.json").exists()
    again, path2 = cache.load_or_simulate("tiny", 0, root=str(tmp_path / "cache"), progress=False, via="stanford")
    assert path2 == path == cache.route_dir("tiny", 0, str(tmp_path / "cache"), via="stanford")
    np.testing.assert_array_equal(again.f_obs, parts.f_obs)  # the second call reads the imported dataset back
