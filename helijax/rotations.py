"""Quaternion and rotation maths used by Eq. 1 of Punjani & Abbeel (2015).

Convention (one for the whole project):
  * Quaternions are **scalar-first**, ``q = [w, x, y, z]``, unit norm, Hamilton
    product (``i*j = k``).
  * ``q`` rotates **body -> world**: a body-frame vector ``a_b`` has world
    coordinates ``a_w = q ⊗ [0, a_b] ⊗ q*``, i.e. ``a_w = C12(q) @ a_b``.
    Frame 1 of the paper is the world (NED: x north, y east, z down), frame 2
    is the body (x forward, y right, z down).
  * Angular velocity ``ω`` is expressed in the body frame, so the kinematics of
    Eq. 1 read ``q̇ = ½ q ⊗ [0, ω] = ½ Ω(ω) q`` with ``Ω`` from
    :func:`omega_matrix` (the paper's ω̂).
  * Euler angles are the aerospace Z-Y-X (yaw ψ, pitch θ, roll φ) sequence,
    ``C12 = Rz(ψ) Ry(θ) Rx(φ)``; used only for plots and for data sources that
    log them.

Every function works on the trailing axis and broadcasts over leading axes,
so it composes with ``jit`` and ``vmap``. Inputs may be NumPy or JAX arrays.
"""

from __future__ import annotations

import jax.numpy as jnp


def normalize(q):
    """Return ``q / |q|`` (any leading shape, trailing axis of 4)."""
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def conjugate(q):
    """Quaternion conjugate ``[w, -x, -y, -z]``; the inverse of a unit quaternion."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def multiply(p, q):
    """Hamilton product ``p ⊗ q`` (rotation ``q`` first, then ``p``)."""
    pw, px, py, pz = jnp.moveaxis(p, -1, 0)
    qw, qx, qy, qz = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def rotation_matrix(q):
    """``C12(q)``: the 3x3 matrix taking body-frame vectors to the world frame.

    ``q`` need not be normalised; it is normalised here so that the result is
    always a rotation.
    """
    q = normalize(q)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def rotate(q, a_body):
    """World coordinates ``C12(q) a`` of the body-frame vector ``a``."""
    return jnp.einsum("...ij,...j->...i", rotation_matrix(q), a_body)


def rotate_inverse(q, a_world):
    """Body coordinates ``C12(q)ᵀ a`` of the world-frame vector ``a``."""
    return jnp.einsum("...ji,...j->...i", rotation_matrix(q), a_world)


def omega_matrix(omega):
    """The 4x4 matrix ``Ω(ω)`` with ``Ω(ω) q = q ⊗ [0, ω]`` (paper's ω̂, body rates)."""
    p, q_, r = jnp.moveaxis(omega, -1, 0)
    z = jnp.zeros_like(p)
    rows = [
        [z, -p, -q_, -r],
        [p, z, r, -q_],
        [q_, -r, z, p],
        [r, q_, -p, z],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def quaternion_derivative(q, omega):
    """``q̇ = ½ Ω(ω) q`` for body-frame angular velocity ``ω`` (Eq. 1, second row)."""
    return 0.5 * jnp.einsum("...ij,...j->...i", omega_matrix(omega), q)


def from_axis_angle(axis, angle):
    """Unit quaternion of a rotation by ``angle`` [rad] about the unit ``axis``."""
    half = 0.5 * jnp.asarray(angle)[..., None]
    return jnp.concatenate([jnp.cos(half), jnp.sin(half) * axis], axis=-1)


def from_rotation_vector(phi):
    """Unit quaternion ``exp(φ/2)`` of the rotation vector ``φ`` [rad]; exact near 0."""
    th2 = jnp.sum(phi * phi, axis=-1, keepdims=True)
    small = th2 < 1e-8
    # Series below |φ| = 1e-4 keeps the value and the gradient finite at φ = 0.
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    w = jnp.where(small, 1.0 - th2 / 8.0, jnp.cos(0.5 * th))
    scale = jnp.where(small, 0.5 - th2 / 48.0, jnp.sin(0.5 * th) / th)
    return jnp.concatenate([w, scale * phi], axis=-1)


def to_rotation_vector(q):
    """Rotation vector ``φ`` (axis times angle in [0, π]) of a unit quaternion."""
    q = normalize(q)
    q = jnp.where(q[..., :1] < 0, -q, q)  # q and -q are the same rotation
    vec = q[..., 1:]
    s = jnp.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * jnp.arctan2(s, q[..., :1])
    scale = jnp.where(s > 1e-12, angle / jnp.where(s > 1e-12, s, 1.0), 2.0)
    return scale * vec


def angle_between(q1, q2):
    """Angle [rad] of the rotation taking attitude ``q1`` to ``q2`` (in [0, π])."""
    d = multiply(conjugate(normalize(q1)), normalize(q2))
    return 2.0 * jnp.arctan2(jnp.linalg.norm(d[..., 1:], axis=-1), jnp.abs(d[..., 0]))


def from_euler(roll, pitch, yaw):
    """Quaternion of the Z-Y-X Euler angles (yaw ψ, then pitch θ, then roll φ) [rad]."""
    cr, sr = jnp.cos(0.5 * roll), jnp.sin(0.5 * roll)
    cp, sp = jnp.cos(0.5 * pitch), jnp.sin(0.5 * pitch)
    cy, sy = jnp.cos(0.5 * yaw), jnp.sin(0.5 * yaw)
    return jnp.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def to_euler(q):
    """Z-Y-X Euler angles ``(roll, pitch, yaw)`` [rad] of a quaternion; pitch in [-π/2, π/2]."""
    w, x, y, z = jnp.moveaxis(normalize(q), -1, 0)
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def from_xyzw(q_xyzw):
    """Reorder a scalar-last quaternion ``[x, y, z, w]`` (as in Stanford logs) to scalar-first."""
    return jnp.concatenate([q_xyzw[..., 3:], q_xyzw[..., :3]], axis=-1)


def to_xyzw(q):
    """Reorder a scalar-first quaternion to scalar-last ``[x, y, z, w]``."""
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)
