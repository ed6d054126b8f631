"""``backend="jax_contacts"``: the MAQC scene's contacts in closed form and MuJoCo's soft-contact
model solved body by body, with no MJX in the step.

The scene has few collision pairs, all between primitives, and every body is free:

* ground - drone: the drone's collision cylinder on the plane, three contact points (MJX's
  ``plane_cylinder``);
* drone - drone: the 0.06 m sphere proxies (``drone_collision="sphere"``; ``"none"`` drops them);
* drone - landmark: the drone sphere against the landmark spheres and the cube (closest point on
  the box);
* ground - landmark: sphere on the plane, and the cube's up to four corners within 1 mm of its
  deepest one (MJX's ``plane_convex`` manifold).

The response is MuJoCo's soft-contact model as MJX builds it for this scene
(``contact_solver.contact_constraint``): four pyramid rows per contact along n +- mu t, the
impedance of ``solimp`` and the reference acceleration of ``solref``, the regulariser from the
bodies' ``body_invweight0``; every constant is read from the MuJoCo model of ``scene.py``, so the
two backends share them. The constraint forces minimise MuJoCo's primal cost

    1/2 (a - a0)^T M (a - a0) + sum_i 1/2 D_i min(0, J_i a - aref_i)^2,

the convex function MJX's Newton solver minimises. Here the Newton directions come from the
body-block diagonal of its Hessian (one 6 x 6 block per body, no factorisation over all dofs),
each followed by an exact line search on the whole cost. Where no two bodies touch (drones and
landmarks on the ground, the common case) the Hessian is block diagonal, so these are MuJoCo's
Newton steps; where two bodies touch they still descend the same cost towards the same forces,
only more slowly. ``docs/physics.md`` ("Contacts in closed form") measures both against MJX.

Coordinates: every body's velocity is (v, w_b), the world velocity of its centre of mass and its
angular velocity in the body frame, so M is diagonal (m, m, m, I_x, I_y, I_z): for a drone
these are MJX's own dofs (its centre of mass is the body origin); a landmark's centre of mass is
offset from its origin in the duck and the teddy, where MJX's free joint uses the origin instead
(the same motion; the integrators differ at O(dt^2)).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jax import Array

from envs.maqc import dynamics, scene
from envs.maqc import rotation as rot
from envs.maqc.constants import CF2X, LANDMARK_INIT_POS, LANDMARK_NAMES
from envs.maqc.contact_solver import _small_cholesky_solve
from envs.maqc.options import EnvOptions

_SKIN = 1e-3  # m: MJX's plane_convex keeps the box corners within this of the deepest one
_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


@struct.dataclass
class Landmarks:
    """The landmarks' state in ``backend="jax_contacts"`` (leaves [L, ...])."""

    pos: Array  # [L, 3] centre of mass, world
    quat: Array  # [L, 4] (x, y, z, w), body to world
    vel: Array  # [L, 3] centre-of-mass velocity, world
    ang_vel_b: Array  # [L, 3] angular velocity, body frame


@dataclasses.dataclass(frozen=True)
class ContactLayout:
    """The scene's candidate contacts, in a fixed order, with their static data.

    Bodies are numbered as in MuJoCo's model: 0 the world, 1..A the drones, A+1.. the landmarks.
    """

    num_agents: int
    num_landmarks: int
    drone_spheres: bool
    b1: np.ndarray  # [C] first body of each contact (the normal points from it to b2)
    b2: np.ndarray  # [C]
    mu: np.ndarray  # [C] sliding friction (the larger of the two geoms', as MuJoCo combines them)
    invweight: np.ndarray  # [C] MuJoCo's diagonal approximation of a pyramid row (before impedance)
    solref: np.ndarray  # [C, 2]
    solimp: np.ndarray  # [C, 5]
    mass: np.ndarray  # [B, 6] diagonal of M in (v, w_b) coordinates, row 0 (the world) ones
    timestep: float
    impratio: float

    @property
    def num_bodies(self) -> int:
        return 1 + self.num_agents + self.num_landmarks


