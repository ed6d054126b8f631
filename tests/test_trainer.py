"""Trainer: gradient routing (spec §7), one compile per chunk, determinism, bit-identical resume,
policy export, and the presets' hyperparameters against the paper table (spec §11)."""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trvae_jax import checkpoint, config
from trvae_jax.model import make_model
from trvae_jax.trainer import (
    REPR_GROUP,
    apply_grads,
    encoder_gradients,
    make_env,
    make_optimizer,
    make_train,
    minibatch_grads,
    optimizer_groups,
    optimizer_view,
    policy_lr_factor,
    seed_keys,
    update_keys,
)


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
    (dict(task="swarm"), "unknown task"), (dict(variant="sac"), "unknown variant"),
    (dict(agents=0), "agents must be"), (dict(ppo={"num_mini_batch": 3}), "do not divide"),
    (dict(ppo={"num_envs": 100000}), "rollout buffer needs"), (dict(action="XYZ"), "action layer"),
    (dict(env={"contact_solve": "dense"}), "contact_solve='dense'"), (dict(log={"eval_every": -1}), "log.eval_every"),
    (dict(log={"checkpoint_every": -3}), "log.checkpoint_every"),
    (dict(log={"keep_checkpoints": -1}), "log.keep_checkpoints"), (dict(log={"time_limit_s": -5.0}), "log.time_limit_s"),
    (dict(ma2cl={"tau": 2.0}), "ma2cl.tau"), (dict(ma2cl={"batch_pairs": 0}), "ma2cl.batch_pairs"), (dict(ppo={"gamma": 5.0}), "ppo.gamma"),
    (dict(ppo={"actor_lr": float("nan")}), "ppo.actor_lr"), (dict(env={"solver_iterations": 2.7}), "env: solver_iterations must be an integer"),
    (dict(env={"obs_noise_std": (5.0,)}), "obs_noise is 'none'"), (dict(env={"physics": "ODE"}), "env: physics='ODE'"),
    (dict(ppo={"critic_warmup_iters": -1}), "ppo.critic_warmup_iters must be an integer >= 0"),
    (dict(ppo={"policy_lr_warmup_iters": 1.5}), "ppo.policy_lr_warmup_iters must be an integer >= 0"),
    (dict(variant="mat", ppo={"critic_warmup_iters": 2}), "MAT's critic is part of its one transformer"),
    (dict(repr={"encoder_update": "sequential"}), "repr.encoder_update must be 'joint' or 'separate'"),
    (dict(flat_optimizer="yes"), "flat_optimizer must be true or false, got 'yes'"),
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

    names = ["policy_loss", "entropy", "value_loss"] + (["repr_loss"] if variant in ("trvae", "vae", "ae") else [])
    # one compiled program for all the gradients (eager, op by op, it takes longer than compiling)
    grads = jax.jit(lambda p: {n: jax.grad(lambda q, n=n: model.loss(q, phi_old, batch, key)[1][n])(p) for n in names})(params)
    grad_of = grads.__getitem__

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
            g_old = jax.jit(jax.grad(lambda q: model.loss(params, q, batch, key)[0]))(phi_old)
            assert _norms({"e": g_old})["e"] == 0.0
    if variant == "trvae":  # KL_old = 0 with zero gradient when phi_old = phi (first minibatch)
        m = jax.jit(lambda p: model.loss(p, p["encoder"], batch, key)[1])(params)
        assert float(m["posterior_loss"]) == pytest.approx(0.0, abs=1e-3)


