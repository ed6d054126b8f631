"""Per-drone pinhole cameras of the MA2CL variant (spec ``shared/spec/maqc.md`` §7.1), pure JAX.

An analytic ray caster: every pixel's ray is intersected with the ground plane (1 m checker, four
colours), every drone (a primitive proxy of the Crazyflie: body box, two diagonal arm bars, four
motor housings and four parked propeller blades, fitted to the fixture frames) and the four landmarks (sphere, cube, an ellipsoid
duck, a two-sphere teddy). A second ray from each hit towards the light gives hard shadows. The
TinyRenderer pixel model, near/far clipping, z-buffer and MA2CL's depth code follow the spec
exactly; object shading is Lambertian with the renderer's ambient term.

Conventions: frames ``uint8[A, 48, 64, 4]`` (row 0 = top), channels R, G, B and
A = floor(255 * z_b); or with ``depth="metric"`` A is replaced by nothing and a float depth map is
returned alongside (see ``render``). All arithmetic is element-wise (no small matmuls), so float32
results are the same on CPU and GPU. The caster is a pure function of poses: jit and vmap it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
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
LIGHT_DIR = np.array([-50.0, 30.0, 100.0]) / np.linalg.norm([-50.0, 30.0, 100.0])
AMBIENT = 0.6
DIFFUSE = 0.39  # fitted: ground white (255) renders 239 lit at n.l = 0.864
SHADOW_DIFFUSE = 0.8  # fraction of the diffuse term left in shadow (ground: 222 vs 239)
_INF = jnp.inf


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Static camera parameters (TinyRenderer defaults of the MA2CL variant)."""

    width: int = 64
    height: int = 48
    fov_deg: float = 60.0  # vertical, with aspect 1.0: also horizontal
    near: float = DRONE.arm  # L = 0.0397 m
    far: float = 3.0
    eye_offset: float = DRONE.arm  # along world z
    shadows: bool = True


@dataclasses.dataclass(frozen=True)
class DroneShape:
    """Body-frame primitive proxy of the Crazyflie 2.x visual mesh (metres; the mesh is not in shared/).

    Fitted to the fixture frames (own propellers in the bottom corners, a drone seen from 0.25 m):
    see ``python -m envs.maqc.verify`` for the segmentation IoU it reaches.
    """

    body_half: tuple[float, float, float] = (0.015, 0.011, 0.009)
    body_z: float = 0.004
    arm_half_length: float = 0.043  # along each diagonal, from the centre
    arm_half_width: float = 0.003
    arm_half_height: float = 0.003
    arm_z: float = 0.0
    motor_xy: float = 0.033  # motor housings: boxes at (+-motor_xy, +-motor_xy)
    motor_z: float = 0.0
    motor_half: tuple[float, float, float] = (0.004, 0.004, 0.0125)
    # Propellers (cx, cy, z, half length, half width, angle in degrees about z): the front pair
    # fitted to the tips the own camera sees in its bottom corners (the mesh is not mirror
    # symmetric); the rear pair mirrors the front one in x.
    blades: tuple = (
        (0.032, 0.032, 0.010, 0.026, 0.006, -20.0),
        (0.026, -0.026, 0.016, 0.024, 0.002, 20.0),
        (-0.032, 0.032, 0.010, 0.026, 0.006, 20.0),
        (-0.026, -0.026, 0.016, 0.024, 0.002, -20.0),
    )
    albedo: float = 127.0  # grey: 76 at ambient light
    diffuse: float = 0.0  # the fixture drones are almost flat grey (76 in 2/3 of their pixels)


DRONE_SHAPE = DroneShape()
# Landmark albedos (0-255) and the sphere's checker (black / white).
DUCK_RGB = np.array([255.0, 215.0, 0.0])
TEDDY_RGB = np.array([255.0, 102.0, 102.0])
CUBE_RGB = np.array([255.0, 255.0, 255.0])
# Landmark proxies in each body frame (origin = spawn point; spec §5 sizes).
SPHERE_R = 0.03
CUBE_HALF = 0.025
DUCK_CENTRE, DUCK_RADII = (-0.01, 0.045, 0.0), (0.035, 0.04, 0.03)
TEDDY_SPHERES = (((0.07, 0.06, 0.03), 0.03), ((0.07, 0.06, 0.07), 0.02))


class Frames(NamedTuple):
    """What ``render`` returns, per drone."""

    rgba: Array  # uint8 [A, H, W, 4]: R, G, B, depth code (or 255 with metric depth)
    z_buffer: Array  # float32 [A, H, W], background 0.99999994
    depth: Array  # float32 [A, H, W], metric depth along the camera axis, inf where empty
    seg: Array  # int32 [A, H, W]: -1 sky, 0 ground, 1..N drones, N+1.. landmarks (PyBullet ids)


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


