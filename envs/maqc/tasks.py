"""The two MAQC tasks: rewards, state observations, episode end (spec §3, §7.2, §8).

Rewards are per agent, computed from the positions after the env step; the MA2CL wrapper sums
them and gives the sum to every agent (the team reward).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import Array

from envs.maqc.constants import CF2X

TASKS = ("flock", "leader_follower")
REWARD_FORMS = ("code", "paper")
LEADER_TARGET = {"flock": (0.0, 0.0, 1.0), "leader_follower": (0.0, 0.0, 0.5)}


def agent_rewards(task: str, pos: Array, reward_form: str = "code") -> Array:
    """Per-agent rewards [A] from positions [A, 3].

    ``reward_form="code"`` (default) is what the code computes: followers compare heights z.
    ``"paper"`` uses the seed paper's eq. 9-12: flock followers compare y with the previous
    drone, leader-follower followers the full position with the leader's.
    """
    target = jnp.asarray(LEADER_TARGET[task], pos.dtype)
    leader = -jnp.sum((target - pos[0]) ** 2)[None]
    n = pos.shape[0]
    if task == "flock":
        axis = 2 if reward_form == "code" else 1
        followers = -((pos[:-1, axis] - pos[1:, axis]) ** 2)
    else:
        if reward_form == "code":
            diff = pos[0, 2] - pos[1:, 2]  # (x_i, y_i, z_0) - p_i
            followers = -(1.0 / n) * diff**2
        else:
            followers = -(1.0 / n) * jnp.sum((pos[1:] - pos[0]) ** 2, axis=-1)
    return jnp.concatenate([leader, followers])


KIN_DIM = 12
"""Length of one drone's KIN observation (position, rpy, velocity, angular velocity)."""

STATE_OBS = ("kin", "full", "kin_rate")
"""The state observation of the state-based variants: 'kin' (MA2CL's 12-dim KIN vector, spec
§7.2, what the fixtures record), 'full' (the paper's 20 values, ``full_obs``) or 'kin_rate'
(KIN with the angular velocity as 'full' has it, ``kin_rate_obs``)."""

FULL_DIM = 20
"""Length of one drone's 'full' observation (position, quaternion, rpy, velocity, angular
velocity, motor speeds: gym-pybullet-drones' state vector)."""

FULL_MOTOR_SPEEDS = slice(16, 20)
"""Where ``full_obs`` puts the motor speeds: its only entries without bounds (no RPM action is clipped)."""

MAX_ANG_VEL = 2 * math.pi
"""rad/s: the 'full' observation's angular velocity is clip(omega, +-MAX_ANG_VEL) / MAX_ANG_VEL."""


def state_dim(state_obs: str) -> int:
    """Length of one drone's state observation for ``state_obs`` (one of ``STATE_OBS``)."""
    return {"kin": KIN_DIM, "full": FULL_DIM, "kin_rate": KIN_DIM}[state_obs]


def kin_obs(task: str, pos: Array, rpy: Array, vel: Array, ang_vel: Array) -> Array:
    """The 12-dim KIN observation per drone [A, 12] (spec §7.2, MA2CL variant)."""
    max_xy, max_z, max_v_xy, max_v_z = 15.0, 5.0, 3.0, 1.0
    vz_div = 1.0 if task == "flock" else 3.0  # leader_follower keeps upstream's /3
    n = jnp.sqrt(jnp.sum(ang_vel * ang_vel, axis=-1, keepdims=True))
    unit_w = jnp.where(n != 0, ang_vel / jnp.where(n != 0, n, 1.0), ang_vel)
    return jnp.concatenate(
        [
            jnp.clip(pos[:, :2], -max_xy, max_xy) / max_xy,
            jnp.clip(pos[:, 2:3], 0.0, max_z) / max_z,
            jnp.clip(rpy[:, :2], -jnp.pi, jnp.pi) / jnp.pi,
            rpy[:, 2:3] / jnp.pi,
            jnp.clip(vel[:, :2], -max_v_xy, max_v_xy) / max_v_xy,
            jnp.clip(vel[:, 2:3], -max_v_z, max_v_z) / vz_div,
            unit_w,
        ],
        axis=-1,
    )


def full_obs(task: str, pos: Array, quat: Array, rpy: Array, vel: Array, ang_vel: Array, last_rpm: Array,
             c: CF2X) -> Array:
    """The paper's state observation per drone [A, 20] ("positions, quaternions, linear velocities,
    angular velocities, and motor speeds": gym-pybullet-drones' 20-dim state vector).

    [decision] normalised like KIN where KIN has the quantity (position, rpy, velocity); the
    quaternion as it is; the angular velocity with its magnitude, clip(omega, +-MAX_ANG_VEL) /
    MAX_ANG_VEL, where KIN keeps only its direction; the last physics step's motor speeds as
    (rpm - hover) / (max - hover), 0 at the hover and 1 at the maximum.
    """
    rate = kin_rate_obs(task, pos, rpy, vel, ang_vel)  # KIN with omega's magnitude
    motors = (last_rpm - c.hover_rpm) / (c.max_rpm - c.hover_rpm)
    return jnp.concatenate([rate[:, :3], quat, rate[:, 3:], motors], axis=-1)


def kin_rate_obs(task: str, pos: Array, rpy: Array, vel: Array, ang_vel: Array) -> Array:
    """KIN [A, 12] with its last three values the angular velocity clip(omega, +-MAX_ANG_VEL) /
    MAX_ANG_VEL, as ``full_obs`` has it, in place of KIN's unit vector omega / |omega|.

    [decision] an ablation between the two state vectors: KIN's unit vector has norm 1 whenever
    the drone turns at all, so near a hover it is a noise-driven direction at the vector's largest
    scale, beside the height divided by 5 (docs/results.md, "TrueState's state vector", says what
    it does to learning)."""
    kin = kin_obs(task, pos, rpy, vel, ang_vel)
    omega = jnp.clip(ang_vel, -MAX_ANG_VEL, MAX_ANG_VEL) / MAX_ANG_VEL
    return jnp.concatenate([kin[:, :9], omega], axis=-1)


def is_done(physics_steps_before: Array, c: CF2X) -> Array:
    """The code's ``step_counter / SIM_FREQ > EPISODE_LEN_SEC`` on the pre-increment counter.

    Integer form of the same test, so it is exact in any precision: first True on step 242.
    """
    return physics_steps_before > c.episode_len_sec * c.sim_freq


def episode_steps(c: CF2X) -> int:
    """Env steps of a whole episode: the first t with ``is_done(aggr_phy_steps * (t - 1))`` (242)."""
    return c.episode_len_sec * c.sim_freq // c.aggr_phy_steps + 2