def test_separate_encoder_update_steps_each_loss_through_its_own_adam():
    """repr.encoder_update='separate': the encoder's RL gradient (policy, entropy, value) and its
    representation gradient each pass their own clip + Adam, and the two updates add. Adam's first
    step from a fresh state is -lr c / (|c| + eps) per coordinate of the clipped gradient c: the
    encoder moves by that of g_rl plus that of g_repr (each clipped by its own norm), where the
    joint update moves it by that of g_rl + g_repr; the other groups step as in the joint update."""
    cfg = _tiny("trvae", repr={"encoder_update": "separate"})
    model = make_model(cfg, 3)
    groups = optimizer_groups(cfg, model)
    assert groups == model.groups + (REPR_GROUP,)
    params = model.init(jax.random.PRNGKey(1), 2)
    phi_old = jax.tree.map(lambda x: x * 1.05, params["encoder"])  # KL_old with a gradient
    batch, key = _batch("trvae"), jax.random.PRNGKey(2)
    opt = make_optimizer(cfg, groups)
    joint_opt = make_optimizer(cfg, model.groups)

    @jax.jit
    def run(params):
        grads, _ = minibatch_grads(model, groups, params, phi_old, batch, key)
        new, _ = apply_grads(opt, params, opt.init(optimizer_view(params, groups)), grads)
        joint_grads, _ = minibatch_grads(model, model.groups, params, phi_old, batch, key)
        joint, _ = apply_grads(joint_opt, params, joint_opt.init(params), joint_grads)
        # the parts, each from its own loss terms (model.loss's metrics), not from the split
        part = lambda names: jax.grad(lambda e: sum(  # noqa: E731
            c * model.loss({**params, "encoder": e}, phi_old, batch, key)[1][n] for n, c in names))(params["encoder"])
        g_rl = part([("policy_loss", 1.0), ("value_loss", cfg.ppo.value_coef)])
        g_repr = part([("repr_loss", 1.0)])
        return grads, new, joint, g_rl, g_repr

    grads, new, joint, g_rl, g_repr = run(params)
    leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)])  # noqa: E731
    np.testing.assert_allclose(leaves(grads["encoder"]), leaves(g_rl), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(leaves(grads[REPR_GROUP]), leaves(g_repr), rtol=1e-3, atol=1e-6)
    lr, eps, clip = cfg.repr.encoder_lr, cfg.ppo.adam_eps, cfg.ppo.max_grad_norm

    def first_adam_step(g):  # clip_by_global_norm over the encoder group, then Adam's first step
        c = g * min(1.0, clip / np.linalg.norm(g))
        return -lr * c / (np.abs(c) + eps)

    step, step_joint = (leaves(t["encoder"]) - leaves(params["encoder"]) for t in (new, joint))
    a, b = leaves(g_rl), leaves(g_repr)
    np.testing.assert_allclose(step, first_adam_step(a) + first_adam_step(b), rtol=2e-3, atol=lr * 1e-3)
    np.testing.assert_allclose(step_joint, first_adam_step(a + b), rtol=2e-3, atol=lr * 1e-3)
    assert np.abs(step - step_joint).max() > 0.5 * lr  # where the parts disagree the two updates differ
    for g in ("actor", "critic", "decoder"):  # the other groups: the joint update's step
        np.testing.assert_allclose(leaves(new[g]), leaves(joint[g]), rtol=1e-6, atol=1e-9)
    # a critic-first warm-up freezes the encoder through both of its chains
    warm = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, critic_warmup_iters=1))
    warm_opt = make_optimizer(warm, groups, model.export_groups)
    frozen, _ = jax.jit(lambda p, g: apply_grads(warm_opt, p, warm_opt.init(optimizer_view(p, groups)), g))(params, grads)
    np.testing.assert_array_equal(leaves(frozen["encoder"]), leaves(params["encoder"]))
    assert np.abs(leaves(frozen["critic"]) - leaves(params["critic"])).max() > 0