def layout(num_agents: int, c: CF2X, *, landmarks: bool, drone_collision: str = "sphere") -> ContactLayout:
    """The contact layout of the scene ``scene.build_model`` builds with these arguments."""
    if drone_collision not in ("sphere", "none"):
        raise ValueError(f"backend='jax_contacts' collides the drones as spheres or not at all "
                         f"(drone_collision 'sphere' or 'none'), got {drone_collision!r}")
    m, _ = scene.build_model(num_agents, c, landmarks=landmarks, drone_collision=drone_collision)
    a, n_l = num_agents, (len(LANDMARK_NAMES) if landmarks else 0)
    geom = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
    ground = geom("ground")
    pairs = []  # (geom1, geom2, contacts)
    pairs += [(ground, geom(f"drone{i}_ground"), 3) for i in range(a)]
    spheres = drone_collision == "sphere"
    if spheres:
        pairs += [(geom(f"drone{i}_proxy"), geom(f"drone{j}_proxy"), 1) for i in range(a) for j in range(i + 1, a)]
        pairs += [(geom(f"drone{i}_proxy"), geom(name), 1) for i in range(a) for name in LANDMARK_NAMES[:n_l]]
    pairs += [(ground, geom(name), 4 if scene.LANDMARK_TYPE[name] == "box" else 1) for name in LANDMARK_NAMES[:n_l]]
    g1 = np.array([p[0] for p in pairs for _ in range(p[2])])
    g2 = np.array([p[1] for p in pairs for _ in range(p[2])])
    b1, b2 = m.geom_bodyid[g1].astype(np.int64), m.geom_bodyid[g2].astype(np.int64)
    mu = np.maximum(m.geom_friction[g1, 0], m.geom_friction[g2, 0])
    # MJX's _efc_contact_pyramidal: (w1 + w2) (1 + mu^2) 2 mu^2 / impratio
    w = m.body_invweight0[b1, 0] + m.body_invweight0[b2, 0]
    invweight = w * (1 + mu * mu) * 2 * mu * mu / m.opt.impratio
    mix_ok = np.allclose(m.geom_solmix, m.geom_solmix[0])
    if not (mix_ok and np.allclose(m.geom_solref, m.geom_solref[0]) and np.allclose(m.geom_solimp, m.geom_solimp[0])):
        raise ValueError("backend='jax_contacts' expects one solref/solimp for every geom")
    body_mass = np.concatenate([[1.0], np.full(a, c.m), np.full(n_l, scene.LANDMARK_MASS)])
    inertia = np.concatenate([np.ones((1, 3)), np.tile(np.asarray(c.j_diag), (a, 1)), m.body_inertia[1 + a :]])
    mass = np.concatenate([np.repeat(body_mass[:, None], 3, 1), inertia], 1)
    return ContactLayout(
        num_agents=a, num_landmarks=n_l, drone_spheres=spheres, b1=b1, b2=b2, mu=mu, invweight=invweight,
        solref=m.geom_solref[g1].copy(), solimp=m.geom_solimp[g1].copy(), mass=mass,
        timestep=float(m.opt.timestep), impratio=float(m.opt.impratio))


def initial_landmarks(n_l: int, dtype) -> Landmarks:
    """Landmarks at their spawn poses, at rest (spec §5)."""
    pos = jnp.asarray(LANDMARK_INIT_POS[:n_l] + scene.LANDMARK_COM_OFFSET[:n_l], dtype)
    quat = jnp.tile(jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype), (n_l, 1))
    zeros = jnp.zeros((n_l, 3), dtype)
    return Landmarks(pos=pos, quat=quat, vel=zeros, ang_vel_b=zeros)


def landmark_origins(lm: Landmarks) -> Array:
    """Body origins [L, 3] (the spawn points moved with the body), as MJX's qpos holds them."""
    n_l = lm.pos.shape[0]
    off = jnp.asarray(scene.LANDMARK_COM_OFFSET[:n_l], lm.pos.dtype)
    return lm.pos - rot.mat_vec(rot.quat_to_mat(lm.quat), off)


# -- geometry --------------------------------------------------------------------------------------
def _normalize(v: Array) -> tuple[Array, Array]:
    n = jnp.sqrt(jnp.sum(v * v, -1, keepdims=True))
    return v / (n + 1e-6 * (n == 0.0)), n[..., 0]


def make_frame(n: Array) -> Array:
    """Contact frames [..., 3, 3] (rows: normal, tangent 1, tangent 2), MJX's ``math.make_frame``:
    the first tangent is world y made orthogonal to n (world z where |n_y| >= 0.5)."""
    n = _normalize(n)[0]
    y = jnp.asarray([0.0, 1.0, 0.0], n.dtype)
    z = jnp.asarray([0.0, 0.0, 1.0], n.dtype)
    b = jnp.where(((-0.5 < n[..., 1]) & (n[..., 1] < 0.5))[..., None], y, z)
    b = b - n * jnp.sum(n * b, -1, keepdims=True)
    b = _normalize(b)[0] * jnp.any(n != 0, -1, keepdims=True)
    return jnp.stack([n, b, jnp.cross(n, b)], -2)


def plane_cylinder(pos: Array, mat: Array, radius: float, half: float) -> tuple[Array, Array]:
    """The ground plane (z = 0) against cylinders at ``pos`` [K, 3] with axes ``mat[..., 2]``:
    (dist [K, 3], contact points [K, 3, 3]), three per cylinder, MJX's ``plane_cylinder``."""
    n = jnp.asarray([0.0, 0.0, 1.0], pos.dtype)
    axis = mat[..., 2]
    prjaxis = axis[..., 2:3]
    sign = -jnp.where(prjaxis < 0, -1.0, 1.0)
    axis, prjaxis = axis * sign, prjaxis * sign
    dist0 = pos[..., 2:3]
    vec = axis * prjaxis - n
    len_ = jnp.sqrt(jnp.sum(vec * vec, -1, keepdims=True))
    vec = jnp.where(len_ < 1e-12, mat[..., 0] * radius, vec / (len_ + mujoco.mjMINVAL * (len_ == 0)) * radius)
    prjvec = vec[..., 2:3]
    axis, prjaxis = axis * half, prjaxis * half
    prjvec1 = -prjvec * 0.5
    vec1 = _normalize(jnp.cross(vec, axis))[0] * radius * (np.sqrt(3.0) * 0.5)
    d1 = dist0 + prjaxis + prjvec
    d2 = dist0 + prjaxis + prjvec1
    base = pos + axis
    p1 = base + vec - n * d1 * 0.5
    p2 = base + vec1 - 0.5 * vec - n * d2 * 0.5
    p3 = base - vec1 - 0.5 * vec - n * d2 * 0.5
    side = jnp.abs(prjaxis) < 1e-3  # lying on its side: the second point on the other cap
    d3 = dist0 - prjaxis + prjvec
    p2 = jnp.where(side, pos + vec - axis - n * d3 * 0.5, p2)
    d2b = jnp.where(side, d3, d2)
    return jnp.concatenate([d1, d2b, d2], -1), jnp.stack([p1, p2, p3], -2)