# --- primitives -------------------------------------------------------------------------------
# Vectors are (x, y, z) tuples of same-shaped arrays (structure of arrays): every operation below
# is element-wise, so XLA fuses a whole pass over the scene into a few kernels. A primitive maps a
# ray (o, d) in its own frame to (entry t, exit t, entry normal); a miss has entry inf, exit -inf.


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _safe_inv(d):
    return 1.0 / jnp.where(jnp.abs(d) < 1e-12, jnp.where(d < 0, -1e-12, 1e-12), d)


def _box(o, d, centre, half):
    """Axis-aligned box: slab test; the entry normal is the axis that set the entry."""
    lo, hi, normal_sign = [], [], []
    for i in range(3):
        inv = _safe_inv(d[i])
        t1 = (centre[i] - half[i] - o[i]) * inv
        t2 = (centre[i] + half[i] - o[i]) * inv
        lo.append(jnp.minimum(t1, t2))
        hi.append(jnp.maximum(t1, t2))
        normal_sign.append(-jnp.sign(d[i]))
    t0 = jnp.maximum(jnp.maximum(lo[0], lo[1]), lo[2])
    t1 = jnp.minimum(jnp.minimum(hi[0], hi[1]), hi[2])
    hit = t0 <= t1
    zero = jnp.zeros_like(t0)
    normal = tuple(jnp.where(lo[i] == t0, normal_sign[i], zero) for i in range(3))
    return jnp.where(hit, t0, _INF), jnp.where(hit, t1, -_INF), normal


def _ellipsoid(o, d, centre, radii):
    """Ellipsoid (a sphere when the radii are equal): unit-sphere test in scaled coordinates."""
    oc = tuple((o[i] - centre[i]) / radii[i] for i in range(3))
    ds = tuple(d[i] / radii[i] for i in range(3))
    a = _dot(ds, ds)
    b = _dot(oc, ds)
    disc = b * b - a * (_dot(oc, oc) - 1.0)
    hit = disc >= 0
    sq = jnp.sqrt(jnp.where(hit, disc, 0.0))
    t0 = (-b - sq) / a
    t1 = (-b + sq) / a
    normal = tuple((oc[i] + t0 * ds[i]) / radii[i] for i in range(3))
    return jnp.where(hit, t0, _INF), jnp.where(hit, t1, -_INF), normal


def _blade(o, d, blade):
    """One two-blade propeller parked at a fixed angle: a zero-thickness bar in a z-plane."""
    cx, cy, cz, half_len, half_wid, angle = blade
    t = (cz - o[2]) * _safe_inv(d[2])
    ax = o[0] + t * d[0] - cx
    ay = o[1] + t * d[1] - cy
    c, s = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
    hit = (jnp.abs(c * ax + s * ay) <= half_len) & (jnp.abs(c * ay - s * ax) <= half_wid)
    zero = jnp.zeros_like(t)
    return jnp.where(hit, t, _INF), jnp.where(hit, t, -_INF), (zero, zero, -jnp.sign(d[2]))


def _turn_z(v, c, s):
    """Rotate a vector about z by the angle with cosine c and sine s."""
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


def _drone(o, d, shape: DroneShape):
    """The Crazyflie proxy in its body frame: body, arms, motor housings and propellers."""
    parts = [_box(o, d, (0.0, 0.0, shape.body_z), shape.body_half)]
    s = np.sqrt(0.5)
    arm_half = (shape.arm_half_length, shape.arm_half_width, shape.arm_half_height)
    for sign in (1.0, -1.0):  # the two diagonal bars of the X, in frames turned by +-45 deg
        t0, t1, n = _box(_turn_z(o, s, -sign * s), _turn_z(d, s, -sign * s), (0.0, 0.0, shape.arm_z), arm_half)
        parts.append((t0, t1, _turn_z(n, s, sign * s)))
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            centre = (sx * shape.motor_xy, sy * shape.motor_xy, shape.motor_z)
            parts.append(_box(o, d, centre, shape.motor_half))
    parts += [_blade(o, d, b) for b in shape.blades]
    return parts


def _landmark(k: int, o, d):
    """Primitives of landmark k (spec §5 order) in its body frame."""
    if k == 0:
        return [_ellipsoid(o, d, (0.0, 0.0, 0.0), (SPHERE_R,) * 3)]
    if k == 1:
        return [_box(o, d, (0.0, 0.0, 0.0), (CUBE_HALF,) * 3)]
    if k == 2:
        return [_ellipsoid(o, d, DUCK_CENTRE, DUCK_RADII)]
    return [_ellipsoid(o, d, c, (r,) * 3) for c, r in TEDDY_SPHERES]


_LANDMARK_ALBEDO = (None, CUBE_RGB, DUCK_RGB, TEDDY_RGB)


