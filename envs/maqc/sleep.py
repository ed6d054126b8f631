"""Sleeping landmarks (``EnvOptions.sleeping_landmarks``): the rule that decides when the
landmarks of an env leave MuJoCo's solve and when they rejoin it.

The original never lets a landmark sleep (docs/physics.md, "Landmarks never sleep in the
original"), so this is a speed option, off by default. In the vision scene the four landmarks
rest on the ground with always-active contact rows; an env whose landmarks sleep steps the
drones with the drones-only model instead (docs/physics.md, "Sleeping landmarks").

The rule, per env and for all its landmarks together:

* **at rest**: every landmark moved slower than ``REST_SPEED`` and turned slower than
  ``REST_SPIN`` at the end of each of the last ``REST_STEPS`` env steps (a reset starts the count
  at 0: the landmarks spawn in the air and fall, awake);
* **asleep** at the start of an env step: at rest, and no drone is near a landmark. "Near" is the
  two bounding spheres (drone collision geometry, landmark proxy) within ``WAKE_MARGIN`` plus the
  distance the drone covers in one env step at its current speed; the margin covers what it can
  gain in that step (about 0.3 m/s at full thrust), so a drone can never touch a sleeping
  landmark within the step: it rejoins the solve on the step of contact or earlier;
* a sleeping landmark is frozen: its pose held, its velocity zero.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from envs.maqc import rotation as rot
from envs.maqc.constants import CF2X

REST_SPEED = 1e-3
"""m/s; far above what landmarks resting in MJX's soft contacts keep (docs/physics.md)."""
REST_SPIN = 1e-2
"""rad/s; likewise."""
REST_STEPS = 12
"""Env steps (0.25 s) at rest before the landmarks sleep; after a reset they first fall from
their spawn height and settle (docs/physics.md gives when they fall asleep)."""
WAKE_MARGIN = 0.05
"""m, added to the two bounding radii (see the module docstring)."""


def drone_bound_radius(c: CF2X) -> float:
    """Radius of a sphere about the drone's centre that holds its collision geometry (the
    ground cylinder and the sphere or cylinder proxy of scene.py)."""
    return float(np.hypot(c.collision_r, c.collision_h / 2))


def rest_count(count: Array, landmark_qvel: Array) -> Array:
    """The new rest count after a step that ended with landmark velocities ``landmark_qvel``
    [L, 6] (linear, angular); capped at ``REST_STEPS``."""
    at_rest = jnp.all(jnp.abs(landmark_qvel[:, :3]) < REST_SPEED) & jnp.all(jnp.abs(landmark_qvel[:, 3:]) < REST_SPIN)
    return jnp.where(at_rest, jnp.minimum(count + 1, REST_STEPS), 0).astype(count.dtype)


def asleep(count: Array, drone_pos: Array, drone_vel: Array, lm_pos: Array, lm_quat: Array, com_offset: Array,
           lm_radius: Array, drone_radius: float, step_dt: float) -> Array:
    """bool[]: the landmarks of this env sleep through the coming env step.

    ``drone_pos``/``drone_vel`` [A, 3]; ``lm_pos`` [L, 3] and ``lm_quat`` [L, 4] (x, y, z, w) the
    landmark body poses, ``com_offset`` [L, 3] their proxies' centres in the body frame,
    ``lm_radius`` [L] the proxies' bounding radii; ``step_dt`` the env step's duration.
    """
    centres = lm_pos + rot.mat_vec(rot.quat_to_mat(lm_quat), com_offset.astype(lm_pos.dtype))
    dist = jnp.linalg.norm(drone_pos[:, None, :] - centres[None, :, :], axis=-1)  # [A, L]
    reach = (drone_radius + lm_radius[None, :] + WAKE_MARGIN
             + jnp.linalg.norm(drone_vel, axis=-1)[:, None] * step_dt)
    return (count >= REST_STEPS) & ~jnp.any(dist < reach)
