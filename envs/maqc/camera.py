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


IMAGE_SHAPE = (CameraConfig.height, CameraConfig.width, 4)
"""One drone's observation frame (height, width, RGB-D channels): what the networks are built for."""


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


def _box(o, d, centre, half, light):
    """Axis-aligned box: slab test; n . l of the entry face (the axis that set the entry)."""
    lo, hi, nl = [], [], []
    for i in range(3):
        # The slab's two planes are at t = (c - o) / d -+ h / |d|: their midpoint and half-width,
        # so no min / max is needed to order them (fewer operations per pixel and box).
        inv = _safe_inv(d[i])
        mid = (centre[i] - o[i]) * inv
        half_t = half[i] * jnp.abs(inv)
        lo.append(mid - half_t)
        hi.append(mid + half_t)
        nl.append(-jnp.sign(d[i]) * light[i])
    t0 = jnp.maximum(jnp.maximum(lo[0], lo[1]), lo[2])
    t1 = jnp.minimum(jnp.minimum(hi[0], hi[1]), hi[2])
    hit = t0 <= t1
    ndl = jnp.where(lo[0] == t0, nl[0], jnp.where(lo[1] == t0, nl[1], nl[2]))
    return jnp.where(hit, t0, _INF), jnp.where(hit, t1, -_INF), ndl


def _ellipsoid(o, d, centre, radii, light):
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
    ndl = _dot(normal, light) * jax.lax.rsqrt(jnp.maximum(_dot(normal, normal), 1e-30))
    return jnp.where(hit, t0, _INF), jnp.where(hit, t1, -_INF), ndl


def _blade(o, d, blade, light, mirrored=False):
    """A two-blade propeller parked at a fixed angle: a zero-thickness bar in a z-plane.

    ``mirrored`` also tests the bar's mirror image in x (a second propeller of the same height),
    at no extra cost: one plane intersection, the hit point's |x| against one bar.
    """
    cx, cy, cz, half_len, half_wid, angle = blade
    t = (cz - o[2]) * _safe_inv(d[2])
    px = o[0] + t * d[0]
    ax = (jnp.abs(px) if mirrored else px) - cx
    ay = o[1] + t * d[1] - cy
    c, s = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
    hit = (jnp.abs(c * ax + s * ay) <= half_len) & (jnp.abs(c * ay - s * ax) <= half_wid)
    return jnp.where(hit, t, _INF), jnp.where(hit, t, -_INF), -jnp.sign(d[2]) * light[2]


def _blade_pairs(blades):
    """Group the propellers into x-mirror pairs (each bar on one side of x = 0): [(blade, mirrored)]."""
    out, left = [], list(blades)
    while left:
        b = left.pop(0)
        cx, cy, cz, hl, hw, ang = b
        a = np.deg2rad(ang)
        one_side = abs(cx) > hl * abs(np.cos(a)) + hw * abs(np.sin(a))
        twin = (-cx, cy, cz, hl, hw, -ang)
        match = [j for j, o in enumerate(left) if np.allclose(o, twin)] if one_side else []
        if match:
            left.pop(match[0])
            out.append((b if cx > 0 else twin, True))
        else:
            out.append((b, False))
    return out


def _drone(o, d, shape: DroneShape, light):
    """The Crazyflie proxy in its body frame: body, arms, motor housings and propellers.

    Each part is (entry t, exit t, n . l); ``light`` is the light direction in the body frame.
    """
    parts = [_box(o, d, (0.0, 0.0, shape.body_z), shape.body_half, light)]
    # The two diagonal bars of the X, both tested in the frame turned by -45 deg about z
    # (u = (x + y) / sqrt 2, v = (y - x) / sqrt 2): one bar is long in u, the other in v.
    s = float(np.sqrt(0.5))
    turn = lambda v: (s * (v[0] + v[1]), s * (v[1] - v[0]), v[2])  # noqa: E731
    o_t, d_t, l_t = turn(o), turn(d), turn(light)
    length, width, height = shape.arm_half_length, shape.arm_half_width, shape.arm_half_height
    for half in ((length, width, height), (width, length, height)):
        parts.append(_box(o_t, d_t, (0.0, 0.0, shape.arm_z), half, l_t))
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            centre = (sx * shape.motor_xy, sy * shape.motor_xy, shape.motor_z)
            parts.append(_box(o, d, centre, shape.motor_half, light))
    parts += [_blade(o, d, b, light, mirrored) for b, mirrored in _blade_pairs(shape.blades)]
    return parts


def _landmark(k: int, o, d, light):
    """Primitives of landmark k (spec §5 order) in its body frame."""
    if k == 0:
        return [_ellipsoid(o, d, (0.0, 0.0, 0.0), (SPHERE_R,) * 3, light)]
    if k == 1:
        return [_box(o, d, (0.0, 0.0, 0.0), (CUBE_HALF,) * 3, light)]
    if k == 2:
        return [_ellipsoid(o, d, DUCK_CENTRE, DUCK_RADII, light)]
    return [_ellipsoid(o, d, c, (r,) * 3, light) for c, r in TEDDY_SPHERES]