def _to_local(o, d, pos, quat):
    """A ray into a body frame, R^T (o - p) and R^T d, plus R's columns for normals back out."""
    r = rot.quat_to_mat(quat)  # [3, 3]
    cols = tuple((r[0, j], r[1, j], r[2, j]) for j in range(3))
    rel = tuple(o[i] - pos[i] for i in range(3))
    return tuple(_dot(cols[j], rel) for j in range(3)), tuple(_dot(cols[j], d) for j in range(3)), cols


def _primitives(kind, k, o, d, shape):
    return _drone(o, d, shape) if kind == "drone" else _landmark(k, o, d)


def _shadowed(points, pos, quat, lm_pos, lm_quat, shape):
    """True where the ray from a point towards the light hits any object.

    The drones are tested in a ``lax.scan``: that makes XLA materialise the points once instead
    of fusing the whole primary pass into every shadow test (measured 17x slower on CPU).
    """
    light = tuple(jnp.full_like(points[0], LIGHT_DIR[i]) for i in range(3))

    def blocked_by(kind, k, p, q):
        o, d, _ = _to_local(points, light, p, q)
        hit = jnp.zeros(points[0].shape, bool)
        for t0, t1, _ in _primitives(kind, k, o, d, shape):
            hit |= (t1 > 1e-4) & (t0 <= t1)
        return hit

    def drone(blocked, pose):
        return blocked | blocked_by("drone", 0, *pose), None

    blocked, _ = jax.lax.scan(drone, jnp.zeros(points[0].shape, bool), (pos, quat))
    for k in range(lm_pos.shape[0]):
        blocked |= blocked_by("landmark", k, lm_pos[k], lm_quat[k])
    return blocked


def render(
    pos: Array,
    quat: Array,
    lm_pos: Array | None = None,
    lm_quat: Array | None = None,
    cfg: CameraConfig = CameraConfig(),
    shape: DroneShape = DRONE_SHAPE,
) -> Frames:
    """Every drone's camera frame of one scene.

    Args:
      pos, quat: drone poses [A, 3], [A, 4] (x, y, z, w).
      lm_pos, lm_quat: landmark body poses [L, 3], [L, 4] in spec §5 order (L = 0..4), or None.

    Returns:
      ``Frames``; jit/vmap over scenes for batches of environments.
    """
    eye, fwd, right, up = camera_basis(pos, quat, cfg)
    return render_views(eye, fwd, right, up, pos, quat, lm_pos, lm_quat, cfg, shape)


def look_at(eye: Array, target: Array) -> tuple[Array, Array, Array, Array]:
    """Camera basis [V, 3] x 4 of V external cameras (world-z up hint), for ``render_views``."""
    fwd = rot.normalize(target - eye)
    ez = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0], eye.dtype), fwd.shape)
    right = rot.normalize(rot.cross(fwd, ez))
    return eye, fwd, right, rot.cross(right, fwd)