def sphere_sphere(p1: Array, r1, p2: Array, r2) -> tuple[Array, Array, Array]:
    """(dist, point, normal from sphere 1 to 2), MJX's ``_sphere_sphere``."""
    n, d = _normalize(p2 - p1)
    n = jnp.where((d == 0.0)[..., None], jnp.asarray([1.0, 0.0, 0.0], p1.dtype), n)
    dist = d - (r1 + r2)
    return dist, p1 + n * (r1 + dist * 0.5)[..., None], n


def sphere_box(centre: Array, radius, box_pos: Array, box_mat: Array, half: Array) -> tuple[Array, Array, Array]:
    """A sphere against a box: (dist, point, normal from the sphere to the box), by the closest
    point of the box (what MJX's ``sphere_convex`` finds for a box); inside, the face of least
    penetration."""
    local = rot.mat_t_vec(box_mat, centre - box_pos)
    q = jnp.clip(local, -half, half)
    outside = jnp.any(jnp.abs(local) > half, -1)
    to_box, d_out = _normalize(q - local)
    depth = half - jnp.abs(local)  # inside: distance to each face
    k = jnp.argmin(depth, -1)
    face = jax.nn.one_hot(k, 3, dtype=centre.dtype) * jnp.where(local >= 0, 1.0, -1.0)
    n_local = jnp.where(outside[..., None], to_box, -face)
    d_in = -jnp.take_along_axis(depth, k[..., None], -1)[..., 0]
    dist = jnp.where(outside, d_out, d_in) - radius
    surface = jnp.where(outside[..., None], q, local + face * jnp.take_along_axis(depth, k[..., None], -1))
    point = 0.5 * (surface + local + n_local * radius)
    return dist, box_pos + rot.mat_vec(box_mat, point), rot.mat_vec(box_mat, n_local)


def plane_box(pos: Array, mat: Array, half: Array) -> tuple[Array, Array]:
    """The ground plane against a box: (dist [4], points [4, 3]), MJX's ``plane_convex`` on the
    box's 8 corners (four spread over those within 1 mm of the deepest; repeats get dist 1)."""
    vert = jnp.asarray(_BOX_SIGNS, pos.dtype) * half  # [8, 3] box frame
    plane_pos = rot.mat_t_vec(mat, -pos)
    n = mat[2]  # world z in the box frame (mat^T e_z)
    support = (plane_pos - vert) @ n
    mask = jnp.where(support > jnp.maximum(0, support.max() - _SKIN), 0.0, -1e6)
    a_idx = jnp.argmax(mask)
    a = vert[a_idx]
    b_idx = (jnp.sum((a - vert) ** 2, 1) + mask).argmax()
    b = vert[b_idx]
    ab = jnp.cross(n, a - b)
    ap = a - vert
    c_idx = (jnp.abs(ap @ ab) + mask).argmax()
    c = vert[c_idx]
    ac, bc = jnp.cross(n, a - c), jnp.cross(n, b - c)
    d_idx = (jnp.abs((b - vert) @ bc) + mask + jnp.abs(ap @ ac) + mask).argmax() % 8
    idx = jnp.stack([a_idx, b_idx, c_idx, d_idx])
    unique = jnp.sum(jnp.tril(idx == idx[:, None]), 1) == 1
    dist = jnp.where(unique, -support[idx], 1.0)
    points = pos + vert[idx] @ mat.T
    return dist, points - 0.5 * dist[:, None] * jnp.asarray([0.0, 0.0, 1.0], pos.dtype)




