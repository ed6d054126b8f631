"""Hostile input at the public API: each gets one message that names the problem (no traceback
from deep inside JAX, MuJoCo or Flax)."""

import numpy as np
import pytest

import envs
from trvae_jax import config


@pytest.mark.parametrize("kwargs, words", [
    (dict(solver_iterations=2.7), "solver_iterations must be an integer"),
    (dict(ls_iterations=0), "ls_iterations must be an integer >= 1"),
    (dict(physics="ODE"), "physics='ODE'"),
    (dict(obs_noise="agent", obs_noise_std=(1.0,)), "one sigma per agent"),
    (dict(compact_contacts="yes"), "compact_contacts must be true or false"),
    (dict(sub_batch_ratio=1), "sub_batch_ratio must be an integer >= 2, got 1"),
])
def test_env_construction(kwargs, words):
    with pytest.raises(ValueError, match=words):
        envs.make("flock", 2, "PID", **kwargs)


def test_env_step_takes_lists_and_names_a_wrong_shape():
    env = envs.make("flock", 2, "PID", obs="kin", backend="jax")
    s = env.reset(np.zeros(2, np.uint32))
    s = env.step(s, [[0.0, 0.0, 0.1], [0.0, 0.0, 0.1]])  # a Python list is an action too
    assert np.isfinite(np.asarray(s.drones.pos)).all()
    with pytest.raises(ValueError, match=r"expects \(2, 3\)"):
        env.step(s, [[0.0, 0.0, 0.1]])


@pytest.mark.parametrize("over, words", [
    (dict(log={"eval_every": -1}), "log.eval_every"), (dict(ppo={"gamma": 5.0}), "ppo.gamma"),
    (dict(ppo={"actor_lr": float("nan")}), "ppo.actor_lr"), (dict(repr={"beta2": -1.0}), "repr.beta2"),
    (dict(repr={"log_sigma_min": 3.0}), "log_sigma_min"), (dict(agents=-3), "agents must be"),
    (dict(precision="fp16"), "precision must be 'fp32' or 'bf16'"),
    (dict(seeds_learner="pmap"), "seeds_learner must be 'auto' or 'vmap' or 'loop'"),
    (dict(env={"contact_solve": "mjx"}), "does not use MJX: add --set env.backend=mjx"),
    (dict(seeds_learner="loop", num_seeds=2, devices=2, device_mode="members"), "one device at a time"),
    (dict(variant="trvae", env={"state_obs": "full"}), "env.state_obs='full'.*trvae"),
    (dict(ppo={"action_std_init": 0.5}), "ppo.action_std_init"), (dict(ppo={"action_std_init": -0.1}), "initial std"),
    (dict(ppo={"std_param": "softplus"}), "ppo.std_param must be 'sigmoid' or 'exp'"),
    (dict(ppo={"std_param": "exp", "action_std_init": -1.0}), r"std = exp\(rho\)"),
    (dict(variant="pixels", ppo={"feature_norm": False}), "ppo.feature_norm=False.*'pixels'"),
    (dict(variant="mat", ppo={"feature_norm": False}), "ppo.feature_norm=False.*'mat'"),
])
def test_config_values(over, words):
    with pytest.raises(config.ConfigError, match=words):
        config.validate(config.make_config("paper", **over))


def test_seeds_learner_auto_loops_unless_the_seeds_are_spread_over_devices():
    """'auto' (the default) runs the seeds' updates in turn, except in device_mode='members' on
    several devices, where the loop would serialise the devices: there it vmaps, and validates."""
    auto = config.make_config("paper", num_seeds=4)
    assert auto.seeds_learner == "auto" and auto.learner_loop
    assert config.make_config("paper", num_seeds=4, devices=2, device_mode="data").learner_loop
    spread = config.make_config("paper", num_seeds=4, devices=2, device_mode="members")
    assert not spread.learner_loop
    config.validate(spread)
    assert not config.make_config("paper", num_seeds=4, seeds_learner="vmap").learner_loop
    assert config.make_config("paper", num_seeds=4, devices=2, device_mode="members", seeds_learner="loop").learner_loop
