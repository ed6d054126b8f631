"""Drone dynamics: rotor forces, the PyBullet-equivalent step, the explicit DYN model.

Spec ``shared/spec/maqc.md`` §4. Two integrators of the same physics:

* ``pyb_step`` is §4.1 (and §4.3's add-ons) in plain JAX: stale force frame, Bullet damping,
  semi-implicit Euler, exponential-map rotation. It is the test oracle and the ``backend="jax"``
  fallback (free flight, no contacts).
* ``pyb_step_mjx`` feeds the same forces to MuJoCo MJX through ``xfrc_applied``; MJX detects
  contacts with the ground, other drones and landmarks and solves for the constraint forces,
  which the drones' own integrator then adds (see ``docs/physics.md``).

All per-drone arrays have a leading agent axis ``[A, ...]``.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jax import Array
from mujoco import mjx

from envs.maqc import contact_solver
from envs.maqc import rotation as rot
from envs.maqc.constants import CF2X


@struct.dataclass
class DroneState:
    """Kinematic state of every drone, world frame (PyBullet conventions)."""

    pos: Array  # [A, 3] m
    quat: Array  # [A, 4] (x, y, z, w), body to world
    vel: Array  # [A, 3] m/s
    ang_vel: Array  # [A, 3] rad/s, world frame; (-1, -1, -1) in DYN mode (spec §4.2)
    rpy_rates: Array  # [A, 3] DYN's internal body-rate vector rho (zero in PYB modes)
    quat_prev: Array  # [A, 4] orientation at the start of the previous physics step (R_prev)
    last_rpm: Array  # [A, 4] RPMs of the previous physics step (drag, KIN state)

    @property
    def rpy(self) -> Array:
        """PyBullet Euler angles [A, 3]."""
        return rot.euler_from_quat(self.quat)


def initial_drones(pos: Array, quat: Array, vel: Array, ang_vel: Array) -> DroneState:
    """A drone state right after a reset / load (R_prev = R(q0), no previous RPMs)."""
    zeros3 = jnp.zeros_like(pos)
    return DroneState(
        pos=pos,
        quat=quat,
        vel=vel,
        ang_vel=ang_vel,
        rpy_rates=zeros3,
        quat_prev=quat,
        last_rpm=jnp.zeros(pos.shape[:-1] + (4,), pos.dtype),
    )


def _arms(c: CF2X, dtype) -> Array:
    return jnp.asarray(c.prop_offsets, dtype)  # [4, 3] body frame


def motor_forces(rpm: Array, c: CF2X) -> tuple[Array, Array]:
    """Per-motor thrust f_i [A, 4] (N) and the yaw reaction torque tau_z [A] (N m)."""
    sq = rpm * rpm
    f = c.kf * sq
    tau_z = c.km * jnp.sum(sq * jnp.asarray(c.yaw_sign, rpm.dtype), axis=-1)
    return f, tau_z


def _point_forces_wrench(r: Array, direction: Array, f: Array, c: CF2X) -> tuple[Array, Array]:
    """Total force and torque of forces f [A, 4] along direction [A, 3] at the propeller points.

    Moment arms use the current orientation r [A, 3, 3] (spec §4.1 step 2).
    """
    arms_w = rot.mat_vec(r[:, None], _arms(c, f.dtype)[None])  # [A, 4, 3]
    forces = direction[:, None, :] * f[..., None]  # [A, 4, 3]
    return jnp.sum(forces, axis=1), jnp.sum(rot.cross(arms_w, forces), axis=1)


def aero_wrench(s: DroneState, rpm: Array, r: Array, c: CF2X) -> tuple[Array, Array]:
    """Ground effect, drag and downwash of PYB_GND_DRAG_DW (spec §4.3), world frame.

    All three use the current orientation r (the ground-effect code refreshes Bullet's cache).
    """
    dtype = rpm.dtype
    ez = r[..., 2]  # body z in world, [A, 3]
    # Ground effect per propeller, only while |roll|, |pitch| < pi/2.
    arms_w = rot.mat_vec(r[:, None], _arms(c, dtype)[None])  # [A, 4, 3]
    h = jnp.maximum(s.pos[:, None, 2] + arms_w[..., 2], c.gnd_eff_h_clip)
    f_gnd = rpm * rpm * c.kf * c.gnd_eff_coeff * (c.prop_radius / (4.0 * h)) ** 2
    rpy = rot.euler_from_quat(s.quat)
    upright = (jnp.abs(rpy[:, 0]) < jnp.pi / 2) & (jnp.abs(rpy[:, 1]) < jnp.pi / 2)
    f_gnd = jnp.where(upright[:, None], f_gnd, 0.0)
    force, torque = _point_forces_wrench(r, ez, f_gnd, c)
    # Drag from the previous physics step's RPMs, rotated twice (reproduced as is).
    omega_sum = jnp.sum(2 * jnp.pi * s.last_rpm / 60.0, axis=-1, keepdims=True)
    drag_body = -jnp.asarray(c.drag_coeff, dtype) * omega_sum * s.vel
    force = force + rot.mat_vec(r, rot.mat_vec(r, drag_body))
    # Downwash on drone i from every drone j strictly above it, within 10 m horizontally.
    dz = s.pos[None, :, 2] - s.pos[:, None, 2]  # [i, j] = z_j - z_i
    dxy = jnp.sqrt(jnp.sum((s.pos[None, :, :2] - s.pos[:, None, :2]) ** 2, axis=-1))
    active = (dz > 0) & (dxy < 10.0)
    dz_safe = jnp.where(active, dz, 1.0)
    k1, k2, k3 = c.dw_coeff
    alpha = k1 * (c.prop_radius / (4.0 * dz_safe)) ** 2
    beta = k2 * dz_safe + k3
    beta = jnp.where(active, beta, 1.0)
    dw = jnp.where(active, alpha * jnp.exp(-0.5 * (dxy / beta) ** 2), 0.0)
    force = force - ez * jnp.sum(dw, axis=1, keepdims=True)
    return force, torque


def pyb_wrench(s: DroneState, rpm: Array, c: CF2X, mode: str) -> tuple[Array, Array]:
    """External world force and torque on each drone in a PYB mode, gravity and damping excluded."""
    r = rot.quat_to_mat(s.quat)
    ez_prev = rot.quat_to_mat(s.quat_prev)[..., 2]  # stale force frame (spec §4.1 step 1)
    f, tau_z = motor_forces(rpm, c)
    force, torque = _point_forces_wrench(r, ez_prev, f, c)
    torque = torque + ez_prev * tau_z[:, None]
    if mode == "PYB_GND_DRAG_DW":
        fa, ta = aero_wrench(s, rpm, r, c)
        force, torque = force + fa, torque + ta
    return force, torque


def _damping(x: Array, d: float) -> Array:
    """Bullet's linear plus quadratic damping acceleration -d (1 + |x|) x."""
    return -d * (1.0 + jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True))) * x


