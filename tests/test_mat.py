"""The Multi-Agent Transformer variant (docs/baselines.md): causality of the decoder over agents,
the auto-regressive acting against the parallel (teacher-forced) decoding, the joint log-prob,
the causal attention against NumPy, and MAT's PPO loss against its formula."""

import functools
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trvae_jax import config, mat
from trvae_jax import distributions as dist
from trvae_jax.model import make_model


def _model(agents):
    cfg = config.make_config("cpu-smoke", variant="mat", agents=agents)
    model = make_model(cfg, 3)
    # jitted, like every program below: op by op, the init and the redraw cost seconds of per-op compiles
    return cfg, model, jax.jit(model.init, static_argnums=1)(jax.random.PRNGKey(0), agents)


@functools.partial(jax.jit, static_argnums=1)
def _scrambled(params, scale=0.5):
    """Every parameter redrawn N(0, scale^2): at init the 0.01 gains make attention nearly uniform
    and nearly silent, which would hide a leak between agents below any tolerance."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(42), len(leaves))
    return jax.tree.unflatten(tree, [scale * jax.random.normal(k, x.shape) for k, x in zip(keys, leaves)])


def _pixels(key, b, n):
    return jax.random.randint(key, (b, n, 48, 64, 4), 0, 255).astype(jnp.uint8)


@functools.partial(jax.jit, static_argnums=0, static_argnames="deterministic")
def _act(model, params, pixels, key, deterministic=False):
    """``model.act`` on pixel observations."""
    return model.act(params, SimpleNamespace(pixels=pixels), key, deterministic)


@jax.jit
def _decode(params, pixels, action):
    """The teacher-forced decoding of ``action``: (mean, std)."""
    net = mat.MAT(3)
    rep, _ = net.apply(params["transformer"], pixels, method=mat.MAT.encode)
    return net.apply(params["transformer"], mat.shift(action), rep, method=mat.MAT.decode)


# N = 7 slow: 25 to 40 s of compiling each on the 2-core CPU, where N = 1 (the edge) and 4 (the
# paper's) already take every code path
AGENTS = [1, 4, pytest.param(7, marks=pytest.mark.slow)]


@pytest.mark.parametrize("agents", AGENTS)
def test_agent_k_depends_only_on_the_actions_of_agents_before_it(agents):
    _, _, params = _model(agents)
    params = _scrambled(params)
    px = _pixels(jax.random.PRNGKey(1), 2, agents)
    a = jax.random.normal(jax.random.PRNGKey(2), (2, agents, 3))
    mean, std = _decode(params, px, a)
    assert mean.shape == (2, agents, 3) and std.shape == (3,)
    for k in range(agents):
        b = a.at[:, k:].add(5.0)  # perturb agent k and every later agent
        mean_b, _ = _decode(params, px, b)
        np.testing.assert_allclose(mean_b[:, : k + 1], mean[:, : k + 1], rtol=1e-5, atol=1e-5)  # <= k unchanged
        if k + 1 < agents:
            assert np.abs(mean_b[:, k + 1:] - mean[:, k + 1:]).max() > 1e-4  # later agents see it


@pytest.mark.parametrize("agents", AGENTS)
def test_acting_agent_by_agent_matches_the_parallel_decoding_of_its_own_actions(agents):
    """The lax.scan over agents samples a_i from the decoder fed a_<i; decoding those actions
    in parallel gives back the same means and log-probs (what the PPO loss relies on)."""
    _, model, params = _model(agents)
    params = _scrambled(params, 0.2)
    px = _pixels(jax.random.PRNGKey(3), 5, agents)
    action, logp, v = _act(model, params, px, jax.random.PRNGKey(4))
    assert action.shape == (5, agents, 3) and logp.shape == (5, agents, 3) and v.shape == (5, agents)
    mean, std = _decode(params, px, action)
    np.testing.assert_allclose(logp, dist.log_prob_per_dim(action, mean, std), rtol=1e-4, atol=1e-4)
    # the joint log-prob is the sum of the per-agent (and per-dimension) ones
    joint = float(jnp.sum(dist.log_prob(action, mean, std)))
    assert joint == pytest.approx(float(jnp.sum(logp)), rel=1e-4, abs=1e-3)
    det, _, _ = _act(model, params, px, jax.random.PRNGKey(4), deterministic=True)
    mean_det, _ = _decode(params, px, det)
    np.testing.assert_allclose(det, mean_det, rtol=1e-4, atol=1e-5)  # deterministic: each action is its mean


def test_causal_attention_matches_numpy():
    rng = np.random.default_rng(0)
    q, k, v = (rng.normal(size=(2, 5, 4)).astype(np.float32) for _ in range(3))
    got = np.asarray(mat.attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), heads=2, causal=True))
    want = np.zeros_like(q)
    for b in range(2):
        for h in range(2):
            sl = slice(2 * h, 2 * h + 2)
            for i in range(5):
                s = np.array([q[b, i, sl] @ k[b, j, sl] / math.sqrt(2) for j in range(i + 1)])
                w = np.exp(s - s.max())
                want[b, i, sl] = (w / w.sum()) @ v[b, : i + 1, sl]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_mat_loss_is_the_per_dimension_clipped_surrogate():
    """At old == new log-probs the ratio is 1: the policy loss is -mean_{m,n} sum_j A_mn, and
    shifting the old log-probs by one dimension's constant clips that dimension's ratio."""
    cfg, model, params = _model(2)
    px = _pixels(jax.random.PRNGKey(5), 4, 2)
    action, logp, v = _act(model, params, px, jax.random.PRNGKey(6))
    adv = jax.random.normal(jax.random.PRNGKey(7), (4, 2))
    batch = {"pixels": px, "action": action, "log_prob": logp, "value": v, "target": v, "advantage": adv}
    loss = jax.jit(model.loss)
    _, m = loss(params, None, batch, jax.random.PRNGKey(8))
    assert float(m["policy_loss"]) == pytest.approx(-float(jnp.mean(adv)) * 3, rel=1e-4, abs=1e-6)
    assert float(m["ratio"]) == pytest.approx(1.0, abs=1e-5)
    eps = cfg.ppo.clip_eps
    old = logp.at[..., 0].add(-1.0)  # dimension 0's ratio becomes e > 1 + eps
    _, m2 = loss(params, None, {**batch, "log_prob": old}, jax.random.PRNGKey(8))
    r0 = np.e
    surr0 = np.minimum(r0 * np.asarray(adv), (1 + eps) * np.asarray(adv))
    want = -np.mean(surr0 + 2 * np.asarray(adv))
    assert float(m2["policy_loss"]) == pytest.approx(want, rel=1e-4)


def test_policy_export_of_mat_acts_like_the_model(tmp_path):
    """A MAT export (the transformer holds its values, so there is no 'critic' group) loads, and
    ``load_policy``'s deterministic actions are the model's own."""
    from envs.core import Observation
    from trvae_jax import checkpoint

    cfg, model, params = _model(2)
    params = _scrambled(params)
    checkpoint.export_policy(str(tmp_path), jax.tree.map(lambda x: x[None], params), cfg, 3)
    act = checkpoint.load_policy(str(tmp_path))
    px = _pixels(jax.random.PRNGKey(1), 3, 2)
    obs = Observation(state=jnp.zeros((3, 2, 12)), global_state=jnp.zeros((3, 2, 24)), pixels=px)
    want = model.act(params, obs, jax.random.PRNGKey(0), deterministic=True)[0]
    np.testing.assert_allclose(np.asarray(act(px)), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(want).max()) > 1e-3  # scrambled parameters: the actions are not all zero