def render_views(
    eye: Array, fwd: Array, right: Array, up: Array,
    pos: Array, quat: Array, lm_pos: Array | None = None, lm_quat: Array | None = None,
    cfg: CameraConfig = CameraConfig(), shape: DroneShape = DRONE_SHAPE,
) -> Frames:
    """Frames of V cameras with bases [V, 3] of the scene of drones (pos, quat) and landmarks.

    ``render`` puts one camera on every drone; evaluation videos use this with a chase or
    overview camera (any resolution through ``cfg``).
    """
    dtype = pos.dtype
    if lm_pos is None:
        lm_pos, lm_quat = jnp.zeros((0, 3), dtype), jnp.zeros((0, 4), dtype)
    n = pos.shape[0]
    dirs4 = ray_directions(fwd, right, up, cfg)  # [V, H, W, 3]
    dirs = tuple(dirs4[..., i] for i in range(3))
    origin = tuple(jnp.broadcast_to(eye[:, None, None, i], dirs[0].shape) for i in range(3))

    z, xy = ground_hit(eye, dirs4)
    z = jnp.where(z <= cfg.far, z, _INF)
    zero = jnp.zeros_like(z)
    hits = (z, zero, zero, jnp.ones_like(z), jnp.where(jnp.isfinite(z), 0, -1), jnp.zeros(z.shape, bool))

    def closest(hits, obj_id, o, d, cols, parts, sphere=False):
        """Keep the nearest visible surface: (depth, normal xyz, segmentation id, checker)."""
        z, nx, ny, nz, seg, checker = hits
        for t0, t1, n_loc in parts:
            t = jnp.where(t0 >= cfg.near, t0, jnp.where(t1 >= cfg.near, t1, _INF))
            closer = (t < z) & (t <= cfg.far)
            z = jnp.where(closer, t, z)
            n_w = [cols[0][i] * n_loc[0] + cols[1][i] * n_loc[1] + cols[2][i] * n_loc[2] for i in range(3)]
            nx, ny, nz = (jnp.where(closer, n_w[i], v) for i, v in enumerate((nx, ny, nz)))
            seg = jnp.where(closer, obj_id, seg)
            if sphere:  # the sphere landmark's black and white checker texture
                hit = tuple(o[i] + t * d[i] for i in range(3))
                u = jnp.floor(4.0 * jnp.arctan2(hit[1], hit[0]) / np.pi)
                v = jnp.floor(4.0 * jnp.arcsin(jnp.clip(hit[2] / SPHERE_R, -1.0, 1.0)) / np.pi)
                checker = jnp.where(closer, (u + v).astype(jnp.int32) % 2 == 0, checker)
        return z, nx, ny, nz, seg, checker

    # Drones in a scan (one compiled body whatever N is; unrolled, XLA re-evaluates the select
    # chain per consumer and compile time explodes: 5 min for N = 16), landmarks unrolled.
    def drone(hits, x):
        i, p, q = x
        o, d, cols = _to_local(origin, dirs, p, q)
        return closest(hits, i + 1, o, d, cols, _drone(o, d, shape)), None

    hits, _ = jax.lax.scan(drone, hits, (jnp.arange(n), pos, quat))
    for k in range(lm_pos.shape[0]):
        o, d, cols = _to_local(origin, dirs, lm_pos[k], lm_quat[k])
        hits = closest(hits, n + 1 + k, o, d, cols, _landmark(k, o, d), sphere=k == 0)
    z, nx, ny, nz, seg, checker = hits
    normal = (nx, ny, nz)
    # albedo from the segmentation id: drones grey, then sphere (white/black), cube, duck, teddy
    is_drone = (seg >= 1) & (seg <= n)
    albedo = []
    for i in range(3):
        a = jnp.where(is_drone, shape.albedo, 0.0)
        for k in range(lm_pos.shape[0]):
            value = 255.0 if k == 0 else float(_LANDMARK_ALBEDO[k][i])
            a = jnp.where(seg == n + 1 + k, value, a)
        albedo.append(a)

    hit_any = jnp.isfinite(z)
    ground = seg == 0
    if cfg.shadows:
        zh = jnp.where(hit_any, z, 0.0)
        points = tuple(origin[i] + zh * dirs[i] + 1e-4 * normal[i] for i in range(3))
        shadow = _shadowed(points, pos, quat, lm_pos, lm_quat, shape) & hit_any
    else:
        shadow = jnp.zeros(z.shape, bool)

    # Channels are built as scalars per pixel and packed into one uint32 that is bitcast to
    # [..., 4] bytes: a stack/concatenate over channels made XLA re-evaluate the whole scene per
    # channel inside one fusion (measured 30x slower on CPU).
    odd = (jnp.floor(xy[..., 0]) + jnp.floor(xy[..., 1])).astype(jnp.int32) % 2 == 1
    norm = jnp.sqrt(_dot(normal, normal))
    n_dot_l = jnp.maximum(_dot(normal, tuple(float(x) for x in LIGHT_DIR)) / jnp.where(norm > 0, norm, 1.0), 0.0)
    diffuse = jnp.where((seg >= 1) & (seg <= n), shape.diffuse, DIFFUSE)
    light = AMBIENT + diffuse * n_dot_l * jnp.where(shadow, SHADOW_DIFFUSE, 1.0)
    black = checker & (seg == n + 1)
    zb = depth_buffer(z, cfg)
    packed = depth_code(zb).astype(jnp.uint32) << 24
    for i in range(3):
        ground_c = jnp.where(odd, jnp.where(shadow, GROUND_RGB[1, 1, i], GROUND_RGB[1, 0, i]),
                             jnp.where(shadow, GROUND_RGB[0, 1, i], GROUND_RGB[0, 0, i])).astype(jnp.float32)
        obj_c = jnp.clip(jnp.floor(jnp.where(black, 0.0, albedo[i]) * light), 0, 255).astype(jnp.float32)
        c = jnp.where(hit_any, jnp.where(ground, ground_c, obj_c), 255.0)
        packed = packed | (c.astype(jnp.uint32) << (8 * i))
    rgba = jax.lax.bitcast_convert_type(packed, jnp.uint8)  # little-endian: bytes R, G, B, A
    return Frames(rgba, zb, jnp.where(hit_any, z, _INF).astype(jnp.float32), seg.astype(jnp.int32))


def metric_frames(frames: Frames, far: float = CameraConfig.far) -> Array:
    """float32 [A, H, W, 4]: R, G, B (0-255) and linear depth in metres (far where empty)."""
    depth = jnp.where(jnp.isfinite(frames.depth), frames.depth, far)
    return jnp.concatenate([frames.rgba[..., :3].astype(jnp.float32), depth[..., None]], axis=-1)