def test_flat_optimizer_steps_as_the_leafwise_one():
    """flat_optimizer: each group's clip, weight decay and Adam on its parameters as one vector.
    The first step is the closed form -lr c / (|c| + eps) of the group-clipped gradient c (with
    the decoder's decay added before Adam), and three steps match the leaf-by-leaf optimiser's;
    the state holds one vector per group and moment instead of one per leaf."""
    flat_cfg = _tiny("trvae", flat_optimizer=True)
    cfg = dataclasses.replace(flat_cfg, flat_optimizer=False)
    model = make_model(cfg, 3)
    params = model.init(jax.random.PRNGKey(1), 2)
    n = len(jax.tree.leaves(params))

    def noise(i, scale):
        return jax.tree.unflatten(jax.tree.structure(params), [
            jax.random.normal(k, x.shape) * scale for k, x in zip(jax.random.split(jax.random.PRNGKey(2 + i), n),
                                                                  jax.tree.leaves(params))])

    # first: entries near Adam's eps and one spike of 10 per group, so that the clip's factor (and the
    # decoder's decay) shape the step; then a large (clipped) and a small gradient
    spiky = jax.tree.map(lambda x: x.at[(0,) * x.ndim].set(10.0), noise(0, 3e-6))
    grads = [spiky, noise(1, 0.3), noise(2, 0.001)]
    leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)])  # noqa: E731
    out = {}
    for name, c in (("leafwise", cfg), ("flat", flat_cfg)):
        opt = make_optimizer(c, model.groups)
        step = jax.jit(lambda p, s, g, opt=opt: apply_grads(opt, p, s, g))  # one compile for the 3 steps
        p, state = params, opt.init(params)
        after_each = []
        for g in grads:
            p, state = step(p, state, g)
            after_each.append(p)
        out[name] = (after_each, state)
    for a, b in zip(out["leafwise"][0], out["flat"][0]):  # within 2 float32 spacings of weights below 2
        np.testing.assert_allclose(leaves(b), leaves(a), rtol=0, atol=2.5e-7)
    lrs = {"actor": cfg.ppo.actor_lr, "critic": cfg.ppo.critic_lr, "encoder": cfg.repr.encoder_lr,
           "decoder": cfg.repr.decoder_lr}
    clip, eps, wd = cfg.ppo.max_grad_norm, cfg.ppo.adam_eps, cfg.repr.decoder_weight_decay
    first = out["flat"][0][0]
    for group in model.groups:
        g, w = leaves(grads[0][group]), leaves(params[group])
        c = g * min(1.0, clip / np.linalg.norm(g))
        if group == "decoder":
            c = c + wd * w
        want = -lrs[group] * c / (np.abs(c) + eps)
        assert np.median(np.abs(want)) < 0.5 * lrs[group]  # the clip's factor matters, not only c's sign
        np.testing.assert_allclose(leaves(first[group]), w + want, rtol=0, atol=2.5e-7)
    n_leaves = lambda s: len(jax.tree.leaves(s))  # noqa: E731
    assert n_leaves(out["flat"][1]) < n_leaves(out["leafwise"][1])
    flat_mu = [x for x in jax.tree.leaves(out["flat"][1]) if x.ndim == 1 and x.size > 1000]
    assert len(flat_mu) == 2 * len(model.groups)  # mu and nu, one vector each per group


def test_separate_encoder_update_needs_an_encoder():
    cfg = _tiny("pixels", repr={"encoder_update": "separate"})
    with pytest.raises(config.ConfigError, match="variant 'pixels' has no encoder"):
        optimizer_groups(cfg, make_model(cfg, 3))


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


@pytest.fixture(scope="module")
def trvae_trainer():
    """TRVAE, 2 seeds vmapped, one iteration per chunk (the anchor refresh is visible per chunk)."""
    cfg = _tiny("trvae", num_seeds=2, ppo={"num_envs": 2, "num_steps": 4, "ppo_epoch": 1, "num_mini_batch": 1},
                log={"iters_per_chunk": 1, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1})
    return cfg, make_train(cfg)


