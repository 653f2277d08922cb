"""Eq. 1 and its inverse: analytic cases, round trips, Jacobians, jit(vmap)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import dynamics as D
from helijax import rotations as R

ATTITUDES = [(0.0, 0.0, 0.0), (0.4, -0.3, 1.2), (np.pi, 0.2, -2.0), (0.0, 1.2, 0.5)]


def make_state(q, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0), r=(0.0, 0.0, 0.0)):
    """A state in the default float dtype (float64 inside ``jax.enable_x64``)."""
    dt = jnp.zeros(()).dtype
    return D.join_state(*(jnp.asarray(a, dt) for a in (r, q, v, w)))


def sample_free_motion(s0, f_fn, dt, n, substeps=10):
    """Integrate Eq. 1 with a known f(t) at a fine step; sample every ``substeps``."""
    h = dt / substeps

    def body(y, _):
        # time rides along in the RK4 state so every stage sees f at its own time
        s, t = D.rk4_step(lambda st: (D.state_derivative(st[0], f_fn(st[1])), jnp.ones_like(st[1])), y, h)
        return (D.renormalize(s), t), D.renormalize(s)

    _, s_T = jax.lax.scan(body, (s0, jnp.zeros((), s0.dtype)), None, length=n * substeps)
    return jnp.concatenate([s0[None], s_T[substeps - 1 :: substeps]], axis=0)[:n]


def test_free_fall_gives_zero_f():
    # Bodies tumbling in vacuum from several attitudes: f = 0 by definition; f̃ must agree.
    dt = 0.01

    def one(euler):
        s0 = make_state(R.from_euler(*euler), v=(3.0, -1.0, 2.0), w=(0.5, -0.8, 1.1))
        _, q, v, w = D.split_state(sample_free_motion(s0, lambda t: jnp.zeros(6), dt, 300, substeps=4))
        return D.observed_accelerations(q, v, w, dt)

    f = jax.jit(jax.vmap(one))(jnp.asarray(ATTITUDES, jnp.float32))
    assert f.shape == (len(ATTITUDES), 300, 6)
    # float32 differencing at 100 Hz leaves ~1e-3; a sign error in ω × v or g would give O(1).
    assert float(jnp.max(jnp.abs(f))) < 2e-2


@pytest.mark.parametrize("euler", ATTITUDES)
def test_hover_gives_minus_gravity_in_body_axes(euler):
    q = jnp.broadcast_to(R.from_euler(*euler), (5, 4))
    z = jnp.zeros((5, 3))
    f = D.observed_accelerations(q, z, z, 0.01)
    np.testing.assert_allclose(f[:, :3], -np.broadcast_to(D.gravity_body(q[0]), (5, 3)), atol=1e-5)
    np.testing.assert_allclose(f[:, 3:], 0.0, atol=0)
    # and the rotor must push "up" (−z body) with 1 g when level
    if euler == (0.0, 0.0, 0.0):
        np.testing.assert_allclose(f[0, :3], [0.0, 0.0, -D.GRAVITY], atol=1e-6)


def test_state_derivative_matches_eq1_by_hand():
    q = R.from_euler(0.2, -0.1, 0.7)
    v, w, f = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.1, -0.2, 0.3]), jnp.arange(6.0)
    ds = D.state_derivative(make_state(q, v, w), f)
    C = R.rotation_matrix(q)
    np.testing.assert_allclose(ds[0:3], C @ v, atol=1e-6)
    np.testing.assert_allclose(ds[3:7], 0.5 * R.multiply(q, jnp.concatenate([jnp.zeros(1), w])), atol=1e-6)
    np.testing.assert_allclose(ds[7:10], C.T @ jnp.array([0, 0, D.GRAVITY]) - jnp.cross(w, v) + f[:3], atol=1e-5)
    np.testing.assert_allclose(ds[10:13], f[3:], atol=0)


def test_constant_rate_spin_matches_closed_form_and_keeps_unit_norm():
    # ω constant in the body frame: q(t) = q0 ⊗ exp(ω t / 2), exactly.
    w = jnp.array([0.7, -1.3, 2.1])
    q0 = R.from_euler(0.3, 0.2, -0.4)
    dt, n = 0.01, 1000  # 10 s at 100 Hz
    s0 = make_state(q0, w=w)
    # Only the attitude matters here; with v = 0 and f cancelling gravity the body stays put.
    def f_hold(s):
        return jnp.concatenate([-D.gravity_body(s[3:7]), jnp.zeros(3)])

    def body(s, _):
        s = D.step_constant_f(s, f_hold(s), dt)
        return s, s

    _, s_T = jax.lax.scan(body, s0, None, length=n)
    t = dt * jnp.arange(1, n + 1)
    q_exact = R.multiply(q0, R.from_rotation_vector(t[:, None] * w))
    angle_err = R.angle_between(s_T[:, 3:7], q_exact)
    assert float(jnp.max(angle_err)) < 1e-3
    assert float(jnp.max(jnp.abs(jnp.linalg.norm(s_T[:, 3:7], axis=1) - 1.0))) < 1e-6


def _roundtrip_error(dt):
    # Known time-varying f; recover f̃ from samples; compare away from the ends.
    def f_fn(t):
        return jnp.stack([jnp.sin(2 * t), jnp.cos(3 * t), -9.0 + jnp.sin(t),
                          0.5 * jnp.sin(1.5 * t), 0.3 * jnp.cos(t), 0.8 * jnp.sin(0.7 * t)])

    s0 = make_state(R.from_euler(0.1, 0.2, 0.3), v=(2.0, 0.0, -1.0), w=(0.2, 0.1, -0.3))
    n = int(round(2.0 / dt))
    s_T = sample_free_motion(s0, f_fn, dt, n, substeps=8)
    _, q, v, w = D.split_state(s_T)
    f_obs = D.observed_accelerations(q, v, w, dt)
    t = dt * jnp.arange(n)
    f_true = jax.vmap(f_fn)(t)
    return float(jnp.max(jnp.abs(f_obs - f_true)[1:-1]))


def test_round_trip_error_shrinks_quadratically_with_sample_rate():
    with jax.enable_x64(True):  # float32 round-off would mask the O(dt²) truncation error
        e_coarse, e_fine = _roundtrip_error(0.04), _roundtrip_error(0.02)
    assert e_coarse < 5e-2
    ratio = e_coarse / e_fine
    assert 3.0 < ratio < 5.0, f"central differences should give ~4x smaller error at half the step, got {ratio:.2f}"


def test_jacobian_matches_finite_differences():
    s = make_state(R.from_euler(0.3, -0.2, 0.5), v=(1.0, -2.0, 0.5), w=(0.3, 0.2, -0.1))
    f = jnp.array([0.1, 0.2, -9.0, 0.3, -0.2, 0.1])
    with jax.enable_x64(True):
        s64, f64 = s.astype(jnp.float64), f.astype(jnp.float64)
        J = jax.jit(jax.jacrev(D.state_derivative))(s64, f64)
        eps = 1e-6
        def central(e):
            return (D.state_derivative(s64 + eps * e, f64) - D.state_derivative(s64 - eps * e, f64)) / (2 * eps)

        fd = jax.jit(jax.vmap(central, out_axes=1))(jnp.eye(13))
    np.testing.assert_allclose(J, fd, atol=1e-7)
    # ∂v̇/∂f_v is the identity: the learned accelerations enter Eq. 1 additively.
    Jf = jax.jacrev(D.state_derivative, argnums=1)(s, f)
    np.testing.assert_allclose(Jf[7:13], np.eye(6), atol=0)


def test_jit_vmap_composition_equals_loop():
    qs = jnp.stack([R.from_euler(*e) for e in ATTITUDES]).astype(jnp.float32)
    states = jax.vmap(lambda q: make_state(q, v=(1.0, 2.0, 3.0), w=(0.1, 0.2, 0.3)))(qs)
    fs = jnp.ones((len(ATTITUDES), 6))
    batched = jax.jit(jax.vmap(D.state_derivative))(states, fs)
    looped = jnp.stack([D.state_derivative(s, f) for s, f in zip(states, fs, strict=True)])
    np.testing.assert_allclose(batched, looped, rtol=1e-5, atol=1e-5)  # jit may fuse differently


def test_integrate_with_true_f_reproduces_trajectory():
    # integrate() with a model that returns the f used to make the data reproduces it.
    dt, n = 0.01, 200
    f_T = jnp.stack([jnp.full(n, 0.5), jnp.zeros(n), jnp.full(n, -9.81), jnp.zeros(n), jnp.full(n, 0.2),
                     jnp.zeros(n)], axis=1)
    s0 = make_state(R.from_euler(0.0, 0.0, 0.0))
    s_T, f_used = D.integrate(lambda s, f, c: (f, c), s0, f_T, dt)
    assert s_T.shape == (n + 1, 13) and f_used.shape == (n, 6)
    _, q, v, w = D.split_state(s_T)
    np.testing.assert_allclose(w[-1], [0.0, 0.2 * n * dt, 0.0], atol=1e-5)
    f_obs = D.observed_accelerations(q, v, w, dt)
    np.testing.assert_allclose(f_obs[1:-1], f_T[1:], atol=2e-2)