def collide(lay: ContactLayout, c: CF2X, x: Array, mat: Array) -> tuple[Array, Array, Array]:
    """Every candidate contact of the layout: (dist [C], point [C, 3], frame [C, 3, 3]).

    x [B, 3] and mat [B, 3, 3] are the bodies' centres of mass and orientations (row 0 the
    world); every collision geom sits at its body's centre of mass.
    """
    a, n_l = lay.num_agents, lay.num_landmarks
    size = scene.LANDMARK_SIZE
    dists, points, normals = [], [], []
    up = jnp.asarray([0.0, 0.0, 1.0], x.dtype)
    d, p = plane_cylinder(x[1 : 1 + a], mat[1 : 1 + a], c.collision_r, c.collision_h / 2)
    dists.append(d.reshape(-1))
    points.append(p.reshape(-1, 3))
    normals.append(jnp.broadcast_to(up, (3 * a, 3)))
    lm = list(LANDMARK_NAMES[:n_l])
    is_box = np.array([scene.LANDMARK_TYPE[name] == "box" for name in lm], bool)
    balls, boxes = np.flatnonzero(~is_box), np.flatnonzero(is_box)  # landmark indices (static)
    ball_r = np.array([size[lm[li]][0] for li in balls], np.float64)
    if lay.drone_spheres:
        i, j = np.triu_indices(a, 1)
        d, p, n = sphere_sphere(x[1 + i], c.collision_r, x[1 + j], c.collision_r)
        dists.append(d), points.append(p), normals.append(n)
        # drone k against landmark l, for all pairs at once, then in the layout's order (k, then l)
        parts = []
        if balls.size:
            k, li = (v.reshape(-1) for v in np.meshgrid(np.arange(a), balls, indexing="ij"))
            r = np.broadcast_to(ball_r, (a, balls.size)).reshape(-1)
            parts.append((k, li, sphere_sphere(x[1 + k], c.collision_r, x[1 + a + li], jnp.asarray(r, x.dtype))))
        for li in boxes:
            k = np.arange(a)
            parts.append((k, np.full(a, li), sphere_box(x[1 + k], c.collision_r, x[1 + a + li], mat[1 + a + li],
                                                        jnp.asarray(size[lm[li]], x.dtype))))
        if parts:
            keys = np.concatenate([k * n_l + li for k, li, _ in parts])
            order = np.argsort(keys, kind="stable")
            for q, out in enumerate((dists, points, normals)):
                out.append(jnp.concatenate([r[q] for _, _, r in parts])[order])
    # each landmark on the ground, in landmark order: a sphere's one point, the cube's four
    parts = []
    if balls.size:
        d = x[1 + a + balls, 2] - jnp.asarray(ball_r, x.dtype)
        p = x[1 + a + balls] - up * (jnp.asarray(ball_r, x.dtype) + 0.5 * d)[:, None]
        parts.append((balls, (d, p, jnp.broadcast_to(up, (balls.size, 3)))))
    for li in boxes:
        d, p = plane_box(x[1 + a + li], mat[1 + a + li], jnp.asarray(size[lm[li]], x.dtype))
        parts.append((np.full(4, li), (d, p, jnp.broadcast_to(up, (4, 3)))))
    if parts:
        order = np.argsort(np.concatenate([li for li, _ in parts]), kind="stable")
        for q, out in enumerate((dists, points, normals)):
            out.append(jnp.concatenate([r[q] for _, r in parts])[order])
    return jnp.concatenate(dists), jnp.concatenate(points), make_frame(jnp.concatenate(normals))


# -- the constraint rows ------------------------------------------------------------------------------
@struct.dataclass
class Rows:
    """The pyramid rows of every candidate contact (4 per contact; inactive rows have D = 0)."""

    j1: Array  # [C, 4, 6] row over body 1's dofs (v, w_b)
    j2: Array  # [C, 4, 6]
    aref: Array  # [C, 4]
    d: Array  # [C, 4] 1 / R, zero where the contact is not active
    active: Array  # [C] dist < 0


def _kbi(lay: ContactLayout, pos: Array):
    """MJX's ``constraint._kbi``: stiffness, damping and impedance for signed distance ``pos``."""
    timeconst = np.maximum(lay.solref[:, 0], 2 * lay.timestep)
    dampratio = lay.solref[:, 1]
    dmin, dmax, width, mid, power = (lay.solimp[:, i] for i in range(5))
    lo, hi = mujoco.mjMINIMP, mujoco.mjMAXIMP
    dmin, dmax, mid = np.clip(dmin, lo, hi), np.clip(dmax, lo, hi), np.clip(mid, lo, hi)
    width, power = np.maximum(mujoco.mjMINVAL, width), np.maximum(1, power)
    k = 1 / (dmax * dmax * timeconst * timeconst * dampratio * dampratio)
    b = 2 / (dmax * timeconst)
    x = jnp.abs(pos) / width
    y = jnp.where(x < mid, (1.0 / mid ** (power - 1)) * x**power, 1 - (1.0 / (1 - mid) ** (power - 1)) * (1 - x) ** power)
    imp = jnp.clip(dmin + y * (dmax - dmin), dmin, dmax)
    return k, b, jnp.where(x > 1.0, dmax, imp)


def rows(lay: ContactLayout, x: Array, mat: Array, qvel: Array, dist: Array, point: Array, frame: Array) -> Rows:
    """The rows MJX's ``make_constraint`` builds for these contacts (``contact_solver.contact_constraint``
    gives the same formulas over MJX's dofs)."""
    b1, b2 = lay.b1, lay.b2
    active = dist < 0
    mu = jnp.asarray(lay.mu, x.dtype)
    fri = jnp.stack([mu, -mu, mu, -mu], 1)  # [C, 4]
    tang = jnp.stack([frame[:, 1], frame[:, 1], frame[:, 2], frame[:, 2]], 1)  # [C, 4, 3]
    edge = frame[:, None, 0] + fri[..., None] * tang  # [C, 4, 3] world directions of the rows

    def body_rows(b):  # the rows over body b's (v, w_b): (e, R^T (r x e)); zero for the world
        r = point - x[b]
        ang = jnp.einsum("cji,ckj->cki", mat[b], jnp.cross(r[:, None, :], edge))
        return jnp.concatenate([edge, ang], -1) * (b > 0)[:, None, None]

    j1, j2 = -body_rows(b1), body_rows(b2)
    jv = _mv(j1, qvel[b1]) + _mv(j2, qvel[b2])
    pos = dist * active
    k, b, imp = _kbi(lay, dist)
    r = jnp.maximum(jnp.asarray(lay.invweight, x.dtype) * (1 - imp) / imp, mujoco.mjMINVAL)
    aref = -b[:, None] * jv - (k * imp * pos)[:, None]
    d = jnp.where(active, 1 / r, 0.0)[:, None] * jnp.ones((1, 4), x.dtype)
    return Rows(j1=j1 * active[:, None, None], j2=j2 * active[:, None, None], aref=aref, d=d, active=active)