@pytest.mark.parametrize("which", ["tiny_trainer", "trvae_trainer"])
def test_save_resume_next_chunk_is_bit_identical(which, request, tmp_path):
    cfg, tr = request.getfixturevalue(which)
    r = tr.chunk(tr.init_seeds(seed_keys(cfg)))[0]
    checkpoint.save(str(tmp_path), r, cfg)
    straight, m_straight = tr.chunk(_copy(r))
    path = checkpoint.latest(str(tmp_path))
    restored, meta = checkpoint.restore(path, r, cfg)
    assert meta["iteration"] == cfg.log.iters_per_chunk
    resumed, m_resumed = tr.chunk(restored)
    chex.assert_trees_all_equal(straight, resumed)
    chex.assert_trees_all_equal(m_straight, m_resumed)
    assert tr.chunk._cache_size() == 1


@pytest.mark.slow  # seeds_learner='loop' (what 'auto' picks on one device): two programs of its own, 70-130 s cold
def test_seeds_learner_loop_trains_each_seed_as_it_trains_alone():
    """``seeds_learner='loop'``: in a 2-seed program each seed's update runs unbatched, the same
    operations as the seed trained alone (a program of its own), so on the CPU its parameters after
    a chunk equal the lone seed's bit for bit. Vmapped, the grouped convolutions round differently
    (2e-7 to 1e-6 apart here), which this test tells apart."""
    small = dict(ppo={"num_envs": 2, "num_steps": 4, "ppo_epoch": 1, "num_mini_batch": 2},
                 log={"iters_per_chunk": 1, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1})
    cfg = _tiny("pixels", num_seeds=2, seeds_learner="loop", **small)
    tr = make_train(cfg)
    both = tr.chunk(tr.init_seeds(seed_keys(cfg)))[0].train.params
    one_tr = make_train(_tiny("pixels", **small))  # one seed's program; the seed is only its keys
    for s in (0, 1):
        alone = one_tr.chunk(one_tr.init_seeds(seed_keys(_tiny("pixels", seed=s, **small))))[0].train.params
        chex.assert_trees_all_equal(jax.tree.map(lambda x: x[s], both), jax.tree.map(lambda x: x[0], alone))


def test_trust_region_anchor_is_the_encoder_at_the_iteration_start(trvae_trainer):
    """Spec §1.1: phi_old is refreshed to phi at the start of every iteration; seeds stay distinct."""
    cfg, tr = trvae_trainer
    r0 = tr.init_seeds(seed_keys(cfg))
    enc0 = _copy(r0.train.params["encoder"])
    r1, m1 = tr.chunk(r0)
    chex.assert_trees_all_equal(r1.train.phi_old, enc0)  # anchor of iteration 1: the initial encoder
    enc1 = _copy(r1.train.params["encoder"])
    r2, m2 = tr.chunk(r1)
    chex.assert_trees_all_equal(r2.train.phi_old, enc1)  # anchor of iteration 2: the encoder after 1
    moved = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), r2.train.params["encoder"], enc1)
    assert max(jax.tree.leaves(moved)) > 0  # the update moved phi away from its anchor ...
    drift = np.asarray(m2["posterior_drift"])[:, 0]
    assert (drift > 0).all() and np.isfinite(drift).all()  # ... which the drift metric sees, per seed
    w = np.asarray(jax.tree.leaves(r2.train.params["encoder"])[0])
    assert not np.array_equal(w[0], w[1])  # two seeds, two different encoders


def test_checkpoint_errors(tiny_trainer, tmp_path):
    cfg, tr = tiny_trainer
    r = tr.init_seeds(seed_keys(cfg))
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.restore(str(tmp_path / "checkpoints" / "7"), r, cfg)
    path = checkpoint.save(str(tmp_path), r, cfg)
    other = _tiny(ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 3, "num_mini_batch": 2})
    with pytest.raises(checkpoint.CheckpointError, match="ppo.ppo_epoch: 2 in the checkpoint, 3 now(.|\n)*--set NAME=VALUE"):
        checkpoint.restore(path, r, other)
    checkpoint.restore(path, r, dataclasses.replace(cfg, seeds_learner="loop"))  # a layout, not another training
    for f in sorted((tmp_path / "checkpoints" / "0").rglob("*")):  # corrupt every data file
        if f.is_file() and f.stat().st_size > 0:
            f.write_bytes(b"\x00garbage" * 4)
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        checkpoint.restore(path, r, cfg)


