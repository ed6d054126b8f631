"""Host-side views of the MAQC env for the tools people already use (NumPy in, NumPy out).

* ``GymnasiumEnv``: one swarm as a ``gymnasium.Env`` (observation: all agents' frames
  ``uint8[N, 48, 64, 4]`` or KIN ``float32[N, 12]``; action ``float32[N, k]``; team reward).
* ``GymnasiumVectorEnv``: E swarms as a ``gymnasium.vector.VectorEnv`` stepped by one jitted
  ``vmap`` (same-step auto-reset: the observation after a done is the reset one).
* ``PettingZooEnv``: one swarm as a ``pettingzoo.ParallelEnv`` with agents ``drone_0..``.
* ``BraxEnv``: one swarm as a ``brax.envs.Env`` (pure JAX, jittable, no round trip), so Brax's
  own trainers (``brax.training.agents.ppo``) run on MAQC: the swarm is one centralised agent
  whose observation is every drone's KIN vector ``[N * 12]`` and whose action is every drone's
  action ``[N * k]``, with the team reward.

Gymnasium and PettingZoo are optional (``pip install trvae-jax[adapters]``); the JAX env in
``envs.make`` is what training uses. The host-side adapters cost one device round trip per step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.maqc import tasks


def _import(name: str):
    try:
        return __import__(name)
    except ImportError as e:
        raise ImportError(f"envs.adapters needs {name}: pip install 'trvae-jax[adapters]'") from e


def _obs_np(env, obs) -> np.ndarray:
    return np.asarray(obs.pixels) if env.vision else np.asarray(obs.state, np.float32)


def _spaces(env):
    gym = _import("gymnasium")
    n, k = env.num_agents, env.action_size
    if env.vision:
        if env.cfg.depth == "metric":
            obs = gym.spaces.Box(0.0, np.inf, (n, 48, 64, 4), np.float32)
        else:
            obs = gym.spaces.Box(0, 255, (n, 48, 64, 4), np.uint8)
    else:  # KIN (spec §7.2): z in [0, 1], everything else in [-1, 1]; 'full' adds unbounded motor speeds
        d = tasks.state_dim(env.cfg.state_obs)
        low, high = np.full((n, d), -1.0, np.float32), np.ones((n, d), np.float32)
        low[:, 2] = 0.0
        if env.cfg.state_obs == "full":
            low[:, tasks.FULL_MOTOR_SPEEDS], high[:, tasks.FULL_MOTOR_SPEEDS] = -np.inf, np.inf
        obs = gym.spaces.Box(low, high, dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (n, k), np.float32)
    return obs, act


def _seed_key(seed) -> jax.Array:
    return jax.random.PRNGKey(0 if seed is None else int(seed))


def _make_gym_env_class():
    gym = _import("gymnasium")

    class _GymnasiumEnv(gym.Env):
        """One MAQC swarm as a Gymnasium env; ``envs.make`` arguments pass through."""

        metadata = {"render_modes": []}

        def __init__(self, task: str = "flock", num_agents: int = 4, action: str = "PID", **options):
            self.env = envs.make(task, num_agents, action, **options)
            self.observation_space, self.action_space = _spaces(self.env)
            self._reset = jax.jit(self.env.reset)
            self._step = jax.jit(self.env.step)
            self._state = None
            self._key = _seed_key(None)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            if seed is not None:
                self._key = _seed_key(seed)
            self._key, sub = jax.random.split(self._key)
            self._state = self._reset(sub)
            return _obs_np(self.env, self._state.obs), {}

        def step(self, action):
            if self._state is None:
                raise RuntimeError("call reset() before step()")
            a = np.asarray(action, np.float32).reshape(self.action_space.shape)
            self._state = self._step(self._state, jnp.asarray(a))
            s = self._state
            truncated = bool(s.truncated)
            terminated = bool(s.done) and not truncated
            info = {"agent_reward": np.asarray(s.agent_reward), "contact": np.asarray(s.contact)}
            return _obs_np(self.env, s.obs), float(s.reward[0]), terminated, truncated, info

    return _GymnasiumEnv


def _make_vector_env_class():
    gym = _import("gymnasium")
    from gymnasium.vector import AutoresetMode, VectorEnv

    class _GymnasiumVectorEnv(VectorEnv):
        """E MAQC swarms stepped together by one jitted vmap (same-step auto-reset)."""

        metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

        def __init__(self, num_envs: int, task: str = "flock", num_agents: int = 4, action: str = "PID", **options):
            if int(num_envs) < 1:
                raise ValueError(f"num_envs must be >= 1, got {num_envs}")
            self.env = envs.make(task, num_agents, action, auto_reset=True, **options)
            self.num_envs = int(num_envs)
            self.single_observation_space, self.single_action_space = _spaces(self.env)
            self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
            self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
            self._reset = jax.jit(jax.vmap(self.env.reset))
            self._step = jax.jit(self.env.step_batch)
            self._state = None
            self._key = _seed_key(None)

        def reset(self, *, seed=None, options=None):
            if seed is not None:
                self._key = _seed_key(seed if np.isscalar(seed) else seed[0])
            self._key, sub = jax.random.split(self._key)
            self._state = self._reset(jax.random.split(sub, self.num_envs))
            return _obs_np(self.env, self._state.obs), {}

        def step(self, actions):
            if self._state is None:
                raise RuntimeError("call reset() before step()")
            a = np.asarray(actions, np.float32).reshape(self.action_space.shape)
            self._state = s = self._step(self._state, jnp.asarray(a))
            truncated = np.asarray(s.truncated)
            terminated = np.asarray(s.done) & ~truncated
            info = {"agent_reward": np.asarray(s.agent_reward), "episode_return": np.where(np.asarray(s.episode.finished) > 0, np.asarray(s.episode.last_ret), np.nan)}
            return _obs_np(self.env, s.obs), np.asarray(s.reward[:, 0]), terminated, truncated, info

    return _GymnasiumVectorEnv


def _make_pettingzoo_class():
    from pettingzoo import ParallelEnv

    class _PettingZooEnv(ParallelEnv):
        """One MAQC swarm as a PettingZoo ParallelEnv; every agent gets the team reward."""

        metadata = {"name": "maqc_v0", "render_modes": []}

        def __init__(self, task: str = "flock", num_agents: int = 4, action: str = "PID", **options):
            self.env = envs.make(task, num_agents, action, **options)
            self.possible_agents = [f"drone_{i}" for i in range(self.env.num_agents)]
            self.agents = []
            obs, act = _spaces(self.env)
            gym = _import("gymnasium")
            self._obs_space = gym.spaces.Box(obs.low[0], obs.high[0], dtype=obs.dtype)
            self._act_space = gym.spaces.Box(act.low[0], act.high[0], dtype=act.dtype)
            self._reset = jax.jit(self.env.reset)
            self._step = jax.jit(self.env.step)
            self._state = None
            self._key = _seed_key(None)

        def observation_space(self, agent):
            return self._obs_space

        def action_space(self, agent):
            return self._act_space

        def _split(self, x):
            return {a: x[i] for i, a in enumerate(self.possible_agents)}

        def reset(self, seed=None, options=None):
            if seed is not None:
                self._key = _seed_key(seed)
            self._key, sub = jax.random.split(self._key)
            self._state = self._reset(sub)
            self.agents = list(self.possible_agents)
            return self._split(_obs_np(self.env, self._state.obs)), {a: {} for a in self.agents}

        def step(self, actions):
            if not self.agents:
                raise RuntimeError("the episode is over: call reset()")
            zero = np.zeros(self._act_space.shape, np.float32)
            a = np.stack([np.asarray(actions.get(ag, zero), np.float32) for ag in self.possible_agents])
            self._state = s = self._step(self._state, jnp.asarray(a))
            obs = self._split(_obs_np(self.env, s.obs))
            truncated = bool(s.truncated)
            terminated = bool(s.done) and not truncated
            team = float(s.reward[0])
            agents = self.agents
            out = ({a: obs[a] for a in agents}, {a: team for a in agents}, {a: terminated for a in agents},
                   {a: truncated for a in agents}, {a: {} for a in agents})
            if terminated or truncated:
                self.agents = []
            return out

    return _PettingZooEnv


def _make_brax_class():
    from brax.envs.base import Env, State

    class _BraxEnv(Env):
        """MAQC with KIN observations behind Brax's env interface (reset / step on ``brax.envs.State``).

        ``pipeline_state`` is the whole MAQC ``EnvState``, so Brax's wrappers (episode length,
        auto-reset, vmap) act on it as on any pytree. ``done`` comes from the env's time limit
        (and a rolled-back non-finite step); ``info["truncation"]`` marks the time limit.
        """

        def __init__(self, task: str = "flock", num_agents: int = 4, action: str = "PID", **options):
            options.setdefault("obs", "kin")
            if options["obs"] != "kin":
                raise ValueError("BraxEnv is a state-observation view: obs must be 'kin'")
            self.env = envs.make(task, num_agents, action, **options)

        @property
        def observation_size(self) -> int:
            return self.env.num_agents * tasks.state_dim(self.env.cfg.state_obs)

        @property
        def action_size(self) -> int:
            return self.env.num_agents * self.env.action_size

        @property
        def backend(self) -> str:
            return "mjx"

        def _obs(self, s):
            return s.obs.state.reshape(-1)

        def reset(self, rng: jax.Array) -> State:
            s = self.env.reset(rng)
            zero = jnp.zeros((), s.reward.dtype)
            return State(pipeline_state=s, obs=self._obs(s), reward=zero, done=zero,
                         metrics={"leader_reward": zero}, info={"truncation": zero})

        def step(self, state: State, action: jax.Array) -> State:
            s = self.env.step(state.pipeline_state, action.reshape(self.env.num_agents, self.env.action_size))
            return state.replace(pipeline_state=s, obs=self._obs(s), reward=s.reward[0],
                                 done=s.done.astype(s.reward.dtype),
                                 metrics={**state.metrics, "leader_reward": s.agent_reward[0]},
                                 info={**state.info, "truncation": s.truncated.astype(s.reward.dtype)})

    return _BraxEnv


def __getattr__(name):  # classes are built on first use, so importing envs needs neither library
    makers = {"GymnasiumEnv": _make_gym_env_class, "GymnasiumVectorEnv": _make_vector_env_class,
              "PettingZooEnv": _make_pettingzoo_class, "BraxEnv": _make_brax_class}
    if name in makers:
        cls = makers[name]()
        globals()[name] = cls
        return cls
    raise AttributeError(name)
