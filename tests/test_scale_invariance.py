"""Units must not matter: the same vehicle with lengths in decimetres (velocities and f_v × 10) gives every
model's improvement over Linear Accel to round-off for the closed-form fits, within 0.5 percentage points for the
trained ones (the tiny set)."""

import dataclasses

import jax
import numpy as np
import pytest

from helijax import configs, evaluation, models, training
from helijax.data import pipeline

MODELS = {"linear-accel": None, "linear-lag": None, "quadratic-lag": None, "linear-lag-states": None,
          "relu-net": configs.tiny_recipe(hidden_units=16, steps=200),
          "mlp": configs.tiny_mlp(steps=300),
          "relu-deep": configs.tiny_deep(steps=200)}


def _scaled(parts, k: float):
    f = np.array(parts.f_obs)
    f[..., :3] *= k
    return dataclasses.replace(parts, r=parts.r * k, v=parts.v * k, f_obs=f, f_true=None)


def _improvements(parts):
    prepared = pipeline.prepare(parts, 50.0, 0.1, 0)
    metrics = {}
    for name, config in MODELS.items():
        params, _ = training.fit(name, prepared, config, jax.random.PRNGKey(0))
        metrics[name] = evaluation.evaluate_model(models.get(name), params, prepared, "test")
    return evaluation.improvement_over(metrics)


@pytest.fixture(scope="module")
def both(toy_parts):
    return _improvements(toy_parts), _improvements(_scaled(toy_parts, 10.0))


@pytest.mark.parametrize("name", [m for m in MODELS if m != "linear-accel"])
def test_improvements_do_not_depend_on_units(both, name):
    base, scaled = both
    # closed-form fits on unit-RMS columns are exactly scale-free (round-off); trained ones within half a point
    tol = 1e-3 if name in models.CLOSED_FORM else 0.5
    for comp in ("fv_x", "fv_y", "fv_z", "fw_x", "fw_y", "fw_z"):
        assert abs(base[name][comp] - scaled[name][comp]) < tol, (name, comp, base[name][comp], scaled[name][comp])