def test_checkpoint_of_older_code_reads_new_fields_as_their_defaults(tiny_trainer, tmp_path):
    """A checkpoint whose config predates a field (here ``precision``) resumes when the field is at
    its default now, and is refused with the field named when it is not."""
    import json
    import pathlib

    cfg, tr = tiny_trainer
    r = tr.init_seeds(seed_keys(cfg))
    path = checkpoint.save(str(tmp_path), r, cfg)
    meta_file = pathlib.Path(path + ".json")
    meta = json.loads(meta_file.read_text())
    del meta["config"]["precision"]
    meta_file.write_text(json.dumps(meta))
    checkpoint.restore(path, r, cfg)
    with pytest.raises(checkpoint.CheckpointError, match="precision: 'fp32' in the checkpoint, 'bf16' now"):
        checkpoint.restore(path, r, dataclasses.replace(cfg, precision="bf16"))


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
    with pytest.raises(ValueError, match=r"state of shape \(2, 12\)"):  # a 3-agent observation for 2 agents
        act(np.zeros((3, 12), np.float32))
    (tmp_path / "policy" / "params.msgpack").write_bytes(b"broken")
    with pytest.raises(checkpoint.CheckpointError, match="missing or corrupt"):
        checkpoint.load_policy(str(tmp_path))


def test_set_reaches_every_field_typed_and_unknown_names_are_refused():
    """--set NAME=VALUE: typed by the field, nested config included, close names suggested."""
    over = config.parse_sets(["ppo.actor_lr=1e-3", "repr.beta2=1e-5", "env.reset_controller=true",
                              "env.obs_noise=agent", "env.obs_noise_std=10,5", "env.landmarks=none", "seed=3",
                              "log.eval_every=0"])
    cfg = config.make_config("cpu-smoke", agents=2, **over)
    assert (cfg.ppo.actor_lr, cfg.repr.beta2, cfg.seed, cfg.log.eval_every) == (1e-3, 1e-5, 3, 0)
    assert cfg.env.reset_controller is True and cfg.env.landmarks is None and cfg.env.obs_noise_std == (10.0, 5.0)
    env_cfg = config.env_config(cfg)  # what the trainer builds the env from
    assert (env_cfg.reset_controller, env_cfg.obs_noise, env_cfg.num_agents, env_cfg.obs) == (True, "agent", 2, "rgbd")
    config.validate(cfg)
    with pytest.raises(config.ConfigError, match="ppo.actor_lr"):
        config.parse_sets(["ppo.actorlr=1"])
    with pytest.raises(config.ConfigError, match="expected true or false"):
        config.parse_sets(["env.reset_controller=maybe"])
    with pytest.raises(config.ConfigError, match="expected a number"):
        config.parse_sets(["repr.beta1=small"])
    with pytest.raises(config.ConfigError, match="NAME=VALUE"):
        config.parse_sets(["beta1"])
    # every field of the env's own options is reachable, under env.
    import dataclasses

    from envs.maqc.options import EnvOptions
    assert {f"env.{f.name}" for f in dataclasses.fields(EnvOptions)} <= set(config.field_names())
    # the benches' env options: the same typing, without the env. prefix, ready for envs.make
    opts = config.parse_env_options(["backend=jax_contacts", " sleeping_landmarks=true", "solver_iterations=3", ""])
    assert opts == {"backend": "jax_contacts", "sleeping_landmarks": True, "solver_iterations": 3}
    import envs
    assert envs.make("flock", 2, "PID", **opts).cfg.sleeping_landmarks is True
    with pytest.raises(config.ConfigError, match="env.sleeping_landmarks"):
        config.parse_env_options(["sleeping_landmark=true"])
    with pytest.raises(config.ConfigError, match="'backend' is not NAME=VALUE"):
        config.parse_env_options(["backend"])


