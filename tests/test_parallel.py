"""Data-parallel training: the sharded step equals the single-device step (4 forced CPU devices)."""

import json
import os
import subprocess
import sys

import jax
import pytest

from helijax.errors import HelijaxError
from helijax.training import parallel

# Runs in a fresh interpreter: --xla_force_host_platform_device_count only takes effect before JAX starts.
_SCRIPT = r"""
import dataclasses, json
import jax, jax.numpy as jnp, numpy as np
from helijax import configs, features
from helijax.models import relu
from helijax.training import parallel, relu_step

assert len(jax.devices()) == 4, jax.devices()
t = np.arange(3 * 30 * 15, dtype=np.float32).reshape(3, 30, 15)
xy = jnp.asarray(np.sin(0.37 * t) + 0.1 * np.cos(1.3 * t))
index = jnp.asarray([(p, t) for p in range(3) for t in range(4, 30)], jnp.int32)
residual = jnp.asarray(np.cos(0.5 * np.arange(index.shape[0] * 6, dtype=np.float32)).reshape(-1, 6))
D = 5 * 15
data = relu_step.TrainData(xy=xy, index=index, residual=residual, mean_D=jnp.zeros(D), inv_std_D=jnp.ones(D),
                           target_std_H=jnp.ones(6), num_lags=4)
recipe = configs.tiny_recipe(hidden_units=16, batch_size=8, warmup_steps=0)
heads = relu.init_exemplar(jax.random.PRNGKey(0), features.flat_window(xy, index, 4), 16, unit_gain=True)
state = relu_step.init_state(heads, recipe)
single, m1 = relu_step.advance(state, data, jax.random.PRNGKey(3), recipe, 5)
mesh = parallel.batch_mesh()
sharded, m4 = relu_step.advance(parallel.replicate(mesh, state), parallel.replicate(mesh, data),
                                jax.random.PRNGKey(3), recipe, 5, mesh)
print(json.dumps({
    "mse_single": np.asarray(m1["loss"]).tolist(), "mse_sharded": np.asarray(m4["loss"]).tolist(),
    "max_param_diff": max(float(jnp.max(jnp.abs(a - b))) for a, b in
                          zip(jax.tree.leaves(single.params), jax.tree.leaves(sharded.params))),
    "devices": len(sharded.params["W"].sharding.device_set),
}))
"""


def test_sharded_step_matches_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["devices"] == 4
    assert len(got["mse_single"]) == 5
    import numpy as np

    np.testing.assert_allclose(got["mse_sharded"], got["mse_single"], rtol=1e-5, atol=1e-7)
    assert got["max_param_diff"] < 1e-5


def test_batch_must_split_over_the_mesh():
    mesh = parallel.batch_mesh(jax.devices()[:1])
    parallel.check_batch(mesh, 100)  # one device takes any batch
    fake = type("FakeMesh", (), {"shape": {parallel.BATCH_AXIS: 3}})()
    with pytest.raises(HelijaxError, match="does not split over 3 devices"):
        parallel.check_batch(fake, 100)