_LANDMARK_ALBEDO = (None, CUBE_RGB, DUCK_RGB, TEDDY_RGB)


def _to_local(o, d, pos, quat):
    """A ray into a body frame, R^T (o - p) and R^T d, plus R's columns (world -> body)."""
    r = rot.quat_to_mat(quat)  # [3, 3]
    cols = tuple((r[0, j], r[1, j], r[2, j]) for j in range(3))
    rel = tuple(o[i] - pos[i] for i in range(3))
    return tuple(_dot(cols[j], rel) for j in range(3)), tuple(_dot(cols[j], d) for j in range(3)), cols


def _camera_rays_local(eye, fwd, right, up, pos, quat, cfg):
    """Every pixel's ray of V cameras in one body's frame, plus R's columns.

    The origin is the eye, one point per camera: it is turned into the body frame as [V, 1, 1]
    scalars, and the directions are combined from the turned camera basis (d = f + x r + y u),
    so no per-pixel rotation is done per object.
    """
    r = rot.quat_to_mat(quat)
    cols = tuple((r[0, j], r[1, j], r[2, j]) for j in range(3))
    col = lambda v: v[:, None, None]  # noqa: E731  [V] -> [V, 1, 1]
    rel = tuple(eye[:, i] - pos[i] for i in range(3))
    o = tuple(col(_dot(cols[j], rel)) for j in range(3))
    x, y = pixel_offsets(cfg, eye.dtype)
    t = np.tan(np.deg2rad(cfg.fov_deg) / 2)
    xt, yt = x * t, y * t
    basis = [tuple(_dot(cols[j], tuple(v[:, i] for i in range(3))) for j in range(3)) for v in (fwd, right, up)]
    d = tuple(col(basis[0][j]) + xt * col(basis[1][j]) + yt * col(basis[2][j]) for j in range(3))
    return o, d, cols


def _primitives(kind, k, o, d, shape, light):
    return _drone(o, d, shape, light) if kind == "drone" else _landmark(k, o, d, light)


_LIGHT = tuple(float(x) for x in LIGHT_DIR)


def _light_in(cols):
    """The light direction in a body frame (scalars): R^T l."""
    return tuple(_dot(cols[j], _LIGHT) for j in range(3))


def _nearest(parts, near):
    """The nearest visible surface of one object along each ray: (depth, n . l) per pixel.

    ``n . l`` is taken in the body frame (the light turned in: 3 scalars per object), so no
    normal is ever rotated per pixel.
    """
    z = ndl = None
    for t0, t1, nl in parts:
        t = jnp.where(t0 >= near, t0, jnp.where(t1 >= near, t1, _INF))
        if z is None:
            z, ndl = t, nl
        else:
            closer = t < z
            z, ndl = jnp.where(closer, t, z), jnp.where(closer, nl, ndl)
    return z, ndl


def _sphere_checker(hit):
    """The sphere landmark's black squares: floor(4 atan2(y, x) / pi) + floor(4 asin(z / r) / pi) even.

    The octant of the longitude and the band of the latitude come from comparisons (no
    transcendentals): the same squares as the formula, up to rounding on their borders.
    """
    x, y, z = hit
    ax, ay = jnp.abs(x), jnp.abs(y)
    # u = floor(4 atan2(y, x) / pi) in -4..3
    u_pos = jnp.where(x >= 0, jnp.where(ay < ax, 0, 1), jnp.where(ay > ax, 2, 3))
    u_neg = jnp.where(x >= 0, jnp.where(ay <= ax, -1, -2), jnp.where(ay >= ax, -3, -4))
    u = jnp.where(y >= 0, u_pos, u_neg)
    s = z / SPHERE_R
    c45 = float(np.sqrt(0.5))
    v = jnp.where(s >= c45, 1, jnp.where(s >= 0, 0, jnp.where(s >= -c45, -1, -2)))
    return (u + v) % 2 == 0


def _shadowed(points, pos, quat, lm_pos, lm_quat, shape):
    """True where the ray from a point towards the light hits any object.

    The light direction is the same for every pixel, so in each body frame it is 3 scalars and
    the slab tests divide by constants. The drones are tested in a ``lax.scan`` (one compiled
    body whatever N is; unrolled, XLA fuses the whole primary pass into every test).
    """
    def blocked_by(kind, k, p, q):
        o, d, _ = _to_local(points, _LIGHT, p, q)  # d: the light in the body frame, 3 scalars
        hit = jnp.zeros(points[0].shape, bool)
        for t0, t1, _ in _primitives(kind, k, o, d, shape, d):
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


