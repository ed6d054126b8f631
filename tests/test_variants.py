"""The variant registry: the built-ins, a user's own variant through the whole trainer, and the
messages for unknown, planned and clashing names."""

import dataclasses
import functools

import jax
import numpy as np
import pytest

from trvae_jax import config, model, variants
from trvae_jax.trainer import make_train, seed_keys


def test_builtins_and_their_observations():
    assert set(variants.names()) >= {"trvae", "vae", "ae", "pixels", "ma2cl", "mat", "truestate"}
    obs = {n: variants.get(n).observation for n in ("trvae", "vae", "ae", "pixels", "truestate")}
    assert obs == {"trvae": "rgbd", "vae": "rgbd", "ae": "rgbd", "pixels": "rgbd", "truestate": "kin"}
    with pytest.raises(KeyError, match="unknown variant 'sac'; known: .*trvae"):
        variants.get("sac")
    with pytest.raises(ValueError, match="observation must be one of"):
        variants.register("x", observation="lidar")


def test_a_registered_variant_trains_like_the_one_it_wraps():
    """A variant of one's own plugs in by name: here truestate with a larger entropy bonus, built
    through the registry; its chunk runs and differs from truestate only through that change."""

    def make_greedy(cfg, action_dim):
        return model.make_truestate(dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, ent_coef=0.5)), action_dim)

    variants.register("test_greedy", observation="kin")(make_greedy)
    with pytest.raises(ValueError, match="registered already"):
        variants.register("test_greedy", observation="kin")(functools.partial(make_greedy))
    small = dict(agents=2, total_steps=32, ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 1, "num_mini_batch": 1},
                 log={"iters_per_chunk": 1, "eval_every": 0, "eval_episodes": 1})
    out = {}
    for name in ("truestate", "test_greedy"):
        cfg = config.make_config("cpu-smoke", variant=name, **small)
        config.validate(cfg)
        tr = make_train(cfg)
        out[name] = jax.tree.map(np.asarray, tr.chunk(tr.init_seeds(seed_keys(cfg)))[1])
    # same params, same rollout: the policy loss of the first (only) minibatch is the same...
    assert out["test_greedy"]["policy_loss"] == pytest.approx(out["truestate"]["policy_loss"], abs=1e-6)
    # ... and the larger entropy coefficient shows in the total loss by exactly (0.5 - 0.01) * entropy
    d = out["test_greedy"]["total_loss"] - out["truestate"]["total_loss"]
    np.testing.assert_allclose(d, -(0.5 - 0.01) * out["truestate"]["entropy"], rtol=1e-5)


def test_the_networks_input_shapes_are_the_envs_observation():
    """model.H, W, C (what the image networks are built for) and KIN_DIM against the env's own spec."""
    import envs
    from envs.maqc.tasks import KIN_DIM

    for obs, field in (("rgbd", "pixels"), ("kin", "state")):
        spec = envs.MAQCEnv(envs.MAQCConfig(num_agents=3, obs=obs)).observation_spec()
        want = (model.H, model.W, model.C) if field == "pixels" else (KIN_DIM,)
        assert getattr(spec, field).shape == (3, *want)


@pytest.mark.parametrize("state_obs", ["kin", "full", "kin_rate"])
def test_truestate_nets_are_built_for_the_envs_state_vector(state_obs):
    """The actor's and critic's input widths (their input LayerNorm) are the env's state and
    global-state widths, for either ``env.state_obs``."""
    import envs

    cfg = config.make_config("paper", variant="truestate", agents=3, env={"state_obs": state_obs})
    spec = envs.MAQCEnv(config.env_config(cfg)).observation_spec()
    params = model.make_model(cfg, 3).init(jax.random.PRNGKey(0))
    assert params["actor"]["params"]["base"]["feature_norm"]["scale"].shape == spec.state.shape[1:]
    assert params["critic"]["params"]["base"]["feature_norm"]["scale"].shape == spec.global_state.shape[1:]


@pytest.mark.parametrize("variant", ["truestate", "trvae"])
def test_feature_norm_option_reaches_the_actor_and_the_critic(variant):
    """``ppo.feature_norm=False`` drops the input LayerNorm of both MLPs (the default keeps it)."""
    for norm in (True, False):
        cfg = config.make_config("cpu-smoke", variant=variant, agents=2, ppo={"feature_norm": norm})
        params = model.make_model(cfg, 3).init(jax.random.PRNGKey(0))
        for net in ("actor", "critic"):
            assert ("feature_norm" in params[net]["params"]["base"]) == norm, (variant, net, norm)