def test_old_flat_configs_still_load():
    """config.json written before the env options were nested: the flat fields land in env."""
    d = config.to_dict(config.make_config("paper"))
    env = d.pop("env")
    d.update(render_every=1, obs_noise=env["obs_noise"], contact_solve="mjx")
    cfg = config.from_dict(d)
    assert (cfg.env.render_every, cfg.env.contact_solve, cfg.env.solver_iterations) == (1, "mjx", 2)


def test_update_keys_are_all_distinct():
    """No key seeds both an epoch's permutation and a minibatch's loss noise (nor two of either)."""
    perm, loss = update_keys(jax.random.PRNGKey(7), 5, 4)
    rows = np.concatenate([np.asarray(jax.random.key_data(perm)).reshape(5, -1),
                           np.asarray(jax.random.key_data(loss)).reshape(20, -1)])
    assert len({tuple(r) for r in rows}) == 25


# slow: the encoder-gradient diagnostic against per-term gradients (about 50 s), a metric, not the update
@pytest.mark.slow
def test_encoder_gradient_shares_match_per_term_gradients():
    """Each term's encoder-gradient norm equals jax.grad of that term alone (an independent path)."""
    cfg = _tiny("trvae")
    model = make_model(cfg, 3)
    params = model.init(jax.random.PRNGKey(1), 2)
    phi_old = jax.tree.map(lambda x: x * 1.05, params["encoder"])  # KL_old with a gradient
    batch, key = _batch("trvae"), jax.random.PRNGKey(2)
    got = encoder_gradients(model, params, phi_old, batch, key)
    weights = {"policy": ("policy_loss", 1.0), "value": ("value_loss", cfg.ppo.value_coef), "recon": ("recon", 1.0),
               "kl_prior": ("kl_prior", cfg.repr.beta1), "kl_old": ("posterior_loss", cfg.repr.beta2)}
    norms = {}
    for term, (metric, w) in weights.items():
        g = jax.grad(lambda e: w * model.loss({**params, "encoder": e}, phi_old, batch, key)[1][metric])(params["encoder"])
        norms[term] = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(g))))
    assert set(k.split("/")[1] for k in got) == set(weights)
    for term, n in norms.items():
        assert float(got[f"encoder_grad/{term}"]) == pytest.approx(n, rel=1e-4), term
        assert float(got[f"encoder_grad_share/{term}"]) == pytest.approx(n / sum(norms.values()), rel=1e-4), term


def test_deterministic_episodes_are_one_episode():
    """Why evaluation runs one episode without observation noise: three come out identical."""
    from trvae_jax.evaluate import distinct_episodes, episode_returns

    cfg = _tiny("truestate")
    model, env = make_model(cfg, 3), make_env(cfg, auto_reset=False)
    params = model.init(jax.random.PRNGKey(0), 2)
    act = lambda obs, k: model.act(params, obs, k, deterministic=True)[0]  # noqa: E731
    ret = np.asarray(jax.jit(lambda key: episode_returns(act, env, key, 3))(jax.random.PRNGKey(1))[0])
    assert distinct_episodes(env, 10) == 1 and ret[0] == ret[1] == ret[2] and np.isfinite(ret).all()
    noisy = make_env(_tiny("pixels", env={"obs_noise": "shared"}), auto_reset=False)
    assert distinct_episodes(noisy, 10) == 10