# Per-pixel surface codes carried through the scan: seg + 1 (0 sky, 1 ground, 2.. objects), plus
# BLACK for the dark squares of the sphere landmark.
_BLACK = 1 << 16


def render_views(
    eye: Array, fwd: Array, right: Array, up: Array,
    pos: Array, quat: Array, lm_pos: Array | None = None, lm_quat: Array | None = None,
    cfg: CameraConfig = CameraConfig(), shape: DroneShape = DRONE_SHAPE,
) -> Frames:
    """Frames of V cameras with bases [V, 3] of the scene of drones (pos, quat) and landmarks.

    ``render`` puts one camera on every drone; evaluation videos use this with a chase or
    overview camera (any resolution through ``cfg``).

    Memory traffic is kept to three per-pixel arrays carried over the objects (depth, n . l and a
    surface code); the rays themselves are recomputed from the [V, 3] bases wherever they are
    needed, which XLA fuses into the kernels instead of reading six full-size arrays per object.
    """
    dtype = pos.dtype
    if lm_pos is None:
        lm_pos, lm_quat = jnp.zeros((0, 3), dtype), jnp.zeros((0, 4), dtype)
    n = pos.shape[0]
    near, far = cfg.near, cfg.far

    def rays():
        dirs4 = ray_directions(fwd, right, up, cfg)  # [V, H, W, 3]
        dirs = tuple(dirs4[..., i] for i in range(3))
        origin = tuple(jnp.broadcast_to(eye[:, None, None, i], dirs[0].shape) for i in range(3))
        return origin, dirs, dirs4

    origin, dirs, dirs4 = rays()
    z, xy = ground_hit(eye, dirs4)
    z = jnp.where(z <= far, z, _INF)
    code = jnp.where(jnp.isfinite(z), 1, 0).astype(jnp.int32)
    ndl = jnp.full_like(z, float(LIGHT_DIR[2]))  # ground normal (0, 0, 1)

    def merge(carry, obj_z, obj_ndl, obj_code):
        z, ndl, code = carry
        closer = (obj_z < z) & (obj_z <= far)
        return jnp.where(closer, obj_z, z), jnp.where(closer, obj_ndl, ndl), jnp.where(closer, obj_code, code)

    def drone(carry, x):
        i, p, q = x
        o, d, cols = _camera_rays_local(eye, fwd, right, up, p, q, cfg)
        dz, dndl = _nearest(_drone(o, d, shape, _light_in(cols)), near)
        return merge(carry, dz, dndl, i + 2), None

    with jax.named_scope("primary_drones"):  # scopes name the kernels in a profile
        carry, _ = jax.lax.scan(drone, (z, ndl, code), (jnp.arange(n, dtype=jnp.int32), pos, quat))
    with jax.named_scope("primary_landmarks"):
        for k in range(lm_pos.shape[0]):
            o, d, cols = _camera_rays_local(eye, fwd, right, up, lm_pos[k], lm_quat[k], cfg)
            lz, lndl = _nearest(_landmark(k, o, d, _light_in(cols)), near)
            lcode = jnp.int32(n + 2 + k)
            if k == 0:  # the checker texture, from the hit point in the sphere's frame
                hit = tuple(o[i] + lz * d[i] for i in range(3))
                lcode = jnp.where(_sphere_checker(hit), lcode + _BLACK, lcode)
            carry = merge(carry, lz, lndl, lcode)
    z, ndl, code = carry
    seg = (code & (_BLACK - 1)) - 1
    black = code >= _BLACK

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
        # Shadow rays start just off the surface: 1e-4 above the ground, 1e-4 back along the
        # view ray on objects (outside them, as the surface faces the camera).
        zh = jnp.where(hit_any, jnp.where(ground, z, z - 1e-4), 0.0)
        points = tuple(origin[i] + zh * dirs[i] for i in range(3))
        points = (points[0], points[1], points[2] + jnp.where(ground, 1e-4, 0.0))
        with jax.named_scope("shadows"):
            shadow = _shadowed(points, pos, quat, lm_pos, lm_quat, shape) & hit_any
    else:
        shadow = jnp.zeros(z.shape, bool)

    # Channels are built as scalars per pixel and packed into one uint32 that is bitcast to
    # [..., 4] bytes: a stack/concatenate over channels made XLA re-evaluate the whole scene per
    # channel inside one fusion (measured 30x slower on CPU).
    odd = (jnp.floor(xy[..., 0]) + jnp.floor(xy[..., 1])).astype(jnp.int32) % 2 == 1
    n_dot_l = jnp.maximum(ndl, 0.0)
    diffuse = jnp.where(is_drone, shape.diffuse, DIFFUSE)
    light = AMBIENT + diffuse * n_dot_l * jnp.where(shadow, SHADOW_DIFFUSE, 1.0)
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
