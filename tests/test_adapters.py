"""Gymnasium and PettingZoo views pass those libraries' own API checkers."""

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")  # in the [test] extra: CI always has it
pettingzoo = pytest.importorskip("pettingzoo")

from envs import adapters  # noqa: E402


def test_gymnasium_env_checker_kin():
    from gymnasium.utils.env_checker import check_env

    env = adapters.GymnasiumEnv("flock", 2, "PID", obs="kin")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    obs2, r, term, trunc, info = env.step(np.zeros((2, 3), np.float32))
    assert obs.shape == (2, 12) and np.isfinite(r) and not term and not trunc


def test_gymnasium_env_checker_camera():
    from gymnasium.utils.env_checker import check_env

    env = adapters.GymnasiumEnv("leader-follower", 2, "RPM")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2, 48, 64, 4) and obs.dtype == np.uint8 and env.observation_space.contains(obs)


def test_gymnasium_vector_env_steps_and_autoresets():
    venv = adapters.GymnasiumVectorEnv(3, "flock", 2, "PID", obs="kin")
    obs, _ = venv.reset(seed=0)
    assert venv.observation_space.contains(obs) and obs.shape == (3, 2, 12)
    total = np.zeros(3)
    for t in range(242):
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample() * 0)
        total += rew
    assert trunc.all() and not term.any()  # the 242nd step ends every episode by the time limit
    np.testing.assert_allclose(info["episode_return"], total, rtol=1e-4)
    assert venv.observation_space.contains(obs)


def test_pettingzoo_parallel_api_test():
    from pettingzoo.test import parallel_api_test

    env = adapters.PettingZooEnv("flock", 3, "PID", obs="kin")
    parallel_api_test(env, num_cycles=300)
    obs, infos = env.reset(seed=0)
    assert sorted(obs) == ["drone_0", "drone_1", "drone_2"]