def _body_ang_acc(w_b: Array, tau_b: Array, c: CF2X) -> Array:
    """Euler's equation with diagonal inertia: J^-1 (tau_b - w_b x J w_b), element-wise."""
    j = jnp.asarray(c.j_diag, w_b.dtype)
    return (tau_b - rot.cross(w_b, j * w_b)) / j


def _exp_map_rotate(q: Array, w: Array, dt: float) -> Array:
    """q <- exp(w dt / 2) (x) q with Bullet's small-angle series, then normalise (§4.1 step 5)."""
    theta = jnp.sqrt(jnp.sum(w * w, axis=-1, keepdims=True))
    small = theta < 0.001
    theta_safe = jnp.where(small, 1.0, theta)
    s = jnp.where(
        small, 0.5 * dt - (dt**3 / 48.0) * theta * theta, jnp.sin(0.5 * theta * dt) / theta_safe
    )
    dq = jnp.concatenate([s * w, jnp.cos(0.5 * theta * dt)], axis=-1)
    return rot.normalize(rot.quat_mul(dq, q))


def free_accelerations(s: DroneState, rpm: Array, c: CF2X, mode: str = "PYB") -> tuple[Array, Array]:
    """The drones' accelerations without contacts (spec §4.1, §4.3): linear, world [A, 3], and
    angular, body frame [A, 3] (gyroscopic term and Bullet's damping included)."""
    d = c.pyb_damping
    force, torque = pyb_wrench(s, rpm, c, mode)
    force = force + jnp.asarray([0.0, 0.0, -c.g * c.m], rpm.dtype)
    r = rot.quat_to_mat(s.quat)
    acc = force / c.m + _damping(s.vel, d)
    w_b = rot.mat_t_vec(r, s.ang_vel)
    return acc, _body_ang_acc(w_b, rot.mat_t_vec(r, torque), c) + _damping(w_b, d)


