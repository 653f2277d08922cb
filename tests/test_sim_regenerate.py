"""Discard-and-regenerate bookkeeping of :func:`helijax.sim.simulate` (no physics: a fake flight)."""

import numpy as np
import pytest

from helijax.errors import HelijaxError
from helijax.sim import PRESETS, generate

T = 5  # samples per fake part


def _fake_run_parts(bad_by_round):
    """A stand-in for ``generate._run_parts``: round r marks ``bad_by_round[r]`` (indices into the batch)."""
    calls = []

    def run(keys_P, man_P, cfg, bar):
        n = len(man_P)
        r = len(calls)
        calls.append(np.asarray(keys_P).copy())
        q = np.zeros((n, T, 4), np.float32)
        q[..., 0] = 1.0
        out = {k: np.full((n, T, d), float(r), np.float32) for k, d in
               [("r", 3), ("v", 3), ("w", 3), ("u", 4), ("f_obs", 6), ("f_true", 6)]}
        out["q"] = q
        out["hidden"] = {"inflow": np.full((n, T, 1), float(r), np.float32)}
        bad = np.zeros(n, bool)
        bad[list(bad_by_round[r]) if r < len(bad_by_round) else []] = True
        return out, bad

    return run, calls


def test_departed_parts_are_regenerated_with_fresh_keys_and_counted(monkeypatch):
    # Round 0: parts 3 and 5 depart; round 1 (the two redone): part 5 (batch index 1) again; round 2: fine.
    run, calls = _fake_run_parts([{3, 5}, {1}, set()])
    monkeypatch.setattr(generate, "_run_parts", run)
    parts = generate.simulate(PRESETS["tiny"], seed=7, progress=False)
    assert parts.meta["discarded"] == 3 and len(calls) == 3
    assert parts.u[3, 0, 0] == 1.0 and parts.u[5, 0, 0] == 2.0 and parts.u[4, 0, 0] == 0.0
    assert parts.source[5].endswith("/round2") and parts.source[0].endswith("/round0")
    # Fresh keys for the redone parts: not the keys of round 0.
    assert not np.array_equal(calls[1][0], calls[0][3]) and not np.array_equal(calls[2][0], calls[1][1])


def test_parts_that_never_fly_are_an_error(monkeypatch):
    run, _ = _fake_run_parts([{0}] * (PRESETS["tiny"].max_rounds + 1))
    monkeypatch.setattr(generate, "_run_parts", run)
    with pytest.raises(HelijaxError, match="1 parts still left controlled flight after"):
        generate.simulate(PRESETS["tiny"], seed=0, progress=False)


def test_cache_identity_covers_vehicle_measurement_and_sensors():
    from helijax.sim import AIRFRAMES, PilotParams, SensorParams

    pp, sp = PilotParams(), SensorParams()
    h = {name: generate.config_hash(PRESETS["tiny"], af, af.vehicle, pp, sp) for name, af in AIRFRAMES.items()}
    assert len(set(h.values())) == 3
    n9 = AIRFRAMES["n9"]
    assert generate.config_hash(PRESETS["tiny-exact"], n9, n9.vehicle, pp, sp) != h["n9"]
    assert generate.config_hash(PRESETS["tiny"], n9, n9.vehicle, pp, sp.replace(vision_sigma=0.1)) != h["n9"]
    assert generate.config_hash(PRESETS["tiny"], n9, n9.vehicle.replace(mass=5.0), pp, sp) != h["n9"]


def test_cli_vehicle_choices_are_the_airframes(capsys):
    from helijax import cli
    from helijax.sim import AIRFRAMES, cache

    parser = cli.build_parser()
    for name in AIRFRAMES:
        assert parser.parse_args(["simulate", "--vehicle", name]).vehicle == name
    with pytest.raises(SystemExit):
        parser.parse_args(["simulate", "--vehicle", "cessna"])
    assert "invalid choice" in capsys.readouterr().err
    # each airframe caches apart: the name says which, and the hash covers its parameters
    dirs = {cache.sim_dir("tiny", 0, vehicle=name) for name in AIRFRAMES}
    assert len(dirs) == len(AIRFRAMES) and any("-rmax-" in d for d in dirs)