def test_evaluation_returns_each_agents_term_by_its_closed_form():
    """The evaluation gives each drone's return beside the team's: the leader's is
    -sum_t |(0, 0, 1) - p_0|^2 and follower i's -sum_t (z_{i-1} - z_i)^2 (Flock, spec section 8),
    over the steps before the episode ends, from the episode's positions in NumPy; the trainer's
    evaluation hands them on, leader first."""
    from trvae_jax.evaluate import episode_returns

    cfg = _tiny("truestate", agents=3)
    tr = make_train(cfg)
    params = tr.init_seeds(seed_keys(cfg)).train.params
    keys = jax.random.split(jax.random.PRNGKey(5), 1)
    p0 = jax.tree.map(lambda x: x[0], params)
    act = lambda obs, k: tr.model.act(p0, obs, k, deterministic=True)[0]  # noqa: E731
    env = make_env(cfg, auto_reset=False)
    record = lambda s: (s.drones.pos, s.done)  # noqa: E731
    team, agents, (pos, done) = jax.jit(lambda k: episode_returns(act, env, k, 1, record=record))(keys[0])
    agents = np.asarray(agents, np.float64)[0]
    pos, done = np.asarray(pos, np.float64)[:, 0], np.asarray(done)[:, 0]  # [T, N, 3], [T]
    counted = np.concatenate([[True], ~np.cumsum(done)[:-1].astype(bool)])  # up to the first done
    leader = -np.sum(((np.array([0.0, 0.0, 1.0]) - pos[counted, 0]) ** 2).sum(-1))
    followers = [-np.sum((pos[counted, i - 1, 2] - pos[counted, i, 2]) ** 2) for i in (1, 2)]
    np.testing.assert_allclose(agents, [leader, *followers], rtol=1e-5, atol=1e-7)
    assert float(team[0]) == pytest.approx(agents.sum(), rel=1e-5)
    assert leader < -1.0  # the untrained policy is far from the leader's target: the terms are not all zero

    tr_team, tr_agents = (np.asarray(x, np.float64) for x in tr.evaluate(params, keys))  # [seeds, episodes(, N)]
    assert tr_team.shape == (1, 1) and tr_agents.shape == (1, 1, 3)
    # another program (vmapped over seeds): the same episode to rounding; the followers' terms of
    # a hovering swarm are differences of nearly equal heights, so only the leader's compares
    assert tr_agents[0, 0, 0] == pytest.approx(leader, rel=1e-4)
    assert tr_team[0, 0] == pytest.approx(tr_agents[0, 0].sum(), rel=1e-5)


@pytest.mark.parametrize("variant, repr_over", [("truestate", {}),
                                               pytest.param("trvae", {"rl_latent": "mean"}, marks=pytest.mark.slow)])
def test_ppo_ratio_is_one_on_the_first_minibatch(variant, repr_over):
    """Spec §15: the update's first minibatch sees the rollout's own policy, so the ratio is 1, no
    sample is clipped and the surrogate is -mean(A_hat) = 0 (normalised advantages)."""
    cfg = _tiny(variant, ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 1, "num_mini_batch": 1}, repr=repr_over)
    tr = make_train(cfg)
    _, m = tr.chunk(tr.init_seeds(seed_keys(cfg)))
    ratio, clip, kl, pi = (np.asarray(m[k])[0, 0] for k in ("ratio", "clip_frac", "approx_kl", "policy_loss"))
    assert abs(ratio - 1.0) < 1e-5 and clip == 0.0 and abs(kl) < 1e-8 and abs(pi) < 1e-5
    if variant == "trvae":  # the same encoder as the anchor, whose posterior each minibatch reads
        assert np.asarray(m["posterior_loss"])[0, 0] < 1e-3  # a misaligned anchor: hundreds


