"""Environment state, the auto-reset wrapper and a tiny Box spec shared by all envs."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jax import Array


@dataclasses.dataclass(frozen=True)
class Box:
    """A box space: shape, dtype and bounds (informational; the env never clips)."""

    shape: tuple[int, ...]
    low: float
    high: float
    dtype: Any = jnp.float32


@struct.dataclass
class Observation:
    """What the agents and the critic see. Leaves are [A, ...]."""

    state: Array  # f32[A, S] state vector of each drone (S = 12 for KIN, 20 for env.state_obs='full')
    global_state: Array  # f32[A, G] critic input, the same row for every agent
    pixels: Array | None = None  # u8[A, 48, 64, 4] camera frames (vision observations)


@struct.dataclass
class EpisodeStats:
    """Running and last-finished episode statistics, kept by ``AutoReset``."""

    ret: Array  # f32[] team return of the running episode
    length: Array  # i32[]
    last_ret: Array  # f32[] return of the last finished episode (0 before the first: see ``finished``)
    last_length: Array  # i32[]
    finished: Array  # i32[] episodes finished so far


@struct.dataclass
class EnvState:
    """The complete, pure state of one environment (leaves [A, ...] or [])."""

    drones: Any  # maqc.dynamics.DroneState
    ctrl: Any  # maqc.control.PIDState (zeros for RPM/DYN)
    data: Any  # mjx.Data of the scene; maqc.contacts.Landmarks for backend="jax_contacts"; None for "jax"
    obs: Observation
    reward: Array  # f32[A] team reward, given to every agent
    agent_reward: Array  # f32[A] each agent's own reward term
    done: Array  # bool[] terminated or truncated
    truncated: Array  # bool[] ended by the time limit (GAE may bootstrap here)
    nonfinite: Array  # bool[] the step produced a non-finite state; it was rolled back
    contact: Array  # bool[A] touched something during the last env step
    step: Array  # i32[] env steps since reset
    key: Array  # PRNG key for in-episode noise
    episode: EpisodeStats
    frame: Any = None  # u8[A, 48, 64, 4] last clean camera frames (vision obs), held between renders
    sleep: Any = None  # i32[] env steps the landmarks have been at rest (sleeping_landmarks; maqc/sleep.py)


def zero_stats(dtype) -> EpisodeStats:
    return EpisodeStats(
        ret=jnp.zeros((), dtype),
        length=jnp.zeros((), jnp.int32),
        last_ret=jnp.zeros((), dtype),  # no NaN sentinel: a NaN guard on the state stays meaningful
        last_length=jnp.zeros((), jnp.int32),
        finished=jnp.zeros((), jnp.int32),
    )


class AutoReset:
    """Resets an env when its episode ends, inside jit (for training rollouts).

    After a done step the returned state holds the reset observation while ``reward``, ``done``
    and ``truncated`` still describe the step that ended the episode. Episode return and length
    are tracked in ``state.episode``. ``keep`` names state fields carried over a reset (the MAQC
    env keeps its PID controllers by default, as the original does).
    """

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, key: Array) -> EnvState:
        return self.env.reset(key)

    def step(self, state: EnvState, action: Array) -> EnvState:
        return self._reset_if_done(self.env.step(state, action))

    def step_batch(self, states: EnvState, actions: Array, axis_name: str | None = None) -> EnvState:
        """``vmap(step)`` over a leading env axis (see the wrapped env's ``step_batch``)."""
        return jax.vmap(self._reset_if_done)(self.env.step_batch(states, actions, axis_name))

    def _reset_if_done(self, state: EnvState) -> EnvState:
        ep = state.episode
        ret = ep.ret + state.reward[0]
        length = ep.length + 1
        key, sub = jax.random.split(state.key)
        fresh = self.env.reset(sub)
        for name in self.env.keep_on_reset:
            fresh = fresh.replace(**{name: getattr(state, name)})
        done = state.done
        stats = EpisodeStats(
            ret=jnp.where(done, 0.0, ret).astype(ret.dtype),
            length=jnp.where(done, 0, length),
            last_ret=jnp.where(done, ret, ep.last_ret),
            last_length=jnp.where(done, length, ep.last_length),
            finished=ep.finished + done.astype(jnp.int32),
        )
        merged = jax.tree.map(lambda f, s: jnp.where(done, f, s), fresh, state)
        return merged.replace(
            reward=state.reward,
            agent_reward=state.agent_reward,
            done=state.done,
            truncated=state.truncated,
            nonfinite=state.nonfinite,
            contact=state.contact,
            key=key,
            episode=stats,
        )
