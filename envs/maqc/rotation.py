"""Quaternion and rotation helpers in PyBullet's conventions (spec §1).

Quaternions are (x, y, z, w), body-to-world. Everything is written element-wise, without
small matmuls, so that the GPU's reduced-precision dot products never touch geometry
(``shared/notes/mjx-platform.md`` §8). All functions take a trailing axis and broadcast over
leading ones.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def quat_to_mat(q: Array) -> Array:
    """Rotation matrix R(q) [..., 3, 3] of a unit quaternion (x, y, z, w)."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def mat_vec(r: Array, v: Array) -> Array:
    """R v, element-wise: r [..., 3, 3], v [..., 3]."""
    return jnp.sum(r * v[..., None, :], axis=-1)


def mat_t_vec(r: Array, v: Array) -> Array:
    """R^T v, element-wise."""
    return jnp.sum(r * v[..., :, None], axis=-2)


def mat_mul(a: Array, b: Array) -> Array:
    """A B for [..., 3, 3] matrices, element-wise (full float32 precision on GPU)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def cross(a: Array, b: Array) -> Array:
    """a x b over the last axis."""
    return jnp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product a (x) b, both (x, y, z, w)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def normalize(v: Array, eps: float = 0.0) -> Array:
    """v / |v| over the last axis; returns v unchanged where |v| <= eps."""
    n = jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))
    safe = n > eps
    return jnp.where(safe, v / jnp.where(safe, n, 1.0), v)


def euler_from_quat(q: Array) -> Array:
    """PyBullet's getEulerFromQuaternion: (roll, pitch, yaw), R = Rz(yaw) Ry(pitch) Rx(roll).

    Follows Bullet's ``getEulerZYX`` including its gimbal-lock branches at |sin(pitch)| >= 0.99999.
    """
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    sqx, sqy, sqz, sqw = x * x, y * y, z * z, w * w
    sarg = -2.0 * (x * z - w * y)
    roll = jnp.arctan2(2 * (y * z + w * x), sqw - sqx - sqy + sqz)
    pitch = jnp.arcsin(jnp.clip(sarg, -1.0, 1.0))
    yaw = jnp.arctan2(2 * (x * y + w * z), sqw + sqx - sqy - sqz)
    lo, hi = sarg <= -0.99999, sarg >= 0.99999
    half_pi = jnp.pi / 2
    pitch = jnp.where(lo, -half_pi, jnp.where(hi, half_pi, pitch))
    roll = jnp.where(lo | hi, 0.0, roll)
    yaw = jnp.where(lo, 2 * jnp.arctan2(x, -y), jnp.where(hi, 2 * jnp.arctan2(-x, y), yaw))
    return jnp.stack([roll, pitch, yaw], axis=-1)


def quat_from_euler(rpy: Array) -> Array:
    """PyBullet's getQuaternionFromEuler (Bullet ``setEulerZYX``), returns (x, y, z, w)."""
    hr, hp, hy = rpy[..., 0] * 0.5, rpy[..., 1] * 0.5, rpy[..., 2] * 0.5
    cr, sr = jnp.cos(hr), jnp.sin(hr)
    cp, sp = jnp.cos(hp), jnp.sin(hp)
    cy, sy = jnp.cos(hy), jnp.sin(hy)
    return jnp.stack(
        [
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
            cy * cp * cr + sy * sp * sr,
        ],
        axis=-1,
    )


def intrinsic_xyz_from_mat(r: Array) -> Array:
    """Intrinsic 'XYZ' Euler angles of R = Rx(a) Ry(b) Rz(c), as scipy's ``as_euler('XYZ')``."""
    b = jnp.arcsin(jnp.clip(r[..., 0, 2], -1.0, 1.0))
    a = jnp.arctan2(-r[..., 1, 2], r[..., 2, 2])
    c = jnp.arctan2(-r[..., 0, 1], r[..., 0, 0])
    return jnp.stack([a, b, c], axis=-1)


def xyzw_to_wxyz(q: Array) -> Array:
    """PyBullet (x, y, z, w) to MuJoCo (w, x, y, z)."""
    return jnp.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def wxyz_to_xyzw(q: Array) -> Array:
    """MuJoCo (w, x, y, z) to PyBullet (x, y, z, w)."""
    return jnp.concatenate([q[..., 1:], q[..., :1]], axis=-1)
