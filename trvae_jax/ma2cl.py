"""MA2CL's auxiliary task on the pixel-MAPPO actor CNN (spec §10.1; Song et al., MA2CL).

After every PPO minibatch step, ``update`` draws (t, t+1) pairs from the rollout, masks one agent
per pair ("last": its t+1 frame and action are replaced by its t ones), predicts the masked
agent's t+1 representation from all agents' (masked) frames and actions with a projector, a
sinusoidal agent embedding and one post-LN transformer block (MAT's ``EncodeBlock``), and scores the prediction against
an EMA target encoder's representations of all unmasked t+1 frames with CURL's bilinear
contrastive loss. Its own Adam (linear decay to 0) updates the projector, the block, ``W`` and
the actor CNN; then the targets (CNN + pixel head, projector) track the online ones by EMA. The
critic is never touched.

Pieces are plain functions on arrays so the tests can check each against its formula:
``positional_embedding``, ``sample_pairs``, ``mask_last``, ``curl_loss``, ``ema``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from trvae_jax import networks
from trvae_jax.config import TrainConfig
from trvae_jax.mat import EncodeBlock


def positional_embedding(num: int, dim: int) -> Array:
    """The fixed sin/cos embedding [num, dim]: pe[p, 2i] = sin(p w_i), pe[p, 2i+1] = cos(p w_i),
    w_i = 10000^(-2i / dim) (MA2CL's ``PositionalEmbedding``)."""
    pos = np.arange(num, dtype=np.float32)[:, None]
    w = np.exp(np.arange(0, dim, 2, dtype=np.float32) * -(math.log(10000.0) / dim))
    pe = np.zeros((num, dim), np.float32)
    pe[:, 0::2] = np.sin(pos * w)
    pe[:, 1::2] = np.cos(pos * w)[:, : dim // 2]
    return jnp.asarray(pe)


def _torch_dense(features: int, fan_in: int, name: str) -> nn.Dense:
    """PyTorch's ``nn.Linear`` default init: weight and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in)

    def bias_init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return nn.Dense(features, kernel_init=nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform"),
                    bias_init=bias_init, name=name)


class Projector(nn.Module):
    """MA2CL's ``MLPHead`` (no BatchNorm): Dense hidden, GELU, Dense out (PyTorch default init)."""

    hidden: int = 512
    out: int = 64

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = nn.gelu(_torch_dense(self.hidden, x.shape[-1], "fc1")(x), approximate=False)
        return _torch_dense(self.out, self.hidden, "fc2")(x)


class Predictor(nn.Module):
    """h [B, N, 64] and actions [B, N, A] -> predicted t+1 representations [B, N, 64]."""

    hidden: int = 512

    @nn.compact
    def __call__(self, h: Array, action: Array) -> Array:
        p = Projector(self.hidden, h.shape[-1], name="projector")(h)
        p = p + positional_embedding(h.shape[-2], p.shape[-1])
        x = EncodeBlock(name="block")(jnp.concatenate([p, action], axis=-1))  # MAT's block, as MA2CL imports it
        return x[..., : p.shape[-1]]


def sample_pairs(key: Array, done: Array, num: int) -> tuple[Array, Array, Array]:
    """``num`` distinct (t, e) with t + 1 inside the rollout, uniformly among pairs that do not
    cross an episode end (``done[t, e]``: the frame at t + 1 is a reset frame).

    Returns (t [num], e [num], valid [num]); ``valid`` is False only where fewer than ``num``
    valid pairs exist (then the rest are drawn from the crossing ones and must be weighted out).
    """
    t_len, e = done.shape
    ok = ~done[:-1]  # [T-1, E]
    score = jax.random.uniform(key, ok.shape) + ok.astype(jnp.float32)  # valid pairs rank first
    _, idx = jax.lax.top_k(score.reshape(-1), num)
    return idx // e, idx % e, ok.reshape(-1)[idx]


def mask_last(key: Array, obs_t: Array, obs_t1: Array, act_t: Array, act_t1: Array):
    """Mask one agent per pair, "last" style: its t+1 frame and action become its t ones.

    obs_* [B, N, ...], act_* [B, N, A]. Returns (masked obs [B, N, ...], masked actions [B, N, A],
    the masked agent k [B], the labels b N + k [B]: the flat index of its own t+1 target).
    """
    b, n = act_t.shape[:2]
    k = jax.random.randint(key, (b,), 0, n)
    hit = jnp.arange(n)[None, :] == k[:, None]  # [B, N]
    sel = lambda x, y: jnp.where(hit.reshape(hit.shape + (1,) * (x.ndim - 2)), x, y)  # noqa: E731
    return sel(obs_t, obs_t1), sel(act_t, act_t1), k, jnp.arange(b) * n + k


def curl_loss(anchors: Array, w: Array, targets: Array, labels: Array, weight: Array | None = None):
    """CURL's bilinear contrastive loss: logits = a W g^T (minus the row max), cross-entropy to
    ``labels``. anchors [B, d], w [d, d], targets [M, d], labels [B] in [0, M). Returns (loss, accuracy)."""
    logits = anchors @ (w @ targets.T)
    logits = logits - jax.lax.stop_gradient(jnp.max(logits, axis=1, keepdims=True))
    ce = optax.softmax_cross_entropy_with_integer_labels(logits, labels)
    hit = (jnp.argmax(logits, axis=1) == labels).astype(jnp.float32)
    wt = jnp.ones_like(ce) if weight is None else weight.astype(jnp.float32)
    den = jnp.maximum(jnp.sum(wt), 1.0)
    return jnp.sum(ce * wt) / den, jnp.sum(hit * wt) / den


def ema(target: Any, online: Any, tau: float) -> Any:
    """target <- tau online + (1 - tau) target, leaf by leaf."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


class State(NamedTuple):
    params: dict  # {"predictor": projector + block, "W": [64, 64]}
    target: dict  # {"cnn": EMA actor CNN + pixel head, "projector": EMA projector}
    opt_state: Any


class Auxiliary(NamedTuple):
    """An auxiliary task run after every PPO minibatch (``Model.auxiliary``)."""

    init: Any
    """(key, params) -> its state."""
    update: Any
    """(params, state, rollout, key) -> (params, state, metrics); rollout: pixels [T, E, N, H, W, C],
    action [T, E, N, A], done [T, E]."""


def make(cfg: TrainConfig, action_dim: int, num_updates: int) -> Auxiliary:
    """MA2CL's task for the pixel-MAPPO actor in ``params["actor"]`` (its CNN: ``encoder``)."""
    mc, pc = cfg.ma2cl, cfg.ppo
    cnn = networks.NatureEncoder(head="pixel", dtype=cfg.compute_dtype)
    d = networks.PixelHead.features  # the pixel head's width (MA2CL's n_embd)
    predictor = Predictor(mc.hidden)
    target_projector = Projector(mc.hidden, d)
    num = min(mc.batch_pairs, (pc.num_steps - 1) * pc.num_envs)
    optimizer = optax.chain(optax.clip_by_global_norm(mc.max_grad_norm),
                            optax.adam(optax.linear_schedule(mc.lr, 0.0, max(1, num_updates)), eps=mc.adam_eps))

    def init(key, params):
        k_pred, k_tproj, k_w = jax.random.split(key, 3)
        n = cfg.agents
        aux = {"predictor": predictor.init(k_pred, jnp.zeros((1, n, d)), jnp.zeros((1, n, action_dim))),
               "W": jax.random.uniform(k_w, (d, d))}
        target = {"cnn": params["actor"]["params"]["encoder"], "projector": target_projector.init(k_tproj, jnp.zeros((1, d)))}
        return State(aux, target, optimizer.init({"cnn": params["actor"]["params"]["encoder"], "aux": aux}))

    def loss(trainable, target, obs_in, act_in, obs_label, labels, weight):
        b, n = act_in.shape[:2]
        h = cnn.apply({"params": trainable["cnn"]}, obs_in.reshape((b * n,) + obs_in.shape[2:])).reshape(b, n, d)
        pred = predictor.apply(trainable["aux"]["predictor"], h, act_in)  # [B, N, d]
        g = cnn.apply({"params": target["cnn"]}, obs_label.reshape((b * n,) + obs_label.shape[2:]))
        g = jax.lax.stop_gradient(target_projector.apply(target["projector"], g))  # [B N, d]
        anchors = jnp.take_along_axis(pred, (labels % n)[:, None, None], axis=1)[:, 0]  # the masked agents
        return curl_loss(anchors, trainable["aux"]["W"], g, labels, weight)

    def update(params, state: State, rollout: dict, key):
        k_pairs, k_mask = jax.random.split(key)
        ti, ei, valid = sample_pairs(k_pairs, rollout["done"], num)
        px, act = rollout["pixels"], rollout["action"]
        obs_in, act_in, _, labels = mask_last(k_mask, px[ti, ei], px[ti + 1, ei], act[ti, ei], act[ti + 1, ei])
        trainable = {"cnn": params["actor"]["params"]["encoder"], "aux": state.params}
        (value, acc), grads = jax.value_and_grad(loss, has_aux=True)(
            trainable, state.target, obs_in, act_in, px[ti + 1, ei], labels, valid)
        updates, opt_state = optimizer.update(grads, state.opt_state, trainable)
        trainable = optax.apply_updates(trainable, updates)
        actor = {**params["actor"], "params": {**params["actor"]["params"], "encoder": trainable["cnn"]}}
        target = {"cnn": ema(state.target["cnn"], trainable["cnn"], mc.tau),
                  "projector": ema(state.target["projector"], {"params": trainable["aux"]["predictor"]["params"]["projector"]},
                                   mc.tau)}
        metrics = {"ma2cl_loss": value, "ma2cl_accuracy": acc, "grad_norm/ma2cl": optax.global_norm(grads)}
        return {**params, "actor": actor}, State(trainable["aux"], target, opt_state), metrics

    return Auxiliary(init, update)
