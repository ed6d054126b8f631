"""MAQCEnv: the gym-pybullet-drones multi-agent aviaries (MA2CL variant) as pure JAX functions.

``reset(key)`` and ``step(state, action)`` are pure, jit- and vmap-able; every per-agent array
has a leading agent axis. Task, action layer, physics mode and backend are chosen at
construction and closed over, so nothing branches on a mode at run time.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from mujoco import mjx

from envs.core import Box, EnvState, Observation, zero_stats
from envs.maqc import camera, contact_solver, contacts, control, dynamics, scene, sleep, tasks
from envs.maqc import rotation as rot
from envs.maqc.constants import CF2X, DRONE, PID, PIDGains
from envs.maqc.options import MAQCConfig, validate

_ENV_AXIS = "maqc_envs"
"""The name of ``step_batch``'s ``vmap`` over envs (collectives over the batch use it)."""


def _where(pred: Array, on_true, on_false):
    """``jnp.where`` of a scalar predicate over two pytrees of the same structure."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _at_rest(lms: contacts.Landmarks) -> contacts.Landmarks:
    """The closed form's landmarks held where they are, at zero velocity (asleep)."""
    return lms.replace(vel=jnp.zeros_like(lms.vel), ang_vel_b=jnp.zeros_like(lms.ang_vel_b))


# The reset frame of each scene (dtype, initial drone poses, landmarks, camera, depth mode), shared
# by every env of the process: see MAQCEnv._reset_frame.
_RESET_FRAMES: dict[tuple, np.ndarray] = {}
# The landmarks' fall from the reset of each scene (replay_landmark_fall), shared likewise: see
# MAQCEnv._landmark_fall.
_FALLS: dict[tuple, "LandmarkFall"] = {}
FALL_DRONE_LIFT = 10.0
"""m: the drones' height above their spawn points while the fall is solved (far out of reach)."""


class LandmarkFall(NamedTuple):
    """The landmarks' states from the reset until they fall asleep, with no drone near
    (``replay_landmark_fall``): ``states`` leaves [steps + 1, L, ...], entry t after t env steps."""

    states: Any  # contacts.Landmarks of NumPy arrays
    steps: int  # env steps until the rest count reaches sleep.REST_STEPS (or the episode ends)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _render_fixed(pos, quat, lm_pos, lm_quat, camera_cfg: camera.CameraConfig, metric: bool) -> Array:
    """One scene's frames as the observation holds them: uint8 RGB-D, or float32 with metric depth."""
    frames = camera.render(pos, quat, lm_pos, lm_quat, camera_cfg)
    return camera.metric_frames(frames, camera_cfg.far) if metric else frames.rgba

class _DronesOnly(NamedTuple):
    """The drones-only scene that steps an env whose landmarks sleep: MJX's (model, data, plan,
    geom_drone) or, with backend='jax_contacts', the contact layout without the landmarks."""

    model: Any = None
    data: Any = None  # mjx.Data template
    plan: Any = None  # contact_solver.BlockPlan or None
    geom_drone: Any = None
    layout: Any = None  # contacts.ContactLayout


