"""Trainer: gradient routing (spec §7), one compile per chunk, determinism, bit-identical resume,
policy export, and the presets' hyperparameters against the paper table (spec §11)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trvae_jax import checkpoint, config
from trvae_jax.model import make_model
from trvae_jax.trainer import make_train, seed_keys


def _tiny(variant="truestate", **kw):
    over = dict(variant=variant, agents=2, total_steps=64,
                ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 2, "num_mini_batch": 2},
                log={"iters_per_chunk": 2, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1})
    over.update(kw)
    return config.make_config("cpu-smoke", **over)


def test_paper_preset_is_the_spec_table():
    c = config.make_config("paper")
    p, r = c.ppo, c.repr
    assert (c.variant, c.agents, c.action, c.budget) == ("trvae", 4, "PID", 2_000_000)
    assert (p.num_envs, p.num_steps, p.ppo_epoch, p.num_mini_batch, p.minibatch_pairs) == (20, 200, 5, 4, 1000)
    assert (p.gamma, p.gae_lambda, p.clip_eps, p.ent_coef, p.value_coef, p.huber_delta) == (0.99, 0.95, 0.2, 0.01, 1.0, 10.0)
    assert (p.actor_lr, p.critic_lr, r.encoder_lr, r.decoder_lr, p.adam_eps, p.max_grad_norm) == (5e-4, 5e-3, 5e-4, 5e-4, 1e-6, 0.5)
    assert (r.beta1, r.beta2, r.ae_lambda, r.decoder_weight_decay, r.latent_dim) == (1e-7, 1e-6, 1e-6, 1e-7, 64)
    assert (r.log_sigma_min, r.log_sigma_max, r.rl_latent, r.recon_target) == (-10.0, 2.0, "sample", "sac_ae_5bit")
    assert c.num_iterations == 500 and config.make_config("paper", task="leader_follower").num_iterations == 250


@pytest.mark.parametrize("bad, match", [
    (dict(task="swarm"), "unknown task"), (dict(variant="sac"), "unknown variant"), (dict(variant="ma2cl"), "not implemented"),
    (dict(agents=0), "agents must be"), (dict(ppo={"num_mini_batch": 3}), "do not divide"),
    (dict(ppo={"num_envs": 100000}), "rollout buffer needs"), (dict(action="XYZ"), "action layer"),
    (dict(contact_solve="dense"), "contact_solve='dense'"),
])
def test_validate_names_the_problem(bad, match):
    with pytest.raises(config.ConfigError, match=match):
        config.validate(config.make_config("paper", **bad))
    with pytest.raises(config.ConfigError, match="unknown preset"):
        config.make_config("fast")


def _batch(variant, m=2, n=2, a=3, seed=0):
    rng = np.random.default_rng(seed)
    b = dict(action=rng.normal(size=(m, n, a)).astype(np.float32), log_prob=rng.normal(size=(m, n)).astype(np.float32) - 3,
             value=rng.normal(size=(m,)).astype(np.float32), target=rng.normal(size=(m,)).astype(np.float32),
             advantage=rng.normal(size=(m,)).astype(np.float32))
    if variant == "truestate":
        b["state"] = rng.normal(size=(m, n, 12)).astype(np.float32)
        b["global_state"] = np.broadcast_to(b["state"].reshape(m, 1, -1), (m, n, 12 * n)).copy()
    else:
        b["pixels"] = rng.integers(0, 256, size=(m, n, 48, 64, 4), dtype=np.uint8)
    return jax.tree.map(jnp.asarray, b)


def _norms(tree):
    return {g: float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(v))) for g, v in tree.items()}


def _std_norm(actor_grads):
    return float(sum(jnp.sum(jnp.abs(x)) for p, x in jax.tree_util.tree_leaves_with_path(actor_grads) if "std" in jax.tree_util.keystr(p)))


@pytest.mark.parametrize("variant", ["trvae", "vae", "ae", "pixels", "truestate"])
def test_gradient_routing(variant):
    """Spec §7: which loss reaches which parameter group; phi_old never gets a gradient."""
    # clip_eps large: no clipped branch, so every path that can carry a gradient does
    cfg = _tiny(variant, ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 2, "num_mini_batch": 2, "clip_eps": 100.0})
    model = make_model(cfg, 3)
    params = model.init(jax.random.PRNGKey(1), 2)
    # perturb phi_old away from phi so KL_old has a gradient
    phi_old = jax.tree.map(lambda x: x * 1.05, params["encoder"]) if "encoder" in params else None
    batch = _batch(variant)
    key = jax.random.PRNGKey(2)

    def grad_of(metric):
        return jax.grad(lambda p: model.loss(p, phi_old, batch, key)[1][metric])(params)

    pi, ent, v = _norms(grad_of("policy_loss")), grad_of("entropy"), _norms(grad_of("value_loss"))
    # entropy reaches only the std parameter
    e = _norms(ent)
    assert all(e[g] == 0 for g in e if g != "actor")
    assert e["actor"] == pytest.approx(_std_norm(ent["actor"])) and e["actor"] > 0
    assert pi["actor"] > 0 and pi["critic"] == 0
    assert v["critic"] > 0 and v["actor"] == 0
    if variant in ("trvae", "vae", "ae"):
        rep = _norms(grad_of("repr_loss"))
        assert pi["encoder"] > 0 and v["encoder"] > 0 and pi["decoder"] == 0 and v["decoder"] == 0
        assert rep["encoder"] > 0 and rep["decoder"] > 0 and rep["actor"] == 0 and rep["critic"] == 0
        if variant != "ae":
            g_old = jax.grad(lambda q: model.loss(params, q, batch, key)[0])(phi_old)
            assert _norms({"e": g_old})["e"] == 0.0
    if variant == "trvae":  # KL_old = 0 with zero gradient when phi_old = phi (first minibatch)
        m = model.loss(params, params["encoder"], batch, key)[1]
        assert float(m["posterior_loss"]) == pytest.approx(0.0, abs=1e-3)


@pytest.fixture(scope="module")
def tiny_trainer():
    cfg = _tiny()
    return cfg, make_train(cfg)


def _copy(tree):
    return jax.tree.map(lambda x: jnp.array(x, copy=True), tree)


def test_chunk_compiles_once_and_runs_are_deterministic(tiny_trainer):
    cfg, tr = tiny_trainer
    r = tr.init_seeds(seed_keys(cfg))
    r1, m1 = tr.chunk(_copy(r))
    r2, m2 = tr.chunk(r1)
    assert tr.chunk._cache_size() == 1
    again, m1b = tr.chunk(_copy(tr.init_seeds(seed_keys(cfg))))
    for k in m1:
        np.testing.assert_array_equal(np.asarray(m1[k]), np.asarray(m1b[k]), err_msg=k)
    assert int(r2.iteration[0]) == 4 and int(r2.env_steps[0]) == 4 * 16
    assert np.isfinite(np.asarray(m2["value_loss"])).all()


def test_save_resume_next_chunk_is_bit_identical(tiny_trainer, tmp_path):
    cfg, tr = tiny_trainer
    r = tr.chunk(tr.init_seeds(seed_keys(cfg)))[0]
    checkpoint.save(str(tmp_path), r, cfg)
    straight, m_straight = tr.chunk(_copy(r))
    path = checkpoint.latest(str(tmp_path))
    restored, meta = checkpoint.restore(path, r, cfg)
    assert meta["iteration"] == 2
    resumed, m_resumed = tr.chunk(restored)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for k in m_straight:
        np.testing.assert_array_equal(np.asarray(m_straight[k]), np.asarray(m_resumed[k]), err_msg=k)


def test_checkpoint_errors(tiny_trainer, tmp_path):
    cfg, tr = tiny_trainer
    r = tr.init_seeds(seed_keys(cfg))
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.restore(str(tmp_path / "checkpoints" / "7"), r, cfg)
    path = checkpoint.save(str(tmp_path), r, cfg)
    other = _tiny(ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 3, "num_mini_batch": 2})
    with pytest.raises(checkpoint.CheckpointError, match="ppo.ppo_epoch: 2 in the checkpoint, 3 now"):
        checkpoint.restore(path, r, other)
    for f in sorted((tmp_path / "checkpoints" / "0").rglob("*")):  # corrupt every data file
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"\x00garbage" * 4)
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.restore(path, r, cfg)


def test_policy_export_acts_like_the_trainer(tiny_trainer, tmp_path):
    cfg, tr = tiny_trainer
    r = tr.chunk(tr.init_seeds(seed_keys(cfg)))[0]
    checkpoint.export_policy(str(tmp_path), r.train.params, cfg, tr.env.action_size)
    act = checkpoint.load_policy(str(tmp_path))
    obs = jax.tree.map(lambda x: x[0], r.env.obs)  # seed 0, [E, N, ...]
    params0 = jax.tree.map(lambda x: x[0], r.train.params)
    want, _, _ = tr.model.act(params0, obs, jax.random.PRNGKey(0), deterministic=True)
    np.testing.assert_allclose(np.asarray(act(obs)), np.asarray(want), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(act(obs.state[0])), np.asarray(want[0]), rtol=1e-6, atol=1e-6)
    sampled = act(obs, jax.random.PRNGKey(3))
    assert not np.allclose(np.asarray(sampled), np.asarray(want))
    (tmp_path / "policy" / "params.msgpack").write_bytes(b"broken")
    with pytest.raises(checkpoint.CheckpointError, match="missing or corrupt"):
        checkpoint.load_policy(str(tmp_path))


def test_train_config_env_defaults_are_the_envs_own():
    """config.py stays free of the MJX import, so it repeats these env defaults: keep them equal."""
    from envs.maqc.env import CONTACT_SOLVES, MAQCConfig

    cfg, env_cfg = config.TrainConfig(), MAQCConfig()
    for name in ("render_every", "solver_iterations", "ls_iterations", "obs_noise", "contact_solve"):
        assert getattr(cfg, name) == getattr(env_cfg, name), name
    assert tuple(cfg.obs_noise_std) == tuple(env_cfg.obs_noise_std)
    assert config.CONTACT_SOLVES == CONTACT_SOLVES