# -- the solve ---------------------------------------------------------------------------------------------
def _onehot(idx: np.ndarray, n: int) -> np.ndarray:
    return (idx[:, None] == np.arange(n)).astype(np.float64)


# Small products written element-wise: XLA fuses these into a few loops, where its batched dot
# of 6 x 6 and 4 x 6 operands (einsum) ran several times slower on the CPU.
def _mm(a: Array, b: Array) -> Array:
    """a @ b over the last two axes."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], -2)


def _mv(a: Array, v: Array) -> Array:
    """a @ v over the last axis."""
    return jnp.sum(a * v[..., None, :], -1)


def _outer_sum(weight: Array, j: Array) -> Array:
    """sum_r weight_r j_r j_r^T [C, 6, 6] for rows j [C, 4, 6], weight [C, 4]."""
    return jnp.sum((j * weight[..., None])[..., :, None] * j[..., None, :], -3)


def _scatter(onehot: np.ndarray, x: Array) -> Array:
    """Sum the per-contact x [C, ...] into their bodies [B, ...]."""
    o = jnp.asarray(onehot, x.dtype)
    return (o.T @ x.reshape(x.shape[0], -1)).reshape((o.shape[1],) + x.shape[1:])


def _jac_times(rw: Rows, lay: ContactLayout, acc: Array) -> Array:
    """J a [C, 4]."""
    return _mv(rw.j1, acc[lay.b1]) + _mv(rw.j2, acc[lay.b2])


def _jac_t(rw: Rows, lay: ContactLayout, f: Array) -> Array:
    """J^T f [B, 6] for row values f [C, 4]."""
    n_b = lay.num_bodies
    return (_scatter(_onehot(lay.b1, n_b), jnp.sum(rw.j1 * f[..., None], 1))
            + _scatter(_onehot(lay.b2, n_b), jnp.sum(rw.j2 * f[..., None], 1)))


def _block_hessian(rw: Rows, lay: ContactLayout, mass: Array, weight: Array) -> Array:
    """Diagonal 6 x 6 blocks [B, 6, 6] of M + J^T diag(weight) J (the world's block M = 1)."""
    n_b = lay.num_bodies
    diag = mass[..., :, None] * jnp.eye(6, dtype=mass.dtype)
    return (diag + _scatter(_onehot(lay.b1, n_b), _outer_sum(weight, rw.j1))
            + _scatter(_onehot(lay.b2, n_b), _outer_sum(weight, rw.j2)))


def _direction(rw: Rows, lay: ContactLayout, mass: Array, weight: Array, grad: Array) -> Array:
    """The Newton direction [B, 6] of every body with its contact partners eliminated.

    Each body's own block H_b = M_b + J_b^T W J_b; for each contact between two bodies i and j
    (C = J_i^T W J_j), body i takes the Schur complement H_i - C H_j^-1 C^T and the gradient
    g_i - C H_j^-1 g_j, and body j the same with i. For a pair that touches nothing else but the
    ground this is the exact Newton step of both; with more partners the partners are
    eliminated one by one (exact while they do not touch each other); the line search keeps
    every step a descent.
    """
    n_b = lay.num_bodies
    hess = _block_hessian(rw, lay, mass, weight)
    eye = jnp.broadcast_to(jnp.eye(6, dtype=mass.dtype), (n_b, 6, 6))
    sol = _small_cholesky_solve(hess, jnp.concatenate([eye, grad[..., None]], -1))
    h_inv, h_inv_g = sol[..., :6], sol[..., 6]
    pair = np.flatnonzero(lay.b1 > 0)  # contacts between two bodies (static)
    schur, g_hat = hess, grad
    if pair.size:
        i, j = lay.b1[pair], lay.b2[pair]
        j1, j2 = rw.j1[pair], rw.j2[pair]
        cpl = jnp.sum((j1 * weight[pair][..., None])[..., :, None] * j2[..., None, :], -3)  # [P, 6, 6]: C_ij
        cpl_t = jnp.swapaxes(cpl, -1, -2)
        ci = _mm(cpl, h_inv[j])  # C H_j^-1
        cj = _mm(cpl_t, h_inv[i])  # C^T H_i^-1
        oi, oj = _onehot(i, n_b), _onehot(j, n_b)
        schur = schur - _scatter(oi, _mm(ci, cpl_t)) - _scatter(oj, _mm(cj, cpl))
        g_hat = g_hat - _scatter(oi, _mv(ci, grad[j])) - _scatter(oj, _mv(cj, grad[i]))
    p = -_small_cholesky_solve(schur, g_hat[..., None])[..., 0]
    plain = -h_inv_g  # where several partners touch each other the Schur complement may be indefinite
    return jnp.where(jnp.all(jnp.isfinite(p), -1, keepdims=True), p, plain)


def solve(lay: ContactLayout, rw: Rows, acc0: Array, iterations: int, ls_iterations: int) -> tuple[Array, Array]:
    """Minimise MuJoCo's primal cost from the accelerations ``acc0`` [B, 6] (unconstrained).

    ``iterations`` Newton steps (``_direction``), each with ``ls_iterations`` safeguarded 1-D
    Newton steps of an exact line search. The cost is a sum over groups that share no row: every
    body that touches no other body is its own group (with its ground rows), the bodies touching
    each other form one group; each group takes its own step length. Returns the accelerations
    [B, 6] and the generalised constraint forces J^T f [B, 6] (row 0, the world, stays zero).
    """
    n_b = lay.num_bodies
    mass = jnp.asarray(lay.mass, acc0.dtype)
    world = jnp.asarray(np.arange(n_b) > 0, acc0.dtype)[:, None]
    acc0 = acc0 * world
    # groups: body b alone (id b) unless it shares an active contact with another body (id 0)
    pair = lay.b1 > 0
    coupled = jnp.zeros((n_b,), bool).at[lay.b1].max(rw.active & pair).at[lay.b2].max(rw.active & pair)
    group = jnp.where(coupled, 0, jnp.arange(n_b))
    g_body = jax.nn.one_hot(group, n_b, dtype=acc0.dtype)  # [B, groups]
    g_row = jnp.where(jnp.asarray(pair)[:, None], jax.nn.one_hot(0, n_b, dtype=acc0.dtype),
                      g_body[lay.b2])  # [C, groups]: a contact's rows belong to its bodies' group

    def forces(jar):  # f = -D min(0, J a - aref) >= 0
        return -rw.d * jnp.minimum(jar, 0.0)

    def step(acc, _):
        jar = _jac_times(rw, lay, acc) - rw.aref
        grad = mass * (acc - acc0) - _jac_t(rw, lay, forces(jar))
        with jax.named_scope("direction"):
            p = _direction(rw, lay, mass, rw.d * (jar < 0), grad) * world
        jp = _jac_times(rw, lay, p)
        p_m_p = g_body.T @ jnp.sum(mass * p * p, -1)  # [groups]
        p_m_g = g_body.T @ jnp.sum(mass * p * (acc - acc0), -1)

        def slope(alpha):  # phi'(alpha), phi''(alpha) of each group's cost along p; alpha [groups]
            x = jar + (g_row @ alpha)[:, None] * jp
            on = rw.d * (x < 0)
            d1 = alpha * p_m_p + p_m_g + g_row.T @ jnp.sum(on * x * jp, -1)
            return d1, jnp.maximum(p_m_p + g_row.T @ jnp.sum(on * jp * jp, -1), 1e-30)

        def cost(alpha):  # phi(alpha) - phi(0) per group
            x = jar + (g_row @ alpha)[:, None] * jp
            rows = jnp.sum(rw.d * (jnp.minimum(x, 0.0) ** 2 - jnp.minimum(jar, 0.0) ** 2), -1)
            return 0.5 * alpha * alpha * p_m_p + alpha * p_m_g + 0.5 * (g_row.T @ rows)

        def ls(carry, _):  # safeguarded 1-D Newton on phi' = 0 in the bracket [lo, hi]
            lo, hi, alpha = carry
            g, h = slope(alpha)
            lo = jnp.where(g < 0, alpha, lo)
            hi = jnp.where(g >= 0, alpha, hi)
            nxt = alpha - g / h
            inside = (nxt > lo) & (nxt < hi)
            return (lo, hi, jnp.where(inside, nxt, jnp.where(jnp.isfinite(hi), 0.5 * (lo + hi), 2 * alpha))), None

        ones = jnp.ones((n_b,), acc0.dtype)
        with jax.named_scope("linesearch"):
            (lo, _, alpha), _ = jax.lax.scan(ls, (0 * ones, jnp.inf * ones, ones), None, length=ls_iterations)
        # per group the best of: the last iterate, the bracket's lower end, no step
        cand = jnp.stack([0 * ones, lo, alpha])  # [3, groups]
        costs = jax.vmap(cost)(cand)
        alpha = jnp.take_along_axis(cand, jnp.argmin(costs, 0)[None], 0)[0]
        return acc + (g_body @ alpha)[:, None] * p, None

    acc, _ = jax.lax.scan(step, acc0, None, length=iterations)
    jar = _jac_times(rw, lay, acc) - rw.aref
    return acc, _jac_t(rw, lay, forces(jar)) * world


def any_active(dist: Array, axes: tuple[str, ...] = ()) -> Array:
    """bool[]: some contact row is active (``rows``' ``dist < 0``) here or, over the ``vmap`` axes
    ``axes``, in any env of the batch."""
    return any_of(dist < 0, axes)


def any_of(flag: Array, axes: tuple[str, ...] = ()) -> Array:
    """bool[]: ``flag`` holds somewhere here or, over the ``vmap`` axes ``axes``, in any env."""
    hit = jnp.any(flag).astype(jnp.int32)
    return (jax.lax.pmax(hit, axes) if axes else hit) > 0


def contact_flags(lay: ContactLayout, dist: Array) -> Array:
    """bool[A]: drone has at least one contact at distance <= 0 (``dynamics.contact_flags``'s rule)."""
    active = dist <= 0
    hit = jnp.zeros((lay.num_bodies,), bool)
    hit = hit.at[lay.b1].max(active).at[lay.b2].max(active)
    return hit[1 : 1 + lay.num_agents]


# -- one physics step ------------------------------------------------------------------------------------
def physics_step(lay: ContactLayout, c: CF2X, drones, lms: Landmarks, rpm: Array, mode: str,
                 iterations: int, ls_iterations: int, axes: tuple[str, ...] = ()):
    """One 1/240 s physics step with contacts: (drones, landmarks, contact [A]).

    The drones advance by the spec's integrator (``dynamics.pyb_step``) with the contact forces
    added, as ``dynamics.pyb_step_mjx`` adds MJX's; the landmarks by MuJoCo's semi-implicit
    Euler (velocity first, then the pose with the new velocity; the orientation by the drones'
    exponential map, ``dynamics._exp_map_rotate``).

    With no contact row active the solve's answer is the unconstrained accelerations and zero
    forces, bit for bit (its gradient is zero from the first iterate), so the rows and the solve
    are a branch taken only when a row is active. ``axes`` names the enclosing ``vmap`` axes
    (``step_batch``'s envs, the trainer's seeds): the test is taken over all of them, so that
    the branch stays a branch under ``vmap`` instead of a select that runs both sides.
    """
    ft = drones.pos.dtype
    a, n_l = lay.num_agents, lay.num_landmarks
    eye = jnp.eye(3, dtype=ft)[None]
    r_d = rot.quat_to_mat(drones.quat)
    r_l = rot.quat_to_mat(lms.quat)
    x = jnp.concatenate([jnp.zeros((1, 3), ft), drones.pos, lms.pos])
    mat = jnp.concatenate([eye, r_d, r_l])
    w_b = rot.mat_t_vec(r_d, drones.ang_vel)
    qvel = jnp.concatenate([jnp.zeros((1, 6), ft), jnp.concatenate([drones.vel, w_b], -1),
                            jnp.concatenate([lms.vel, lms.ang_vel_b], -1)])
    acc_d, w_dot_b = dynamics.free_accelerations(drones, rpm, c, mode)
    gravity = jnp.asarray([0.0, 0.0, -c.g, 0.0, 0.0, 0.0], ft)
    acc0 = jnp.concatenate([jnp.zeros((1, 6), ft), jnp.concatenate([acc_d, w_dot_b], -1),
                            jnp.broadcast_to(gravity, (n_l, 6))])
    with jax.named_scope("collide"):
        dist, point, frame = collide(lay, c, x, mat)

    def constrained():
        with jax.named_scope("rows"):
            rw = rows(lay, x, mat, qvel, dist, point, frame)
        with jax.named_scope("solve"):
            return solve(lay, rw, acc0, iterations, ls_iterations)

    def free():  # what ``solve`` returns when no row is active (acc0's world row is already zero)
        return acc0, jnp.zeros_like(acc0)

    acc, qfrc = jax.lax.cond(any_active(dist, axes), constrained, free)
    drones = dynamics.pyb_step(drones, rpm, c, mode, contact_force=qfrc[1 : 1 + a, :3],
                               contact_torque_b=qfrc[1 : 1 + a, 3:])
    acc_l = acc[1 + a :]
    vel = lms.vel + c.dt * acc_l[:, :3]
    ang_vel_b = lms.ang_vel_b + c.dt * acc_l[:, 3:]
    lms = Landmarks(pos=lms.pos + c.dt * vel, quat=dynamics._exp_map_rotate(lms.quat, rot.mat_vec(r_l, ang_vel_b), c.dt),
                    vel=vel, ang_vel_b=ang_vel_b)
    return drones, lms, contact_flags(lay, dist)


MIN_TOUCHING_BATCH = 64
"""The smallest sub-batch ``drone_steps`` gathers the touching envs into (``batch_axis``), and the
env's batched step its awake envs with sleeping landmarks (``compact_contacts``): below it,
a batch is small enough for the GPU to wait on kernel launches (the paper preset's E = 20), where
a gather and a scatter would add kernels and save no time (not measured apart)."""

TOUCHING_AXIS = "touching_envs"
"""The ``vmap`` axis of the touching envs' sub-batch (``drone_steps``' ``batch_axis``)."""


def touching_batches(size: int, ratio: int = EnvOptions.sub_batch_ratio,
                     smallest: int | None = None) -> tuple[int, ...]:
    """The sub-batch sizes of a batch of ``size`` envs, ascending: ``size // r``, ``size // r**2``,
    ... (r = ``ratio``) down to ``smallest`` (default ``MIN_TOUCHING_BATCH``), then ``size`` itself
    (the whole batch, no gather)."""
    smallest = MIN_TOUCHING_BATCH if smallest is None else smallest
    r = ratio
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 2:
        raise ValueError(f"sub_batch_ratio must be an integer >= 2, got {r!r}")
    sizes, k = [size], size // r
    while k >= max(smallest, 1):
        sizes.insert(0, k)
        k //= r
    return tuple(sizes)


def in_sub_batches(flag: Array, count: Array, sizes: tuple[int, ...], base, part, whole, args):
    """``base()`` with the entries of the envs where ``flag`` [E] holds replaced by ``part`` of
    theirs, gathered into the smallest sub-batch of ``sizes`` (``touching_batches``) that holds
    ``count`` of them (padded with copies, whose results are dropped); ``base()`` alone when
    ``count`` is 0, ``whole()`` when it exceeds every sub-batch. ``count``: the flagged envs, taken
    over any enclosing ``vmap`` axes by the caller, so that the choice stays a ``switch``.
    ``base``, ``whole``: thunks returning pytrees of [E, ...]; ``part``: [k, ...] leaves of
    ``args`` to the same pytree of [k, ...]."""
    size = flag.shape[0]

    def some(k):
        def branch():
            idx = jnp.nonzero(flag, size=k, fill_value=size)[0]
            got = part(*jax.tree.map(lambda x: x[jnp.minimum(idx, size - 1)], args))
            return jax.tree.map(lambda all_, p: all_.at[idx].set(p, mode="drop"), base(), got)
        return branch

    branches = [base] + [some(k) for k in sizes[:-1]] + [whole]
    return jax.lax.switch(jnp.searchsorted(jnp.asarray((0,) + sizes), count), branches)


def drone_steps(lay: ContactLayout, c: CF2X, drones, rpm: Array, mode: str, iterations: int,
                ls_iterations: int, steps: int, axes: tuple[str, ...] = (), batch_axis: str | None = None,
                smallest_batch: int | None = None, batch_ratio: int = EnvOptions.sub_batch_ratio):
    """``steps`` physics steps of a scene without landmarks (``lay.num_landmarks == 0``: the
    state-only scene, or the drones of an env whose landmarks sleep): (drones, contact [A]).

    Equal to ``steps`` calls of ``physics_step`` (the contact flags or-ed over them), in fewer
    kernels and one test instead of ``steps``. A swarm in the air has no active row on most env
    steps, and there each ``physics_step`` takes its contact-free branch: free flight, after
    computing the rows' distances and testing them. So the env step first flies all ``steps``
    free, then computes the distances of every step's starting state at once and tests them
    once: if none was touching (distance <= 0: no row active, no contact flag), every
    ``physics_step`` would have flown free from the same states, and the free flight is the
    answer; otherwise the steps are redone one by one with the solve. ``axes``: the enclosing
    ``vmap`` axes, over which the test is taken (``physics_step``).

    ``batch_axis`` (one of ``axes``: the envs' ``vmap``, ``step_batch``'s): under that ``vmap`` the
    steps are redone only for the envs that touch something, gathered into the smallest sub-batch
    of ``touching_batches`` (sizes ``batch_ratio`` apart) that holds them (taken over the other
    axes too, so that it stays a branch), and scattered back; the others keep their free flight.
    Without it, once one env of the batch touches, every env redoes its steps with the solve, and
    a large batch, where some env touches on most steps, pays the solve for all. The result is the
    same: an env without an active row gets the free flight from the solve as well
    (``physics_step``).
    """
    assert lay.num_landmarks == 0, "drone_steps is for a scene without landmarks"
    assert batch_axis is None or batch_axis in axes, f"batch_axis {batch_axis!r} is not one of axes {axes}"
    ft = drones.pos.dtype
    a = lay.num_agents
    none = initial_landmarks(0, ft)
    eye = jnp.eye(3, dtype=ft)[None]
    no_hit = jnp.zeros((a,), bool)

    def solved(d0, r, sub_axes):  # the steps redone one by one with the solve
        def sub(carry, _):
            d, hit = carry
            d, _, h = physics_step(lay, c, d, none, r, mode, iterations, ls_iterations, sub_axes)
            return (d, hit | h), None

        return jax.lax.scan(sub, (d0, no_hit), None, length=steps)[0]

    zero = jnp.zeros_like(drones.pos)  # the solve's forces when no row is active

    def free(d, _):
        return dynamics.pyb_step(d, rpm, c, mode, contact_force=zero, contact_torque_b=zero), d

    with jax.named_scope("free_flight"):  # scopes name the kernels in a profile
        end, starts = jax.lax.scan(free, drones, None, length=steps, unroll=True)

    def dist_of(d):  # the rows' distances that ``physics_step`` computes from state d
        x = jnp.concatenate([jnp.zeros((1, 3), ft), d.pos])
        return collide(lay, c, x, jnp.concatenate([eye, rot.quat_to_mat(d.quat)]))[0]

    with jax.named_scope("contact_test"):
        touch = jnp.any(jax.vmap(dist_of)(starts) <= 0)  # some row active (< 0) or flagged as contact
    if batch_axis is None:
        return jax.lax.cond(any_of(touch, axes), lambda: solved(drones, rpm, axes), lambda: (end, no_hit))
    outer = tuple(x for x in axes if x != batch_axis)

    @jax.custom_batching.custom_vmap
    def redo(d0, r, flown, hit):  # one env, unbatched; under the envs' vmap the rule below runs instead
        return jax.lax.cond(hit, lambda: solved(d0, r, ()), lambda: (flown, no_hit))

    @redo.def_vmap
    def redo_touching(size, in_batched, d0, r, flown, hit):
        d0, r, flown, hit = jax.tree.map(
            lambda x, b: x if b else jnp.broadcast_to(x, (size,) + jnp.shape(x)), (d0, r, flown, hit), tuple(in_batched))
        count = jnp.sum(hit.astype(jnp.int32))
        if outer:
            count = jax.lax.pmax(count, outer)
        solve_all = jax.vmap(lambda d, r_: solved(d, r_, (TOUCHING_AXIS,) + outer), axis_name=TOUCHING_AXIS)
        with jax.named_scope("touching_envs"):
            out = in_sub_batches(hit, count, touching_batches(size, batch_ratio, smallest_batch),
                                 lambda: (flown, jnp.zeros((size, a), bool)), solve_all,
                                 lambda: solve_all(d0, r), (d0, r))
        return out, jax.tree.map(lambda _: True, out)

    return redo(drones, rpm, end, touch)