def pyb_step(
    s: DroneState,
    rpm: Array,
    c: CF2X,
    mode: str = "PYB",
    contact_force: Array | None = None,
    contact_torque_b: Array | None = None,
) -> DroneState:
    """One physics step of the PyBullet-equivalent model (spec §4.1, §4.3).

    ``contact_force`` (world) and ``contact_torque_b`` (body frame) [A, 3] are generalised
    constraint forces from MJX; without them this is free flight.
    """
    dt = c.dt
    r = rot.quat_to_mat(s.quat)
    acc, w_dot_b = free_accelerations(s, rpm, c, mode)
    if contact_force is not None:
        acc = acc + contact_force / c.m
        w_dot_b = w_dot_b + contact_torque_b / jnp.asarray(c.j_diag, rpm.dtype)
    vel = s.vel + dt * acc
    ang_vel = s.ang_vel + dt * rot.mat_vec(r, w_dot_b)
    pos = s.pos + dt * vel
    quat = _exp_map_rotate(s.quat, ang_vel, dt)
    return s.replace(pos=pos, quat=quat, vel=vel, ang_vel=ang_vel, quat_prev=s.quat, last_rpm=rpm)


def dyn_step(s: DroneState, rpm: Array, c: CF2X) -> DroneState:
    """One physics step of the explicit DYN model (spec §4.2), reproduced with its quirks."""
    dt = c.dt
    r = rot.quat_to_mat(s.quat)
    rpy = rot.euler_from_quat(s.quat)
    f, tau_z = motor_forces(rpm, c)
    force = r[..., 2] * jnp.sum(f, axis=-1, keepdims=True)
    force = force - jnp.asarray([0.0, 0.0, c.gravity], rpm.dtype)
    arm = c.arm / jnp.sqrt(2.0).astype(rpm.dtype)
    tau = jnp.stack(
        [
            (f[:, 0] + f[:, 1] - f[:, 2] - f[:, 3]) * arm,
            (-f[:, 0] + f[:, 1] + f[:, 2] - f[:, 3]) * arm,
            tau_z,
        ],
        axis=-1,
    )
    rho_dot = _body_ang_acc(s.rpy_rates, tau, c)
    vel = s.vel + dt * force / c.m
    rpy_rates = s.rpy_rates + dt * rho_dot
    pos = s.pos + dt * vel
    rpy = rpy + dt * rpy_rates
    quat = rot.quat_from_euler(rpy)
    return s.replace(
        pos=pos,
        quat=quat,
        vel=vel,
        ang_vel=jnp.full_like(vel, -1.0),
        rpy_rates=rpy_rates,
        quat_prev=s.quat,
        last_rpm=rpm,
    )


# --- MJX ---------------------------------------------------------------------------------------


