"""Per-drone pinhole cameras of the MA2CL variant (spec ``shared/spec/maqc.md`` §7.1), pure JAX.

Status: the ray model, the ground plane (1 m checker, its four colours) and the sky, with the
z-buffer and MA2CL's depth code. Drones, landmarks and shadows are not cast yet (issue 3); where
they would be, this renders ground or sky.

Conventions: output ``uint8[A, 48, 64, 4]`` (row 0 = top), channels R, G, B and
A = floor(255 * z_b). Everything is element-wise (no small matmuls) for full float32 precision
on GPUs.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
from jax import Array

from envs.maqc import rotation as rot
from envs.maqc.constants import DRONE

BACKGROUND_ZB = float(np.nextafter(np.float32(1.0), np.float32(0.0)))  # 0.99999994
# Ground colours (spec §7.1): even squares white, odd light blue; lit / in shadow.
GROUND_RGB = np.array(
    [[[239, 239, 239], [222, 222, 222]], [[162, 186, 224], [150, 173, 208]]], np.uint8
)  # [parity, shadow, rgb]


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera parameters (TinyRenderer defaults of the MA2CL variant)."""

    width: int = 64
    height: int = 48
    fov_deg: float = 60.0  # vertical, with aspect 1.0: also horizontal
    near: float = DRONE.arm  # L = 0.0397 m
    far: float = 3.0
    eye_offset: float = DRONE.arm  # along world z


def camera_basis(pos: Array, quat: Array, cfg: CameraConfig = CameraConfig()) -> tuple[Array, Array, Array, Array]:
    """Eye, forward, right, up [A, 3] for drones at pos [A, 3], quat [A, 4] (roll is ignored)."""
    eye = pos + jnp.asarray([0.0, 0.0, cfg.eye_offset], pos.dtype)
    r = rot.quat_to_mat(quat)
    target = pos + 1000.0 * r[..., 0]  # p + R (1000, 0, 0)
    fwd = rot.normalize(target - eye)
    ez = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], pos.dtype), fwd.shape)
    right = rot.normalize(rot.cross(fwd, ez))
    up = rot.cross(right, fwd)
    return eye, fwd, right, up


def pixel_offsets(cfg: CameraConfig = CameraConfig(), dtype=jnp.float32) -> tuple[Array, Array]:
    """Normalised image coordinates [H, W] of TinyRenderer's samples (left/bottom pixel edges)."""
    c = jnp.arange(cfg.width, dtype=dtype)
    r = jnp.arange(cfg.height, dtype=dtype)
    x = 2.0 * c / cfg.width - 1.0
    y = 1.0 - 2.0 * (r + 1.0) / cfg.height
    return jnp.broadcast_to(x[None, :], (cfg.height, cfg.width)), jnp.broadcast_to(y[:, None], (cfg.height, cfg.width))


def ray_directions(fwd: Array, right: Array, up: Array, cfg: CameraConfig = CameraConfig()) -> Array:
    """Ray directions [A, H, W, 3] with d . fwd = 1, so a ray parameter is the depth along f."""
    x, y = pixel_offsets(cfg, fwd.dtype)
    t = np.tan(np.deg2rad(cfg.fov_deg) / 2)
    return (fwd[:, None, None, :] + (x[..., None] * t) * right[:, None, None, :]
            + (y[..., None] * t) * up[:, None, None, :])


def depth_buffer(z: Array, cfg: CameraConfig = CameraConfig()) -> Array:
    """OpenGL z-buffer z_b = far/(far-near) (1 - near/z); background (inf or clipped) -> 0.99999994."""
    visible = (z >= cfg.near) & (z <= cfg.far)
    zb = cfg.far / (cfg.far - cfg.near) * (1.0 - cfg.near / jnp.where(visible, z, 1.0))
    return jnp.where(visible, zb, BACKGROUND_ZB).astype(jnp.float32)


def depth_code(zb: Array) -> Array:
    """MA2CL's alpha channel: floor(255 * float32(z_b)) as uint8."""
    return jnp.floor(255.0 * zb.astype(jnp.float32)).astype(jnp.uint8)


def ground_hit(eye: Array, dirs: Array) -> tuple[Array, Array]:
    """Depth [A, H, W] of the ground plane z = 0 along each ray (inf if missed), and the hit xy."""
    dz = dirs[..., 2]
    down = dz < 0
    t = jnp.where(down, -eye[:, None, None, 2] / jnp.where(down, dz, -1.0), jnp.inf)
    t = jnp.where(eye[:, None, None, 2] > 0, t, jnp.inf)
    xy = eye[:, None, None, :2] + jnp.where(down, t, 0.0)[..., None] * dirs[..., :2]
    return t, xy


def render(pos: Array, quat: Array, cfg: CameraConfig = CameraConfig()) -> tuple[Array, Array, Array]:
    """Ground and sky seen by every drone.

    Args:
      pos, quat: drone poses [A, 3], [A, 4] (x, y, z, w).

    Returns:
      (rgba u8[A, H, W, 4], z_b f32[A, H, W], metric depth f32[A, H, W], inf where empty).
    """
    eye, fwd, right, up = camera_basis(pos, quat, cfg)
    dirs = ray_directions(fwd, right, up, cfg)
    z, xy = ground_hit(eye, dirs)
    zb = depth_buffer(z, cfg)
    visible = zb < BACKGROUND_ZB
    parity = (jnp.floor(xy[..., 0]) + jnp.floor(xy[..., 1])).astype(jnp.int32) % 2
    shadow = jnp.zeros_like(parity)  # shadows: issue 3
    rgb = jnp.asarray(GROUND_RGB)[parity, shadow]
    rgb = jnp.where(visible[..., None], rgb, jnp.uint8(255))
    rgba = jnp.concatenate([rgb, depth_code(zb)[..., None]], axis=-1)
    return rgba, zb, jnp.where(visible, z, jnp.inf)
