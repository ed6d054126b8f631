"""MA2CL's auxiliary task (spec §10.1) against its formulas: the CURL loss in NumPy, the mask, the
pair sampling, the EMA, the positional embedding; and where its gradients go."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trvae_jax import config, ma2cl, mat
from trvae_jax.model import make_model


def test_curl_loss_matches_numpy_cross_entropy_of_bilinear_logits():
    rng = np.random.default_rng(0)
    b, n, d = 5, 3, 4
    a, w, g = rng.normal(size=(b, d)), rng.uniform(size=(d, d)), rng.normal(size=(b * n, d))
    labels = np.array([0 * n + 2, 1 * n + 0, 2 * n + 1, 3 * n + 1, 4 * n + 2])
    logits = np.array([[a[i] @ w @ g[j] for j in range(b * n)] for i in range(b)])
    logits -= logits.max(axis=1, keepdims=True)
    ce = [-(logits[i, labels[i]] - math.log(np.exp(logits[i]).sum())) for i in range(b)]
    acc = np.mean(logits.argmax(axis=1) == labels)
    loss, got_acc = ma2cl.curl_loss(jnp.asarray(a, jnp.float32), jnp.asarray(w, jnp.float32),
                                    jnp.asarray(g, jnp.float32), jnp.asarray(labels))
    assert float(loss) == pytest.approx(np.mean(ce), rel=1e-5)
    assert float(got_acc) == pytest.approx(acc)
    weight = np.array([1, 0, 1, 0, 1], bool)  # weighted-out anchors do not count
    wl, _ = ma2cl.curl_loss(jnp.asarray(a, jnp.float32), jnp.asarray(w, jnp.float32), jnp.asarray(g, jnp.float32),
                            jnp.asarray(labels), jnp.asarray(weight))
    assert float(wl) == pytest.approx(np.mean(np.asarray(ce)[weight]), rel=1e-5)


def test_positional_embedding_is_the_sin_cos_formula():
    pe = np.asarray(ma2cl.positional_embedding(7, 64))
    for p in range(7):
        for i in range(32):
            w = 10000.0 ** (-2 * i / 64)
            assert pe[p, 2 * i] == pytest.approx(math.sin(p * w), abs=1e-6)
            assert pe[p, 2 * i + 1] == pytest.approx(math.cos(p * w), abs=1e-6)


def test_mask_last_replaces_only_the_masked_agents_t_plus_1_data():
    b, n, a = 64, 4, 3
    ks = jax.random.split(jax.random.PRNGKey(1), 5)
    obs_t, obs_t1 = (jax.random.randint(k, (b, n, 2, 3, 4), 0, 255).astype(jnp.uint8) for k in ks[:2])
    act_t, act_t1 = (jax.random.normal(k, (b, n, a)) for k in ks[2:4])
    obs, act, k, labels = ma2cl.mask_last(ks[4], obs_t, obs_t1, act_t, act_t1)
    obs, act, k, labels = map(np.asarray, (obs, act, k, labels))
    assert set(k.tolist()) == set(range(n))  # every agent gets masked somewhere in 64 pairs
    for i in range(b):
        for j in range(n):
            src_o, src_a = (obs_t, act_t) if j == k[i] else (obs_t1, act_t1)
            np.testing.assert_array_equal(obs[i, j], np.asarray(src_o)[i, j])
            np.testing.assert_array_equal(act[i, j], np.asarray(src_a)[i, j])
        assert labels[i] == i * n + k[i]


def test_pairs_never_cross_an_episode_end_and_cover_every_valid_pair():
    t, e = 30, 6
    done = np.zeros((t, e), bool)
    done[[4, 17, 29], [0, 3, 5]] = True
    done[10, :] = True
    n_valid = int((~done[:-1]).sum())
    ti, ei, valid = map(np.asarray, ma2cl.sample_pairs(jax.random.PRNGKey(0), jnp.asarray(done), 40))
    assert valid.all() and (ti <= t - 2).all()
    assert not done[ti, ei].any()  # the frame at t + 1 belongs to the same episode of the same env
    assert len(set(zip(ti.tolist(), ei.tolist()))) == 40  # distinct
    ti, ei, valid = map(np.asarray, ma2cl.sample_pairs(jax.random.PRNGKey(0), jnp.asarray(done), n_valid))
    assert valid.all() and set(zip(ti.tolist(), ei.tolist())) == {(a, b) for a in range(t - 1) for b in range(e)
                                                                    if not done[a, b]}
    *_, valid = ma2cl.sample_pairs(jax.random.PRNGKey(0), jnp.asarray(done), n_valid + 3)
    assert int(np.sum(~np.asarray(valid))) == 3  # too few valid pairs: the extra ones say so


def test_ema_is_tau_online_plus_one_minus_tau_target():
    target = {"a": jnp.array([1.0, 2.0]), "b": {"c": jnp.array(4.0)}}
    online = {"a": jnp.array([3.0, -2.0]), "b": {"c": jnp.array(0.0)}}
    out = ma2cl.ema(target, online, 0.01)
    np.testing.assert_allclose(out["a"], [0.01 * 3 + 0.99 * 1, 0.01 * -2 + 0.99 * 2], rtol=1e-6)
    assert float(out["b"]["c"]) == pytest.approx(0.99 * 4)


def test_encode_block_is_post_layernorm_self_attention():
    """MAT's block, which MA2CL's predictor uses. One head: x1 = LN(x + P softmax(Q K^T / sqrt(d)) V),
    out = LN(x1 + M2 gelu(M1 x1)), in NumPy."""
    blk = mat.EncodeBlock()
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 6))
    params = blk.init(jax.random.PRNGKey(1), x)
    p = jax.tree.map(lambda y: np.asarray(y, np.float64), params["params"])
    p["attn"]["query"]["kernel"] = p["attn"]["query"]["kernel"] * 100  # make the attention pattern non-uniform
    params = {"params": jax.tree.map(jnp.asarray, p)}
    p.update(p.pop("attn"))  # query, key, value, proj beside the block's own layers

    def dense(name, y):
        return y @ p[name]["kernel"] + p[name]["bias"]

    def ln(name, y):
        mu, var = y.mean(-1, keepdims=True), y.var(-1, keepdims=True)
        return (y - mu) / np.sqrt(var + 1e-5) * p[name]["scale"] + p[name]["bias"]

    xn = np.asarray(x, np.float64)
    s = np.einsum("bqd,bkd->bqk", dense("query", xn), dense("key", xn)) / math.sqrt(6)
    att = np.exp(s - s.max(-1, keepdims=True))
    att /= att.sum(-1, keepdims=True)
    x1 = ln("ln1", xn + dense("proj", att @ dense("value", xn)))
    h = dense("mlp1", x1)
    gelu = 0.5 * h * (1 + np.vectorize(math.erf)(h / math.sqrt(2)))
    want = ln("ln2", x1 + dense("mlp2", gelu))
    np.testing.assert_allclose(np.asarray(blk.apply(params, x)), want, rtol=2e-4, atol=2e-5)


def _setup(agents=3):
    cfg = config.make_config("cpu-smoke", variant="ma2cl", agents=agents,
                             ppo={"num_envs": 2, "num_steps": 6, "ppo_epoch": 1, "num_mini_batch": 1})
    model = make_model(cfg, 3)
    params = model.init(jax.random.PRNGKey(0), agents)
    state = model.auxiliary.init(jax.random.PRNGKey(1), params)
    ks = jax.random.split(jax.random.PRNGKey(2), 2)
    rollout = {"pixels": jax.random.randint(ks[0], (6, 2, agents, 48, 64, 4), 0, 255).astype(jnp.uint8),
               "action": jax.random.normal(ks[1], (6, 2, agents, 3)), "done": jnp.zeros((6, 2), bool)}
    return cfg, model, params, state, rollout


def test_ma2cl_updates_the_actor_cnn_and_its_own_parts_only():
    cfg, model, params, state, rollout = _setup()
    new, new_state, m = jax.jit(model.auxiliary.update)(params, state, rollout, jax.random.PRNGKey(3))
    moved = lambda a, b: any(bool(jnp.any(x != y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
    assert moved(params["actor"]["params"]["encoder"], new["actor"]["params"]["encoder"])
    assert not moved(params["critic"], new["critic"])  # the critic CNN is untouched
    for head in ("mean", "std"):  # the action head is PPO's alone
        assert not moved(params["actor"]["params"][head], new["actor"]["params"][head])
    assert moved(state.params, new_state.params)
    # targets follow by EMA (tau 0.01) from where they were: target' = 0.99 target + 0.01 online'
    want = ma2cl.ema(state.target["cnn"], new["actor"]["params"]["encoder"], cfg.ma2cl.tau)
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(new_state.target["cnn"])):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert np.isfinite(float(m["ma2cl_loss"]))


def test_target_projector_starts_independent_of_the_online_one():
    _, _, _, state, _ = _setup()
    online = state.params["predictor"]["params"]["projector"]["fc1"]["kernel"]
    target = state.target["projector"]["params"]["fc1"]["kernel"]
    assert online.shape == target.shape and not np.allclose(online, target)


def test_ma2cl_steps_lower_its_loss_on_a_fixed_rollout():
    """The auxiliary task learns: 30 steps on one rollout lower the CURL loss (a wrong sign, a
    detached prediction or a zero learning rate would not)."""
    cfg, model, params, state, rollout = _setup(agents=2)
    step = jax.jit(model.auxiliary.update)
    losses = []
    for i in range(30):
        params, state, m = step(params, state, rollout, jax.random.PRNGKey(100 + i))
        losses.append(float(m["ma2cl_loss"]))
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 0.3, losses
