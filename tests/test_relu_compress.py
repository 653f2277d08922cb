"""relu-net compressed for the controller: a planted low rank is recovered exactly, dead units go without a trace,
always-on units fold exactly on the data, the rank is chosen on validation, and the compressed model steps,
rolls out and differentiates like the original under jit and vmap."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import configs, features, fitted
from helijax.data import pipeline
from helijax.errors import HelijaxError
from helijax.fitted import Model
from helijax.models import relu, relu_compress
from helijax.mpc import controller

D, N = 20, 12


def _heads(key, W_HxDxN):
    k = jax.random.split(key, 3)
    H, _, n = W_HxDxN.shape
    return {"W": jnp.asarray(W_HxDxN, jnp.float32), "B": 0.3 * jax.random.normal(k[0], (H, n)),
            "w": jax.random.normal(k[1], (H, n)), "b": jax.random.normal(k[2], (H,))}


def _eta(heads, p):
    return np.asarray(relu.eta_shared(heads, jnp.asarray(p, jnp.float32)))


def _ceta(f, rank):
    def run(p):
        c = relu_compress.truncate(f, _Base(), rank)
        return np.asarray(relu_compress.eta(c, jnp.asarray(p, jnp.float32)))
    return run


@dataclasses.dataclass(frozen=True)
class _Base:
    """Stand-in for the base in tests of η alone (truncate only copies it)."""

    coef: jnp.ndarray = dataclasses.field(default_factory=lambda: jnp.zeros((1, 6)))


@pytest.fixture(scope="module")
def windows():
    return np.asarray(jax.random.normal(jax.random.PRNGKey(0), (3000, D)))


def test_a_planted_rank_is_recovered_exactly_and_one_less_is_not(windows):
    """W of all heads fused has rank 3 by construction: rank 3 reproduces η to fp32 precision, rank 2 cannot."""
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    A, C = jax.random.normal(k[0], (D, 3)), jax.random.normal(k[1], (3, 6 * N))
    W = np.transpose(np.asarray(A @ C).reshape(D, 6, N), (1, 0, 2))
    heads = _heads(jax.random.PRNGKey(2), W)
    act = np.full((6, N), 0.5)
    f = relu_compress.factorise(heads, act, windows.T @ windows / len(windows))
    assert f.singular_values[3] < 1e-6 * f.singular_values[0]  # the weighted, whitened G has rank 3 (fp32 W)
    want = _eta(heads, windows)
    np.testing.assert_allclose(_ceta(f, 3)(windows), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
    assert np.abs(_ceta(f, 2)(windows) - want).max() > 1e-2 * np.abs(want).max()


def test_a_unit_never_active_is_dropped_with_no_change(windows):
    """Units with B far below any Wᵀp of the data never act: dropped (the padded width shrinks), η unchanged."""
    W = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (6, D, N))) / np.sqrt(D)
    heads = _heads(jax.random.PRNGKey(4), W)
    heads["B"] = heads["B"].at[:, :4].set(-1e3)  # 4 dead units in every head
    act = np.asarray(relu.active_count(heads, jnp.asarray(windows, jnp.float32))) / len(windows)
    assert np.all(act[:, :4] == 0) and np.all(act[:, 4:] > 0)
    f = relu_compress.factorise(heads, act, windows.T @ windows / len(windows), fold_always_on=False)
    assert f.w_HxN.shape == (6, N - 4)
    fresh = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (500, D)))  # off the data too: they stay dead
    for p in (windows, fresh):
        want = _eta(heads, p)
        np.testing.assert_allclose(_ceta(f, D)(p), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_a_unit_always_active_folds_into_the_linear_term_exactly_on_the_data(windows):
    W = np.asarray(jax.random.normal(jax.random.PRNGKey(6), (6, D, N))) / np.sqrt(D)
    heads = _heads(jax.random.PRNGKey(7), W)
    heads["B"] = heads["B"].at[:, :3].set(1e3)  # 3 units per head on for every window
    act = np.asarray(relu.active_count(heads, jnp.asarray(windows, jnp.float32))) / len(windows)
    f = relu_compress.factorise(heads, act, windows.T @ windows / len(windows))
    assert f.w_HxN.shape == (6, N - 3) and np.abs(f.c_DxH).max() > 0
    want = _eta(heads, windows)
    np.testing.assert_allclose(_ceta(f, D)(windows), want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


@pytest.fixture(scope="module")
def prepared(toy_parts):
    return pipeline.prepare(toy_parts, 50.0, 0.1, 0)  # K = 5, D = 90


@pytest.fixture(scope="module")
def relu_model(prepared):
    """A relu-net on the toy data: its base fitted, exemplar heads (N = 64) with random output weights."""
    base = relu.base_fit(prepared)
    tr = prepared.splits["train"]
    heads = relu.init_exemplar(jax.random.PRNGKey(8), features.flat_window(tr.xy, tr.index, tr.num_lags), 64,
                               unit_gain=True)
    k = jax.random.split(jax.random.PRNGKey(9), 2)
    heads = dict(heads, w=0.05 * jax.random.normal(k[0], heads["w"].shape), b=0.1 * jax.random.normal(k[1], (6,)))
    return Model(params={"base": base, "heads": heads}, name="relu-net", rate_hz=prepared.rate_hz,
                 window_len=prepared.num_lags + 1, controls=tuple(prepared.control_names),
                 predict_window=relu.predict_window)


@pytest.fixture(scope="module")
def compressed(relu_model, prepared):
    config = configs.ReluCompressConfig(ranks=(8, 32, 90), one_step_tolerance=0.002)  # 90 = D: exact on the data
    return fitted.compress(relu_model, prepared, config)


def test_the_rank_is_the_smallest_that_holds_validation_and_test_agrees(compressed, prepared, relu_model):
    cmodel, choice = compressed
    assert choice.met and relu_compress.rank(cmodel.params) == choice.rank < 90
    ref = np.asarray(choice.val_rms["uncompressed"])
    ranks = sorted(int(r) for r in choice.val_rms if r != "uncompressed")
    assert np.all(np.asarray(choice.val_rms[str(choice.rank)]) <= ref * 1.002)
    assert all(np.any(np.asarray(choice.val_rms[str(r)]) > ref * 1.002) for r in ranks if r < choice.rank)
    # on the test split (never read by the choice) one-step predictions agree to a few % of the signal
    te = prepared.splits["test"]
    win = features.window(te.xy, te.index[:2000], te.num_lags)
    want, got = np.asarray(relu_model.predict(win)), np.asarray(cmodel.predict(win))
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.05 * np.sqrt(np.mean(want**2))


def test_compressed_model_rolls_out_and_differentiates_under_jit_and_vmap(compressed, prepared, relu_model):
    cmodel, _ = compressed
    te = prepared.splits["test"]
    win_ExWxF = features.window(te.xy, te.index[:2], te.num_lags)
    s0 = jnp.tile(jnp.array([0, 0, 0, 1, 0, 0, 0, 5.0, 0, 0, 0, 0, 0]), (2, 1))
    u_ExTxC = 0.1 * jax.random.normal(jax.random.PRNGKey(10), (2, 6, len(prepared.control_names)))
    roll = jax.jit(jax.vmap(lambda m, s, w, u: m.rollout(s, w, u), in_axes=(None, 0, 0, 0)))
    s_c, s_u = np.asarray(roll(cmodel, s0, win_ExWxF, u_ExTxC)), np.asarray(roll(relu_model, s0, win_ExWxF, u_ExTxC))
    assert s_c.shape == (2, 6, 13) and np.all(np.isfinite(s_c))
    np.testing.assert_allclose(s_c, s_u, atol=0.05 * np.abs(s_u).max())
    loss = lambda m: lambda u: jnp.sum(m.rollout(s0[0], win_ExWxF[0], u)[:, 7:10] ** 2)  # noqa: E731
    grad = jax.jit(lambda m, u: jax.grad(loss(m))(u))
    g_c, g_u = np.asarray(grad(cmodel, u_ExTxC[0])), np.asarray(grad(relu_model, u_ExTxC[0]))
    assert np.all(np.isfinite(g_c)) and np.abs(g_c).max() > 0
    np.testing.assert_allclose(g_c, g_u, atol=0.1 * np.abs(g_u).max())
    # the controller takes the compressed model as it is, in any matmul dtype
    assert controller.controller_model(cmodel, "bfloat16") is cmodel


def test_only_relu_net_compresses(prepared, relu_model):
    with pytest.raises(HelijaxError, match=r"only relu-net \(and relu-net-ms\) can be compressed \(got mlp\)"):
        fitted.compress(dataclasses.replace(relu_model, name="mlp"), prepared)
    with pytest.raises(HelijaxError, match=r"^config: ranks = \[0\]: must be a non-empty list of positive integers$"):
        configs.ReluCompressConfig(ranks=(0,)).validate()