class MAQCEnv:
    """Multi-agent quadcopter control: ``flock`` and ``leader_follower``."""

    def __init__(self, cfg: MAQCConfig, drone: CF2X = DRONE, gains: PIDGains = PID):
        validate(cfg)
        self.cfg = cfg
        self.c = drone
        self.gains = gains
        self.num_agents = int(cfg.num_agents)
        self.action_size = control.ACTION_SIZE[cfg.action]
        self._action_layer = self._make_action_layer()
        self.keep_on_reset = () if cfg.reset_controller else ("ctrl",)
        self.dtype = jnp.asarray(1.0).dtype  # float32, or float64 under jax_enable_x64
        self.landmarks = bool(cfg.landmarks) if cfg.landmarks is not None else cfg.obs != "kin"
        self._uses_mjx = cfg.backend == "mjx"
        self._contacts = None  # contacts.ContactLayout of backend='jax_contacts'
        if cfg.backend == "jax_contacts":
            self._contacts = contacts.layout(self.num_agents, drone, landmarks=self.landmarks,
                                             drone_collision=cfg.drone_collision)
        self.block_plan = None  # contact_solver.BlockPlan with contact_solve='blocks' where it fits
        if self._uses_mjx:
            jac = cfg.jacobian
            if jac == "auto":
                jac = "sparse" if jax.default_backend() == "cpu" else "dense"
            self.mj_model, self.scene_info = scene.build_model(
                self.num_agents,
                drone,
                landmarks=self.landmarks,
                drone_collision=cfg.drone_collision,
                jacobian=jac,
                solver_iterations=cfg.solver_iterations,
                ls_iterations=cfg.ls_iterations,
            )
            # On this process's own first device: MJX's default, jax.devices()[0], is process 0's
            # device in a multi-process run (trvae_jax/parallel.py).
            self.mjx_model = mjx.put_model(self.mj_model, device=jax.local_devices()[0], impl="jax")
            self._geom_drone = jnp.asarray(self.scene_info.geom_drone)
            self.block_plan = self._plan(self.mj_model)
        # backend='jax_contacts' without landmarks and with a PYB physics mode (DYN moves the drones
        # without contacts): an env step's free flight is tested once (contacts.drone_steps)
        self._free_flight = self._contacts is not None and not self.landmarks and cfg.physics != "DYN"
        self._sleep = None  # the drones-only scene of sleeping landmarks (sleep.py)
        if cfg.sleeping_landmarks and self._contacts is not None:
            self._sleep = _DronesOnly(layout=contacts.layout(self.num_agents, drone, landmarks=False,
                                                             drone_collision=cfg.drone_collision))
        elif cfg.sleeping_landmarks:
            mj_small, info_small = scene.build_model(
                self.num_agents, drone, landmarks=False, drone_collision=cfg.drone_collision, jacobian=jac,
                solver_iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations)
            small = mjx.put_model(mj_small, device=jax.local_devices()[0], impl="jax")
            self._sleep = _DronesOnly(
                model=small, data=mjx.make_data(small, device=jax.local_devices()[0], impl="jax"),
                plan=self._plan(mj_small),
                geom_drone=jnp.asarray(info_small.geom_drone))
        self._replay_fall = bool(cfg.replay_landmark_fall)  # options.validate: sleeping, jax_contacts
        self._init_pos = drone.init_positions(self.num_agents)
        self.vision = cfg.obs == "rgbd"
        self.camera_cfg = camera.CameraConfig(shadows=cfg.shadows, far=float(cfg.camera_far))

    def _plan(self, mj_model):
        """The block solve's plan for ``mj_model`` (None: ``mjx.forward``), with the Newton loop of
        ``solver_loop``. A fixed-length loop needs the block path, so with ``solver_loop='fixed'``
        a scene of drones alone gets a plan too (its Hessian is the drones' dense one)."""
        cfg = self.cfg
        if cfg.contact_solve != "blocks":
            return None
        fixed = cfg.solver_loop == "fixed"
        plan = contact_solver.plan_for(mj_model, self.num_agents, allow_no_leaves=fixed)
        if plan is None and fixed:
            raise ValueError("solver_loop='fixed' needs the block contact solve, which this scene does not fit")
        return None if plan is None else dataclasses.replace(plan, newton_loop=cfg.solver_loop)

    @property
    def num_landmarks(self) -> int:
        """Landmarks in the physics (0 for backend='jax', which has none)."""
        if self._uses_mjx:
            return self.scene_info.num_landmarks
        return self._contacts.num_landmarks if self._contacts is not None else 0

    @property
    def episode_steps(self) -> int:
        """Env steps of one episode (the time limit; episodes never end earlier unless non-finite)."""
        return tasks.episode_steps(self.c)

    @property
    def deterministic_episodes(self) -> bool:
        """Reset and step use no randomness (no observation noise): under a deterministic policy
        every episode from reset is the same episode."""
        return self.cfg.obs_noise == "none"

    # -- spaces ---------------------------------------------------------------------------------
    @property
    def action_space(self) -> Box:
        """Per-agent action box [A, k]; actions are not clipped (spec §6)."""
        return Box((self.num_agents, self.action_size), -1.0, 1.0)

    def observation_spec(self):
        """Shapes and dtypes of the observation, from the reset state (no hand-written shapes)."""
        return jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs

    # -- reset ----------------------------------------------------------------------------------
    def reset(self, key: Array) -> EnvState:
        """The initial state: every episode starts from the same configuration (spec §5)."""
        dt = self.dtype
        a = self.num_agents
        pos = jnp.asarray(self._init_pos, dt)
        quat = jnp.tile(jnp.asarray([0.0, 0.0, 0.0, 1.0], dt), (a, 1))
        zeros = jnp.zeros((a, 3), dt)
        drones = dynamics.initial_drones(pos, quat, zeros, zeros)
        data = None
        if self._uses_mjx:
            data = mjx.make_data(self.mjx_model, device=jax.local_devices()[0], impl="jax")
            qpos, qvel = dynamics.drones_to_qpos_qvel(drones, data.qpos, data.qvel)
            data = data.replace(qpos=qpos, qvel=qvel)
        elif self._contacts is not None:
            data = contacts.initial_landmarks(self.num_landmarks, dt)
        key, sub = jax.random.split(key)
        frame = self._reset_frame() if self.vision else None
        state = EnvState(
            drones=drones,
            ctrl=control.PIDState.zeros(a, dt),
            data=data,
            obs=self._observe(drones, frame, sub),
            reward=jnp.zeros((a,), dt),
            agent_reward=jnp.zeros((a,), dt),
            done=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            nonfinite=jnp.zeros((), bool),
            contact=jnp.zeros((a,), bool),
            step=jnp.zeros((), jnp.int32),
            key=key,
            episode=zero_stats(dt),
            frame=frame,
            sleep=None if self._sleep is None else jnp.zeros((), jnp.int32),
        )
        if self._uses_mjx and not isinstance(key, jax.core.Tracer):
            # Called eagerly, MJX's data comes committed to this process's device (make_data's
            # device=) and the rest uncommitted; a jitted step would compile once for that mix
            # and again for its own output, all committed. Commit all of it: one compile.
            state = jax.device_put(state, jax.local_devices()[0])
        return state

    # -- step -----------------------------------------------------------------------------------
    def step(self, state: EnvState, action: Array) -> EnvState:
        """Apply one action [A, k]: action layer once, then 5 physics steps (48 Hz control)."""
        action = jnp.asarray(action)  # a list or a NumPy array is fine too
        self._check_action(action, 0)
        # Geometry and dynamics at full float32 precision on GPU (mjx-platform.md §8).
        with jax.default_matmul_precision("highest"):
            return self._step(state, action.astype(self.dtype), render=True, physics="auto")[0]

    def step_batch(self, states: EnvState, actions: Array, axis_name: str | None = None) -> EnvState:
        """``vmap(step)`` over a leading env axis, with the render hold decided for the batch.

        Under ``vmap`` the per-env hold's ``lax.cond`` becomes a select, so every step would
        render. Here the camera runs only on steps where some env needs a new frame (all of them
        while the envs are in phase, as after a common reset), and each env keeps or replaces its
        frame as ``step`` would: the result equals ``vmap(step)``. ``axis_name`` names an outer
        ``vmap`` axis (e.g. seeds) to take the decision over as well, so it stays a branch.
        """
        actions = jnp.asarray(actions)
        self._check_action(actions, 1)
        hold = self.vision and self.cfg.render_every > 1
        with jax.default_matmul_precision("highest"):
            s, subs = self._physics_batch(states, actions.astype(self.dtype), render=not hold, axis_name=axis_name)
            if not hold:
                return s
            fresh = self._fresh_frame(states.step)  # [E]
            need = jnp.any(fresh).astype(jnp.int32)
            if axis_name is not None:
                need = jax.lax.psum(need, axis_name)

            def new_frames():
                frames = jax.vmap(self.render)(s.drones, s.data)
                keep = fresh.reshape(fresh.shape + (1,) * (frames.ndim - 1))
                return jnp.where(keep, frames, states.frame)

            frame = jax.lax.cond(need > 0, new_frames, lambda: states.frame)
            obs = jax.vmap(self._observe)(s.drones, frame, subs)
        return s.replace(frame=frame, obs=obs)

    def _physics_batch(self, states: EnvState, actions: Array, render: bool, axis_name: str | None):
        """``vmap(_step)`` over the batch. With sleeping landmarks the drones-only scene is a real
        branch, taken when every env's landmarks sleep (over ``axis_name`` too). With a few envs
        awake (``compact_contacts``, and no more than a sub-batch of ``contacts.touching_batches``
        holds, the largest over ``axis_name``) every env steps in the drones-only scene and the
        awake ones step again in the full scene, gathered into that sub-batch: what ``vmap(step)``
        gives. With more awake, every env steps in the full scene and the sleeping envs'
        landmarks are held frozen. That equals ``vmap(step)`` (which picks the scene per env)
        except that a sleeping env's drones with active contact rows of their own (on the
        ground, against each other) are solved with the landmarks' resting rows in the same
        Newton solve: they then differ at the solver's tolerance. Picking per env under ``vmap``
        would run both scenes for every env (docs/benchmarks.md, "Sleeping landmarks", measures
        why that does not pay).
        With ``replay_landmark_fall`` an env replaying the landmarks' fall counts as asleep for
        the branch, and takes the fall's table in both."""
        outer = () if axis_name is None else ((axis_name,) if isinstance(axis_name, str) else tuple(axis_name))
        axes = (_ENV_AXIS,) + outer  # the contact-free branch of backend='jax_contacts' is decided over these

        def batch(physics):
            def one(st, a):
                return self._step(st, a, render=render, physics=physics, axes=axes)
            return lambda: jax.vmap(one, axis_name=_ENV_AXIS)(states, actions)

        if self._sleep is None:
            return batch("full")()
        asleep = jax.vmap(self._asleep)(states)
        scripted = jax.vmap(self._on_script)(states)  # all False without replay_landmark_fall
        awake = ~(asleep | scripted)
        n_awake = jnp.sum(awake.astype(jnp.int32))
        if outer:
            n_awake = jax.lax.pmax(n_awake, outer)

        def full_held():
            s, subs = batch("full")()
            keep = asleep[:, None]
            if self._contacts is not None:  # data: contacts.Landmarks [E, L, ...]
                held = jax.vmap(_where)(asleep, _at_rest(states.data), s.data)
                if self._replay_fall:  # the fall's table, as where every env replays (above)
                    held = jax.vmap(_where)(scripted, jax.vmap(self._fall_next)(states), held)
                return s.replace(data=held), subs
            i, j = 7 * self.num_agents, 6 * self.num_agents
            qpos = s.data.qpos.at[:, i:].set(jnp.where(keep, states.data.qpos[:, i:], s.data.qpos[:, i:]))
            qvel = s.data.qvel.at[:, j:].set(jnp.where(keep, 0.0, s.data.qvel[:, j:]))
            return s.replace(data=s.data.replace(qpos=qpos, qvel=qvel)), subs

        full = jax.vmap(lambda st, a: self._step(st, a, render=render, physics="full", axes=axes),
                        axis_name=_ENV_AXIS)  # the awake envs again, in the full scene
        sizes = (contacts.touching_batches(asleep.size, self.cfg.sub_batch_ratio) if self.cfg.compact_contacts
                 else (asleep.size,))
        return contacts.in_sub_batches(awake, n_awake, sizes, batch("frozen"), full, full_held, (states, actions))

    def _reach_args(self, state: EnvState) -> tuple:
        """``sleep.out_of_reach``'s arguments for ``state``."""
        lm_pos, lm_quat = self.landmark_poses_of(state.data)
        n_l = self.num_landmarks
        return (state.drones.pos, state.drones.vel, lm_pos, lm_quat, jnp.asarray(scene.LANDMARK_COM_OFFSET[:n_l]),
                jnp.asarray(scene.LANDMARK_BOUND_RADIUS[:n_l], self.dtype), sleep.drone_bound_radius(self.c),
                self.c.aggr_phy_steps * self.c.dt)

    def _asleep(self, state: EnvState) -> Array:
        """bool[]: this env's landmarks sleep through the coming step (sleep.py's rule)."""
        return sleep.asleep(state.sleep, *self._reach_args(state))

    def _on_script(self, state: EnvState) -> Array:
        """bool[]: the coming step replays the landmarks' fall (``replay_landmark_fall``): they are
        where the fall has them after ``state.step`` steps, bit for bit, that many steps have not
        yet brought them to sleep, and no drone can reach one within the step. Then the solve would
        move them as it did when the fall was solved, with no drone near (to rounding: the table is
        one env's solve, a batch's rounds differently; docs/physics.md). Always False without the
        option."""
        if not self._replay_fall:
            return jnp.zeros((), bool)
        fall = self._landmark_fall()
        t = state.step
        here = jax.tree.map(lambda x: jnp.asarray(x)[jnp.minimum(t, fall.steps)], fall.states)
        same = jnp.all(jnp.stack([jnp.all(a == b) for a, b in zip(jax.tree.leaves(here), jax.tree.leaves(state.data))]))
        return (t < fall.steps) & same & sleep.out_of_reach(*self._reach_args(state))

    def _fall_next(self, state: EnvState) -> contacts.Landmarks:
        """The landmarks after the coming step of the fall (valid where ``_on_script``)."""
        fall = self._landmark_fall()
        return jax.tree.map(lambda x: jnp.asarray(x)[jnp.minimum(state.step + 1, fall.steps)], fall.states)

    def _landmark_fall(self) -> LandmarkFall:
        """The landmarks' fall from their spawn poses to sleep, solved once per process and scene by
        the env's own physics step, with the drones ``FALL_DRONE_LIFT`` above their spawn points,
        motors off: no drone comes near, so no row couples a drone to a landmark and the landmarks
        move as in any episode whose drones stay out of their reach."""
        cfg = self.cfg
        key = (str(self.dtype), self.num_agents, self.c, cfg.physics, cfg.drone_collision, cfg.solver_iterations,
               cfg.ls_iterations)
        if key not in _FALLS:
            with jax.ensure_compile_time_eval(), jax.default_matmul_precision("highest"):
                a, dt = self.num_agents, self.dtype
                lift = jnp.asarray(self._init_pos, dt) + jnp.asarray([0.0, 0.0, FALL_DRONE_LIFT], dt)
                quat = jnp.tile(jnp.asarray([0.0, 0.0, 0.0, 1.0], dt), (a, 1))
                zeros = jnp.zeros((a, 3), dt)
                drones = dynamics.initial_drones(lift, quat, zeros, zeros)
                rpm = jnp.zeros((a, 4), dt)

                @jax.jit
                def env_step(drones, lms, count):
                    drones, lms, _ = self._substeps(drones, lms, rpm, self.physics_step)
                    return drones, lms, sleep.rest_count(count, jnp.concatenate([lms.vel, lms.ang_vel_b], -1))

                lms, count = contacts.initial_landmarks(self.num_landmarks, dt), jnp.zeros((), jnp.int32)
                states = [lms]
                while int(count) < sleep.REST_STEPS and len(states) <= self.episode_steps:
                    drones, lms, count = env_step(drones, lms, count)
                    states.append(lms)
                stacked = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *states)
                _FALLS[key] = LandmarkFall(states=stacked, steps=len(states) - 1)
        return _FALLS[key]

    def _fresh_frame(self, step: Array) -> Array:
        """The render hold: the step leaving ``step`` renders a new frame (steps 1, 1+k, ...)."""
        return (step % self.cfg.render_every) == 0

    def _check_action(self, action: Array, batch_dims: int) -> None:
        want = (self.num_agents, self.action_size)
        if tuple(action.shape[batch_dims:]) != want or action.ndim != batch_dims + 2:
            raise ValueError(
                f"action has shape {tuple(action.shape)}; MAQC {self.cfg.action!r} with "
                f"num_agents={self.num_agents} expects {'(envs, ) + ' if batch_dims else ''}{want} (agents, action size)"
            )

    def action_to_rpm(self, state: EnvState, action: Array):
        """The action layer: (new PID state, RPM [A, 4]); chosen at construction."""
        return self._action_layer(state, action)

    def _make_action_layer(self):
        """The action layer of ``cfg.action`` as one function (no mode dispatch at step time)."""
        cfg, c, gains = self.cfg, self.c, self.gains
        if cfg.action == "RPM":
            return lambda state, a: (state.ctrl, control.rpm_action(a, c))
        if cfg.action == "ONE_D_RPM":
            return lambda state, a: (state.ctrl, control.one_d_rpm_action(a, c))
        if cfg.action in ("DYN", "ONE_D_DYN"):
            return lambda state, a: (state.ctrl, control.dyn_action(a, c)[0])
        one_d = cfg.action == "ONE_D_PID"
        dt_c = c.aggr_phy_steps * c.dt

        def pid(state, a):
            if one_d:  # p* = p + 0.1 (0, 0, a0)
                a = jnp.concatenate([jnp.zeros_like(a), jnp.zeros_like(a), a], -1)
            d = state.drones
            ctrl, out = control.pid_control(state.ctrl, d.pos, d.quat, d.vel, d.pos + 0.1 * a, gains, c, dt_c)
            return ctrl, out.rpm

        return pid

    def physics_step(self, drones, data, rpm: Array, axes: tuple[str, ...] = ()):
        """One 1/240 s physics step with the RPMs held: returns (drones, data, contact [A]).
        ``axes``: the enclosing ``vmap`` axes (``contacts.physics_step``)."""
        return self._physics_step_in(drones, data, rpm, self.mjx_model if self._uses_mjx else None,
                                     self.block_plan, self._geom_drone if self._uses_mjx else None, axes)

    def _physics_step_in(self, drones, data, rpm: Array, model, plan, geom_drone, axes: tuple[str, ...] = ()):
        """``physics_step`` in the MJX scene ``model`` (with ``plan`` and ``geom_drone`` of it)."""
        cfg, c = self.cfg, self.c
        no_contact = jnp.zeros((self.num_agents,), bool)
        if cfg.physics == "DYN":
            drones = dynamics.dyn_step(drones, rpm, c)
            if self._uses_mjx:  # DYN never calls stepSimulation: only the drones move
                qpos, qvel = dynamics.drones_to_qpos_qvel(drones, data.qpos, data.qvel)
                data = data.replace(qpos=qpos, qvel=qvel)
            return drones, data, no_contact
        if self._contacts is not None:
            return contacts.physics_step(self._contacts, c, drones, data, rpm, cfg.physics,
                                         cfg.solver_iterations, cfg.ls_iterations, axes)
        if data is None:
            return dynamics.pyb_step(drones, rpm, c, cfg.physics), None, no_contact
        data, drones = dynamics.pyb_step_mjx(model, data, drones, rpm, c, cfg.physics, plan)
        contact = dynamics.contact_flags(data, geom_drone, self.num_agents)
        return drones, data, contact

    def _substeps(self, drones, data, rpm: Array, step):
        """The env step's ``aggr_phy_steps`` physics steps of ``step``: (drones, data, contact [A])."""
        def sub(carry, _):
            drones, data, contact = carry
            with jax.named_scope("physics"):
                drones, data, hit = step(drones, data, rpm)
            return (drones, data, contact | hit), None

        init = (drones, data, jnp.zeros((self.num_agents,), bool))
        return jax.lax.scan(sub, init, None, length=self.c.aggr_phy_steps)[0]

    def _drone_substeps(self, lay: contacts.ContactLayout, drones, rpm: Array, axes: tuple[str, ...]):
        """``_substeps`` of backend='jax_contacts' in a scene without landmarks (``lay``): the
        free flight of a swarm in the air is tested once per env step (``contacts.drone_steps``)."""
        cfg = self.cfg
        with jax.named_scope("physics"):
            batch_axis = _ENV_AXIS if cfg.compact_contacts and _ENV_AXIS in axes else None
            return contacts.drone_steps(lay, self.c, drones, rpm, cfg.physics, cfg.solver_iterations,
                                        cfg.ls_iterations, self.c.aggr_phy_steps, axes, batch_axis,
                                        batch_ratio=cfg.sub_batch_ratio)

    def _frozen_substeps(self, drones, data, rpm: Array, axes: tuple[str, ...] = ()):
        """``_substeps`` with the landmarks asleep: the drones step in the drones-only scene (their
        dofs come first in both), the landmarks hold their poses at zero velocity."""
        a, sm = self.num_agents, self._sleep
        if self._contacts is not None:
            drones, contact = self._drone_substeps(sm.layout, drones, rpm, axes)
            return drones, _at_rest(data), contact
        small = sm.data.replace(qpos=data.qpos[: 7 * a], qvel=data.qvel[: 6 * a],
                                qacc_warmstart=data.qacc_warmstart[: 6 * a], time=data.time)
        drones, small, contact = self._substeps(
            drones, small, rpm, lambda d, x, r: self._physics_step_in(d, x, r, sm.model, sm.plan, sm.geom_drone))
        data = data.replace(qpos=data.qpos.at[: 7 * a].set(small.qpos),
                            qvel=data.qvel.at[: 6 * a].set(small.qvel).at[6 * a :].set(0.0),
                            qacc_warmstart=data.qacc_warmstart.at[: 6 * a].set(small.qacc_warmstart), time=small.time)
        return drones, data, contact

    def _step(self, state: EnvState, action: Array, render: bool, physics: str,
              axes: tuple[str, ...] = ()) -> tuple[EnvState, Array]:
        """One env step; with ``render=False`` the frame is held (``step_batch`` renders).
        ``physics``: 'full' (the scene as built), 'frozen' (the landmarks asleep) or 'auto' (by
        ``_asleep``; 'full' without sleeping landmarks). ``axes``: the enclosing ``vmap`` axes
        (``step_batch``'s).

        Returns the new state and the key of this step's observation noise.
        """
        c = self.c
        with jax.named_scope("action_layer"):  # scopes name the kernels in a profile
            ctrl, rpm = self.action_to_rpm(state, action)

        def full():
            if self._free_flight:
                drones, contact = self._drone_substeps(self._contacts, state.drones, rpm, axes)
                return drones, state.data, contact  # data: the scene's (empty) landmarks
            return self._substeps(state.drones, state.data, rpm, functools.partial(self.physics_step, axes=axes))

        def frozen():  # the landmarks asleep, or replaying their fall (replay_landmark_fall)
            drones, data, contact = self._frozen_substeps(state.drones, state.data, rpm, axes)
            if self._replay_fall:
                data = _where(self._on_script(state), self._fall_next(state), data)
            return drones, data, contact

        if self._sleep is None or physics == "full":
            drones, data, contact = full()
        elif physics == "frozen":
            drones, data, contact = frozen()
        else:
            drones, data, contact = jax.lax.cond(self._asleep(state) | self._on_script(state), frozen, full)

        # A non-finite state is rolled back and ends the episode; it never propagates.
        leaves = jax.tree.leaves((drones, ctrl))
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
        keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)  # noqa: E731
        drones = keep(drones, state.drones)
        ctrl = keep(ctrl, state.ctrl)
        data = keep(data, state.data) if data is not None else None
        rest = None
        if self._sleep is not None:
            if self._contacts is not None:  # the centres of mass' velocities, body-frame spin
                lm_qvel = jnp.concatenate([data.vel, data.ang_vel_b], -1)
            else:  # the free joints' velocities
                lm_qvel = data.qvel[6 * self.num_agents :].reshape(self.num_landmarks, 6)
            rest = keep(sleep.rest_count(state.sleep, lm_qvel), state.sleep)

        frame, key = state.frame, state.key
        if self.vision:
            if render:
                fresh = self._fresh_frame(state.step)
                frame = jax.lax.cond(fresh, lambda: self.render(drones, data), lambda: state.frame)
            key, sub = jax.random.split(key)
        else:
            sub = key
        agent_reward = tasks.agent_rewards(self.cfg.task, drones.pos, self.cfg.reward_form)
        team = jnp.sum(agent_reward)
        time_up = tasks.is_done(state.step * c.aggr_phy_steps, c)
        new = state.replace(
            drones=drones,
            ctrl=ctrl,
            data=data,
            obs=self._observe(drones, frame, sub),
            frame=frame,
            key=key,
            reward=jnp.broadcast_to(team, (self.num_agents,)),
            agent_reward=agent_reward,
            done=time_up | ~finite,
            truncated=time_up,
            nonfinite=~finite,
            contact=contact,
            step=state.step + 1,
            sleep=rest,
        )
        return new, sub

    def landmark_poses(self, state: EnvState) -> tuple[Array, Array]:
        """Landmark body poses of ``state`` (see ``landmark_poses_of``)."""
        return self.landmark_poses_of(state.data)

    def landmark_poses_of(self, data) -> tuple[Array, Array]:
        """Landmark body poses for the camera: positions [L, 3] and quaternions (x, y, z, w) [L, 4].

        Body origins are the spawn points moved with the body; ``scene_info.landmark_com_offset``
        gives each centre of mass in the body frame. L = 0 without landmarks.
        """
        n_l = self.num_landmarks
        if n_l == 0:
            return jnp.zeros((0, 3), self.dtype), jnp.zeros((0, 4), self.dtype)
        if self._contacts is not None:
            return contacts.landmark_origins(data), data.quat
        q = data.qpos[7 * self.num_agents : 7 * (self.num_agents + n_l)].reshape(n_l, 7)
        return q[:, :3], rot.wxyz_to_xyzw(q[:, 3:])

    def _reset_frame(self) -> Array:
        """The camera frames of the (fixed) initial configuration, rendered once per process.

        Every episode starts from the same poses, so ``AutoReset`` (which builds a reset state
        every step) never pays for a render. The frame is one compiled call (``_render_fixed``),
        not the render's few hundred operations run one by one, each compiled on its own, which took
        seconds of every run's start; and it is shared by every env of the same scene (``_RESET_FRAMES``:
        a trainer's training and evaluation envs are two). The uint8 frames are those of the
        operations run one by one, bit for bit; metric depth (float32) may differ from them by
        float rounding, as every frame of the compiled step does.
        """
        n_l = self.num_landmarks
        key = (str(self.dtype), np.asarray(self._init_pos).tobytes(), n_l, self.camera_cfg, self.cfg.depth)
        if key not in _RESET_FRAMES:
            with jax.ensure_compile_time_eval():
                a = self.num_agents
                pos = jnp.asarray(self._init_pos, self.dtype)
                quat = jnp.tile(jnp.asarray([0.0, 0.0, 0.0, 1.0], self.dtype), (a, 1))
                lm_pos = jnp.asarray(scene.LANDMARK_INIT_POS[:n_l], self.dtype)
                lm_quat = jnp.tile(jnp.asarray([0.0, 0.0, 0.0, 1.0], self.dtype), (n_l, 1))
                out = _render_fixed(pos, quat, lm_pos, lm_quat, self.camera_cfg, self.cfg.depth == "metric")
                _RESET_FRAMES[key] = np.asarray(out)
        return jnp.asarray(_RESET_FRAMES[key])

    def render(self, drones, data) -> Array:
        """Every drone's camera frame of this state: uint8 [A, 48, 64, 4] (float32 with depth='metric')."""
        lm_pos, lm_quat = self.landmark_poses_of(data)
        with jax.named_scope("camera"):
            frames = camera.render(drones.pos, drones.quat, lm_pos, lm_quat, self.camera_cfg)
        if self.cfg.depth == "metric":
            return camera.metric_frames(frames, self.camera_cfg.far)
        return frames.rgba

    def _observe(self, drones, frame, key) -> Observation:
        if self.cfg.state_obs == "full":
            state = tasks.full_obs(self.cfg.task, drones.pos, drones.quat, drones.rpy, drones.vel, drones.ang_vel,
                                   drones.last_rpm, self.c)
        elif self.cfg.state_obs == "kin_rate":
            state = tasks.kin_rate_obs(self.cfg.task, drones.pos, drones.rpy, drones.vel, drones.ang_vel)
        else:
            state = tasks.kin_obs(self.cfg.task, drones.pos, drones.rpy, drones.vel, drones.ang_vel)
        flat = state.reshape(-1)
        glob = jnp.broadcast_to(flat, (self.num_agents,) + flat.shape)
        pixels = None
        if self.vision:
            pixels = frame if self.cfg.obs_noise == "none" else self._noisy(frame, key)
        return Observation(state=state, global_state=glob, pixels=pixels)

    def _noisy(self, frame: Array, key: Array) -> Array:
        """algorithm.md §13: Gaussian noise on the 0-255 scale, all 4 channels, rounded and clipped."""
        std = np.atleast_1d(np.asarray(self.cfg.obs_noise_std, np.float32))
        if self.cfg.obs_noise == "shared":
            xi = std[0] * jax.random.normal(key, frame.shape[1:])[None]
        else:
            xi = jnp.asarray(std)[:, None, None, None] * jax.random.normal(key, frame.shape)
        return jnp.clip(jnp.round(frame.astype(jnp.float32) + xi), 0, 255).astype(jnp.uint8)
