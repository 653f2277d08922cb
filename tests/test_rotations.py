"""Quaternion conventions: scalar-first, Hamilton product, q rotates body -> world."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helijax import rotations as R


def random_quaternions(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jnp.float32)


def test_hamilton_product_basis():
    i, j, k = (jnp.eye(4)[n] for n in (1, 2, 3))
    np.testing.assert_allclose(R.multiply(i, j), k, atol=0)
    np.testing.assert_allclose(R.multiply(j, i), -k, atol=0)
    np.testing.assert_allclose(R.multiply(i, i), -jnp.eye(4)[0], atol=0)


def test_yaw_90_takes_body_x_to_world_east():
    # A heading of +90° (nose east): the body x axis points along world +y (east in NED).
    q = R.from_euler(0.0, 0.0, jnp.pi / 2)
    np.testing.assert_allclose(R.rotate(q, jnp.array([1.0, 0.0, 0.0])), [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(R.rotate_inverse(q, jnp.array([0.0, 1.0, 0.0])), [1.0, 0.0, 0.0], atol=1e-6)


def test_rotation_matrix_matches_sandwich_product_and_is_orthonormal():
    q = random_quaternions(64)
    a = jnp.asarray(np.random.default_rng(1).normal(size=(64, 3)), jnp.float32)
    pure = jnp.concatenate([jnp.zeros((64, 1)), a], axis=1)
    sandwich = R.multiply(R.multiply(q, pure), R.conjugate(q))[:, 1:]
    np.testing.assert_allclose(R.rotate(q, a), sandwich, atol=1e-5)
    C = R.rotation_matrix(q)
    np.testing.assert_allclose(jnp.einsum("nij,nkj->nik", C, C), np.broadcast_to(np.eye(3), C.shape), atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.det(C), np.ones(64), atol=1e-5)


def test_composition_order():
    # multiply(p, q) applies q first: C(p ⊗ q) = C(p) C(q).
    p, q = random_quaternions(8, 2), random_quaternions(8, 3)
    np.testing.assert_allclose(
        R.rotation_matrix(R.multiply(p, q)), R.rotation_matrix(p) @ R.rotation_matrix(q), atol=1e-5
    )


def test_euler_round_trip_and_roll_direction():
    rng = np.random.default_rng(4)
    roll, yaw = rng.uniform(-3, 3, 32), rng.uniform(-3, 3, 32)
    pitch = rng.uniform(-1.5, 1.5, 32)
    out = R.to_euler(R.from_euler(roll, pitch, yaw))
    for got, want in zip(out, (roll, pitch, yaw), strict=True):
        np.testing.assert_allclose(got, want, atol=2e-5)
    # Positive roll (right wing down) takes body +y (right) towards world +z (down).
    q = R.from_euler(0.3, 0.0, 0.0)
    np.testing.assert_allclose(R.rotate(q, jnp.array([0.0, 1.0, 0.0]))[2], np.sin(0.3), atol=1e-6)


def test_rotation_vector_round_trip_and_angle_between():
    phi = jnp.asarray(np.random.default_rng(5).normal(size=(32, 3)), jnp.float32)
    phi = phi * (2.5 / jnp.maximum(jnp.linalg.norm(phi, axis=1, keepdims=True), 2.5))  # angles < π
    np.testing.assert_allclose(R.to_rotation_vector(R.from_rotation_vector(phi)), phi, atol=1e-5)
    q = random_quaternions(32, 6)
    dq = R.from_rotation_vector(phi)
    np.testing.assert_allclose(R.angle_between(q, R.multiply(q, dq)), jnp.linalg.norm(phi, axis=1), atol=1e-4)
    # exp at zero has a finite gradient (sinc form).
    g = jax.grad(lambda x: R.from_rotation_vector(x)[1])(jnp.zeros(3))
    np.testing.assert_allclose(g, [0.5, 0.0, 0.0], atol=1e-7)


def test_omega_matrix_is_right_multiplication_by_body_rate():
    q = random_quaternions(16, 7)
    w = jnp.asarray(np.random.default_rng(8).normal(size=(16, 3)), jnp.float32)
    pure = jnp.concatenate([jnp.zeros((16, 1)), w], axis=1)
    np.testing.assert_allclose(
        jnp.einsum("nij,nj->ni", R.omega_matrix(w), q), R.multiply(q, pure), atol=1e-5
    )


@pytest.mark.parametrize("q", [[0.1, 0.2, 0.3, 0.9], [0.7, -0.1, 0.0, 0.7]])
def test_xyzw_reordering(q):
    q = jnp.asarray(q)
    np.testing.assert_array_equal(R.from_xyzw(R.to_xyzw(q)), q)
    assert float(R.from_xyzw(q)[0]) == float(q[3])