def test_the_anchor_posterior_in_the_batch_gives_the_loss_of_phi_old():
    """The trainer encodes the rollout with phi_old once per update and hands each minibatch its
    share (``batch["posterior_old"]``); the loss then equals the one that encodes with phi_old
    itself, term by term (an encoder 1 % off the current one, so that the trust-region KL is not 0)."""
    cfg = _tiny("trvae")
    model = make_model(cfg, 3)
    params = model.init(jax.random.PRNGKey(0), 2)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(1), 3)
    phi_old = jax.tree.map(lambda x: x * (1 + 0.01 * jax.random.normal(k1, x.shape)), params["encoder"])
    px = jax.random.randint(k2, (5, 2, 48, 64, 4), 0, 256).astype(jnp.uint8)
    batch = {"pixels": px, "action": jnp.zeros((5, 2, 3)), "log_prob": jnp.zeros((5, 2)), "advantage": jnp.ones(5),
             "value": jnp.zeros(5), "target": jnp.zeros(5)}
    mu, ls = model.posterior(phi_old, px.reshape((-1,) + px.shape[2:]))
    given = dict(batch, posterior_old=(mu.reshape(5, 2, -1), ls.reshape(5, 2, -1)))
    want = jax.jit(model.loss)(params, phi_old, batch, k3)[1]
    got = jax.jit(model.loss)(params, None, given, k3)[1]
    assert float(want["posterior_loss"]) > 1.0
    for name in ("posterior_loss", "recon", "kl_prior", "policy_loss", "value_loss"):
        np.testing.assert_allclose(float(got[name]), float(want[name]), rtol=1e-6, err_msg=name)


def test_a_second_trace_of_the_chunk_is_an_error():
    """chex.assert_max_traces: feeding the compiled chunk another shape would recompile: refused."""
    cfg = _tiny()
    tr = make_train(cfg)
    r = tr.init_seeds(seed_keys(cfg))
    r, _ = tr.chunk(r)
    fewer_envs = r.replace(env=jax.tree.map(lambda x: x[:, :1], r.env))
    with pytest.raises(AssertionError, match="traced > 1 times"):
        tr.chunk(fewer_envs)


def test_policy_lr_factor_is_the_warmup_schedule():
    """Closed form, 2 epochs x 2 minibatches = 4 updates per iteration: 2 iterations at 0, then
    k/4 on the ramp's k-th update, then 1; without a ramp, 0 then 1."""
    cfg = _tiny(ppo={"ppo_epoch": 2, "num_mini_batch": 2, "critic_warmup_iters": 2, "policy_lr_warmup_iters": 1})
    got = np.asarray(policy_lr_factor(cfg, jnp.arange(16)))
    np.testing.assert_allclose(got, [0] * 8 + [0.25, 0.5, 0.75, 1.0] + [1.0] * 4)
    cfg = _tiny(ppo={"ppo_epoch": 2, "num_mini_batch": 2, "critic_warmup_iters": 2})
    np.testing.assert_array_equal(np.asarray(policy_lr_factor(cfg, jnp.arange(12))), [0] * 8 + [1] * 4)


def test_critic_warmup_freezes_the_policy_and_only_it():
    """During ``ppo.critic_warmup_iters`` the actor stays bit-identical while the critic learns;
    the next iteration moves the actor."""
    cfg = _tiny(ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 2, "num_mini_batch": 2, "critic_warmup_iters": 2})
    tr = make_train(cfg)
    r0 = tr.init_seeds(seed_keys(cfg))
    actor0, critic0 = _copy(r0.train.params["actor"]), _copy(r0.train.params["critic"])
    r1, _ = tr.chunk(r0)  # iterations 1-2: the warm-up
    for a, b in zip(jax.tree.leaves(r1.train.params["actor"]), jax.tree.leaves(actor0)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(r1.train.params["critic"]), jax.tree.leaves(critic0)))
    r2, _ = tr.chunk(r1)  # iterations 3-4: the actor learns
    assert any(not np.array_equal(np.asarray(a), np.asarray(b))
               for a, b in zip(jax.tree.leaves(r2.train.params["actor"]), jax.tree.leaves(actor0)))
