"""The built-in variants: their networks and losses behind four pure functions (spec §3, §4, §7).

Each variant is one factory registered in ``trvae_jax.variants`` (``make_truestate``,
``make_pixels``, ``make_latent`` for trvae / vae / ae). A factory returns a ``Model`` whose
functions see only parameter pytrees and arrays: ``init(key, num_agents)``,
``act(params, obs, key, deterministic)`` for rollouts and evaluation, ``value(params, obs, key)``
for the bootstrap, and ``loss(params, phi_old, batch, key)`` for one minibatch.
``ppo_model`` builds ``act``, ``value`` and the PPO loss around a variant's three network
functions, so a new variant writes only those. Parameters are a dict of optimiser groups (spec §8):

* latent variants (``trvae``, ``vae``, ``ae``): ``encoder``, ``decoder``, ``actor``, ``critic``;
* ``pixels``: ``actor`` (its own CNN) and ``critic`` (a CNN on the 4N-channel stacked frames);
  ``ma2cl`` the same, with MA2CL's auxiliary state beside them (``TrainState.aux``);
* ``truestate``: ``actor`` and ``critic`` MLPs on the KIN state.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from envs.maqc.camera import IMAGE_SHAPE
from envs.maqc.tasks import state_dim
from trvae_jax import distributions as dist
from trvae_jax import losses, ma2cl, networks
from trvae_jax.config import TrainConfig
from trvae_jax.variants import get as get_variant
from trvae_jax.variants import register

H, W, C = IMAGE_SHAPE


class Model(NamedTuple):
    init: Callable
    """(key, num_agents) -> params: a dict of parameter groups."""
    act: Callable
    """(params, obs [E, N, ...], key, deterministic=False) -> (action [E, N, A], log-prob [E, N],
    value [E] normalised)."""
    value: Callable
    """(params, obs, key) -> value [E] normalised (the bootstrap)."""
    loss: Callable
    """(params, phi_old, batch, key) -> (total loss, metrics) of one minibatch."""
    groups: tuple[str, ...]
    """Parameter groups, each with its own optimiser."""
    export_groups: tuple[str, ...]
    """The groups acting needs (the policy export)."""
    posterior: Callable | None = None
    """(encoder params, pixels [B, H, W, C]) -> (mu, log_sigma) [B, d]; VAE and TRVAE only. The
    trainer runs it once per update with phi_old on the rollout's images and hands each minibatch
    its share as ``batch["posterior_old"]``, which ``loss`` then reads instead of re-encoding."""
    encoder_terms: Callable | None = None
    """loss metrics -> {term: weighted loss} of every term that reaches the encoder (their sum is
    the encoder's part of the total loss); latent variants only."""
    auxiliary: Any = None
    """An auxiliary task with its own parameters and optimiser, run after every PPO minibatch on
    the whole rollout (``trvae_jax.ma2cl.Auxiliary``); MA2CL only."""


def recon_target(obs: Array, key: Array, kind: str) -> Array:
    """Decoder target (spec §2): SAC+AE 5-bit with dequantisation noise in [-0.5, 0.5), or o/255."""
    x = obs.astype(jnp.float32)
    if kind == "unit":
        return x / 255.0
    return jnp.floor(x / 8.0) / 32.0 + jax.random.uniform(key, x.shape) / 32.0 - 0.5


def stack_frames(pixels: Array) -> Array:
    """[..., N, H, W, C] -> [..., H, W, N*C]: the pixel critic's input (agents on channels)."""
    n = pixels.shape[-4]
    x = jnp.moveaxis(pixels, -4, -2)  # [..., H, W, N, C]
    return x.reshape(x.shape[:-2] + (n * C,))


def ppo_model(cfg: TrainConfig, *, init, policy, critic, features, groups, export_groups, posterior=None,
              encoder_terms=None) -> Model:
    """A ``Model`` from a variant's network functions; ``act``, ``value`` and the PPO loss are shared.

    Args:
      policy: (params, obs, key, deterministic) -> (mean [E, N, A], std [A], aux) for acting.
      critic: (params, obs, key, aux) -> value [E] for acting; aux is the policy's (None: bootstrap).
      features: (params, phi_old, batch, key) -> (mean, std, value [M], repr loss, metrics) for
        one minibatch.
    """
    pc = cfg.ppo

    def act(params, obs, key, deterministic=False):
        k_z, k_a = jax.random.split(key)
        mean, std, aux = policy(params, obs, k_z, deterministic)
        v = critic(params, obs, k_z, aux)
        action = mean if deterministic else dist.sample(k_a, mean, std)
        return action, dist.log_prob(action, mean, std), v

    def value(params, obs, key):
        return critic(params, obs, key, None)

    def loss(params, phi_old, batch, key):
        """Total minibatch loss L_pi + L_H + c_V L_V + L_repr (spec §7) and its metrics (``rl_loss``:
        the first three, ``repr_loss``: the last).

        batch: ``pixels`` [M, N, H, W, C] (or ``state`` [M, N, S], ``global_state`` [M, N, G]),
        ``action`` [M, N, A], ``log_prob`` [M, N], ``value`` [M] (rollout, normalised),
        ``target`` [M] (normalised return), ``advantage`` [M] (normalised).
        """
        mean, std, v, repr_loss, m = features(params, phi_old, batch, key)
        logp = dist.log_prob(batch["action"], mean, std)
        adv = jnp.broadcast_to(batch["advantage"][:, None], logp.shape)
        ent = jnp.broadcast_to(dist.entropy(std), logp.shape)
        pi_loss, pm = losses.ppo_actor_loss(logp, batch["log_prob"], adv, ent, clip_eps=pc.clip_eps, ent_coef=pc.ent_coef)
        v_loss, vm = losses.value_loss(v, batch["value"], batch["target"], clip_eps=pc.clip_eps, huber_delta=pc.huber_delta)
        rl_loss = pi_loss + pc.value_coef * v_loss
        total = rl_loss + repr_loss
        m.pop("loss", None)  # the representation loss is reported as repr_loss
        metrics = {**pm, **vm, **m, "rl_loss": rl_loss, "repr_loss": repr_loss, "total_loss": total,
                   "action_std": jnp.mean(std)}
        return total, metrics

    return Model(init, act, value, loss, groups, export_groups, posterior, encoder_terms)


def mlp_nets(cfg: TrainConfig, action_dim: int) -> tuple[networks.Actor, networks.Critic]:
    """The shared actor and the central critic on state or latent vectors, as ``cfg.ppo`` sets them."""
    pc = cfg.ppo
    return (networks.Actor(action_dim, std_param=pc.std_param, std0=pc.action_std_init, feature_norm=pc.feature_norm),
            networks.Critic(feature_norm=pc.feature_norm))


@register("truestate", observation="kin", doc="MAPPO on the KIN state (spec §3.7)")
def make_truestate(cfg: TrainConfig, action_dim: int) -> Model:
    actor, critic_net = mlp_nets(cfg, action_dim)

    dim = state_dim(cfg.env.state_obs)

    def init(key, num_agents=cfg.agents):
        ka, kc = jax.random.split(key)
        return {"actor": actor.init(ka, jnp.zeros((1, dim))),
                "critic": critic_net.init(kc, jnp.zeros((1, dim * num_agents)))}

    def policy(params, obs, key, deterministic):
        return (*actor.apply(params["actor"], obs.state), None)

    def critic(params, obs, key, aux):
        return critic_net.apply(params["critic"], obs.global_state[..., 0, :])

    def features(params, phi_old, batch, key):
        mean, std = actor.apply(params["actor"], batch["state"])
        v = critic_net.apply(params["critic"], batch["global_state"][:, 0])
        return mean, std, v, jnp.zeros(()), {}

    return ppo_model(cfg, init=init, policy=policy, critic=critic, features=features, groups=("actor", "critic"),
                     export_groups=("actor",))


@register("pixels", observation="rgbd", doc="pixel MAPPO: actor CNN on its own frame, critic CNN on all (spec §3.6)")
def make_pixels(cfg: TrainConfig, action_dim: int) -> Model:
    dt = cfg.compute_dtype
    actor = networks.PixelActor(action_dim, dtype=dt, std_param=cfg.ppo.std_param, std0=cfg.ppo.action_std_init)
    critic_net = networks.PixelCritic(dtype=dt)

    def init(key, num_agents=cfg.agents):
        ka, kc = jax.random.split(key)
        return {"actor": actor.init(ka, jnp.zeros((1, H, W, C), jnp.uint8)),
                "critic": critic_net.init(kc, jnp.zeros((1, H, W, C * num_agents), jnp.uint8))}

    def policy(params, obs, key, deterministic):
        return (*actor.apply(params["actor"], obs.pixels), None)

    def critic(params, obs, key, aux):
        return critic_net.apply(params["critic"], stack_frames(obs.pixels))

    def features(params, phi_old, batch, key):
        mean, std = actor.apply(params["actor"], batch["pixels"])
        v = critic_net.apply(params["critic"], stack_frames(batch["pixels"]))
        return mean, std, v, jnp.zeros(()), {}

    return ppo_model(cfg, init=init, policy=policy, critic=critic, features=features, groups=("actor", "critic"),
                     export_groups=("actor",))


@register("ma2cl", observation="rgbd",
          doc="pixel MAPPO + MA2CL's masked-agent contrastive task on the actor CNN (spec §10.1)")
def make_ma2cl(cfg: TrainConfig, action_dim: int) -> Model:
    updates = cfg.num_chunks * cfg.log.iters_per_chunk * cfg.ppo.ppo_epoch * cfg.ppo.num_mini_batch
    return make_pixels(cfg, action_dim)._replace(auxiliary=ma2cl.make(cfg, action_dim, updates))


@register("mat", observation="rgbd",
          doc="Multi-Agent Transformer: CNN + encoder over agents, auto-regressive action decoder (docs/baselines.md)")
def make_mat(cfg: TrainConfig, action_dim: int) -> Model:
    from trvae_jax import mat

    return mat.make(cfg, action_dim)


def make_latent(cfg: TrainConfig, action_dim: int, *, head: str, trust_region: bool) -> Model:
    """A shared image encoder with a decoder; actor and central critic on the latents (spec §3.1-§3.5).

    ``head``: 'vae' (a Gaussian posterior: VAE, TRVAE) or 'ae' (deterministic); ``trust_region``:
    the KL to the previous encoder enters the loss (TRVAE), else it is only reported (VAE).
    """
    rc, pc = cfg.repr, cfg.ppo
    encoder = networks.NatureEncoder(head, rc.latent_dim, rc.log_sigma_min, rc.log_sigma_max, dtype=cfg.compute_dtype)
    decoder = networks.NatureDecoder(dtype=cfg.compute_dtype)
    actor, critic_net = mlp_nets(cfg, action_dim)
    d = rc.latent_dim

    def init(key, num_agents=cfg.agents):
        ke, kd, ka, kc = jax.random.split(key, 4)
        return {
            "encoder": encoder.init(ke, jnp.zeros((1, H, W, C), jnp.uint8)),
            "decoder": decoder.init(kd, jnp.zeros((1, d))),
            "actor": actor.init(ka, jnp.zeros((1, d))),
            "critic": critic_net.init(kc, jnp.zeros((1, d * num_agents))),
        }

    def latent(enc_params, pixels, key, deterministic):
        """pixels [..., H, W, C] -> (z for the RL heads, z for the decoder, mu, log_sigma)."""
        lead = pixels.shape[:-3]
        out = encoder.apply(enc_params, pixels.reshape((-1, H, W, C)))
        if head == "ae":
            z = out.reshape(lead + (d,))
            return z, z, z, None
        mu, ls = (x.reshape(lead + (d,)) for x in out)
        z_dec = dist.reparam_latent(key, mu, ls)
        z_rl = mu if (deterministic or rc.rl_latent == "mean") else z_dec
        return z_rl, z_dec, mu, ls

    def policy(params, obs, key, deterministic):
        z = latent(params["encoder"], obs.pixels, key, deterministic)[0]
        return (*actor.apply(params["actor"], z), z)

    def critic(params, obs, key, z):
        if z is None:  # the bootstrap: a fresh latent, as in the rollout
            z = latent(params["encoder"], obs.pixels, key, False)[0]
        return critic_net.apply(params["critic"], z.reshape(z.shape[:-2] + (-1,)))

    def features(params, phi_old, batch, key):
        k_eps, k_y = jax.random.split(key)
        px = batch["pixels"]  # [M, N, H, W, C]
        z_rl, z_dec, mu, ls = latent(params["encoder"], px, k_eps, False)
        mean, std = actor.apply(params["actor"], z_rl)
        v = critic_net.apply(params["critic"], z_rl.reshape(z_rl.shape[0], -1))
        flat = px.reshape((-1, H, W, C))
        recon = decoder.apply(params["decoder"], z_dec.reshape(-1, d))
        y = recon_target(flat, k_y, rc.recon_target)
        if head == "ae":
            repr_loss, m = losses.ae_loss(recon, y, z_dec.reshape(-1, d), lam=rc.ae_lambda)
        else:
            # the anchor's posterior of these images: the trainer's, computed once per update
            # (``posterior_old``, [M, N, d] each), or from phi_old here
            old = batch["posterior_old"] if "posterior_old" in batch else encoder.apply(phi_old, flat)
            mu_old, ls_old = (jax.lax.stop_gradient(x.reshape(-1, d)) for x in old)
            repr_loss, m = losses.trvae_loss(recon, y, mu.reshape(-1, d), ls.reshape(-1, d), mu_old, ls_old,
                                             beta1=rc.beta1, beta2=rc.beta2 if trust_region else 0.0)
            m["posterior_loss"] = m.pop("kl_old")
        return mean, std, v, repr_loss, m

    def encoder_terms(m):
        """The weighted loss terms that reach the encoder."""
        terms = {"policy": m["policy_loss"], "value": pc.value_coef * m["value_loss"], "recon": m["recon"]}
        if head == "ae":
            terms["latent_l2"] = rc.ae_lambda * m["latent_l2"]
        else:
            terms["kl_prior"] = rc.beta1 * m["kl_prior"]
        if trust_region:
            terms["kl_old"] = rc.beta2 * m["posterior_loss"]
        return terms

    posterior = None if head == "ae" else (lambda enc_params, pixels: encoder.apply(enc_params, pixels))
    return ppo_model(cfg, init=init, policy=policy, critic=critic, features=features,
                     groups=("encoder", "decoder", "actor", "critic"), export_groups=("encoder", "actor"),
                     posterior=posterior, encoder_terms=encoder_terms)


register("trvae", observation="rgbd", doc="MA-TRVAE: beta-VAE with the trust-region KL to the previous encoder (the paper)")(
    functools.partial(make_latent, head="vae", trust_region=True))
register("vae", observation="rgbd", doc="beta-VAE representation (beta1 KL to the prior)")(
    functools.partial(make_latent, head="vae", trust_region=False))
register("ae", observation="rgbd", doc="deterministic autoencoder (SAC+AE head, latent L2)")(
    functools.partial(make_latent, head="ae", trust_region=False))


def make_model(cfg: TrainConfig, action_dim: int) -> Model:
    """The ``Model`` of ``cfg.variant``, from the registry."""
    return get_variant(cfg.variant).make(cfg, action_dim)


def export_params(params: dict[str, Any], model: Model) -> dict[str, Any]:
    """What acting needs (``model.export_groups``): encoder + actor, or the actor."""
    return {k: params[k] for k in model.export_groups}