def drones_to_qpos_qvel(s: DroneState, qpos: Array, qvel: Array) -> tuple[Array, Array]:
    """Write drone poses/velocities into MJX qpos/qvel (drones own the first 7A / 6A entries)."""
    a = s.pos.shape[0]
    r = rot.quat_to_mat(s.quat)
    w_b = rot.mat_t_vec(r, s.ang_vel)  # MuJoCo's free-joint angular velocity is body frame
    qp = jnp.concatenate([s.pos, rot.xyzw_to_wxyz(s.quat)], axis=-1).reshape(-1)
    qv = jnp.concatenate([s.vel, w_b], axis=-1).reshape(-1)
    return qpos.at[: 7 * a].set(qp.astype(qpos.dtype)), qvel.at[: 6 * a].set(qv.astype(qvel.dtype))


def pyb_step_mjx(
    model: mjx.Model, data: mjx.Data, s: DroneState, rpm: Array, c: CF2X, mode: str = "PYB", plan=None
) -> tuple[mjx.Data, DroneState]:
    """One physics step with contacts resolved by MJX (spec §12: our integrator feeding MJX).

    ``mjx.forward`` detects contacts and solves for the constraint forces given our applied
    wrench (motor forces in the stale frame, Bullet damping); ``mjx.euler`` advances the
    landmarks. The drones advance by the spec's own integrator (``pyb_step``) with MJX's
    generalised constraint forces added. In free flight this is exactly §4.1; letting MuJoCo
    integrate the drones too would cost float32 accuracy (its subtree-COM arithmetic couples
    force into torque at 1 ulp of the position, about 1e-5 rad/s per step for J = 1.4e-5).
    ``s`` must mirror ``data``; drones are bodies 1..A, their dofs come first. ``plan`` (a
    ``contact_solver.BlockPlan``) solves the contacts by body blocks (contact_solver.py); None is
    ``mjx.forward`` itself.
    """
    a = s.pos.shape[0]
    force, torque = pyb_wrench(s, rpm, c, mode)
    r = rot.quat_to_mat(s.quat)
    # Bullet's damping as an applied wrench: linear as a force, angular as a body torque J*acc.
    w_b = rot.mat_t_vec(r, s.ang_vel)
    force = force + c.m * _damping(s.vel, c.pyb_damping)
    j = jnp.asarray(c.j_diag, rpm.dtype)
    torque = torque + rot.mat_vec(r, j * _damping(w_b, c.pyb_damping))
    xfrc = data.xfrc_applied.at[1 : a + 1].set(jnp.concatenate([force, torque], axis=-1))
    data = contact_solver.forward(model, data.replace(xfrc_applied=xfrc), plan)
    qfrc_c = data.qfrc_constraint[: 6 * a].reshape(a, 6)  # free joint: world force, body torque
    data = mjx.euler(model, data)
    s = pyb_step(s, rpm, c, mode, contact_force=qfrc_c[:, :3], contact_torque_b=qfrc_c[:, 3:])
    qpos, qvel = drones_to_qpos_qvel(s, data.qpos, data.qvel)
    return data.replace(qpos=qpos, qvel=qvel), s


def contact_flags(data: mjx.Data, geom_drone: Array, num_agents: int) -> Array:
    """bool[A]: drone has at least one active contact (distance <= 0) in ``data``.

    ``geom_drone`` [ngeom] maps each geom to its drone index, or -1.
    """
    con = data._impl.contact if hasattr(data, "_impl") else data.contact
    if con.dist.shape[0] == 0:
        return jnp.zeros((num_agents,), bool)
    active = con.dist <= 0.0
    hit = jnp.zeros((num_agents + 1,), bool)
    for g in (con.geom1, con.geom2):
        idx = jnp.where(geom_drone[g] >= 0, geom_drone[g], num_agents)
        hit = hit.at[idx].max(active)
    return hit[:num_agents]


