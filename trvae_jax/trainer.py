"""MAPPO + representation learning as one compiled program (spec §1, §4-§8).

``make_train(cfg)`` returns ``Trainer(init, chunk, evaluate, ...)``:

* ``init(key) -> RunnerState`` for one seed (vmap it for several);
* ``chunk(runner) -> (runner, metrics)``: ``lax.scan`` over ``cfg.log.iters_per_chunk`` whole
  iterations (phi_old refresh -> rollout -> GAE -> epochs x minibatches), metrics reduced to one
  scalar per key and iteration, seeds vmapped, jitted once; no host round trip inside;
* ``evaluate(params, key) -> returns [episodes]``: deterministic episodes (z = mu, mean action).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from trvae_jax import losses
from trvae_jax.config import TrainConfig, validate
from trvae_jax.model import Model, make_model

SEED_AXIS = "seed"  # the vmapped seed axis: the env's render decision is taken over it too


@struct.dataclass
class TrainState:
    params: Any
    opt_state: Any
    phi_old: Any  # encoder params at the start of the iteration (TRVAE anchor); None otherwise
    value_norm: losses.ValueNormState


@struct.dataclass
class RunnerState:
    train: TrainState
    env: Any  # batched envs.EnvState [E, ...]
    key: jax.Array
    iteration: jax.Array  # i32[] iterations done
    env_steps: jax.Array  # i32[] env steps done (per seed)


class Trainer(NamedTuple):
    cfg: TrainConfig
    env: Any
    model: Model
    init: Callable
    chunk: Callable  # jitted, seeds vmapped
    evaluate: Callable  # jitted, seeds vmapped
    init_seeds: Callable  # keys [K] -> RunnerState with a leading seed axis


def make_optimizer(cfg: TrainConfig, groups: tuple[str, ...]) -> optax.GradientTransformation:
    """One clip(0.5) -> [decoder weight decay] -> Adam(eps 1e-6) chain per parameter group (spec §8)."""
    pc, rc = cfg.ppo, cfg.repr
    lrs = {"actor": pc.actor_lr, "critic": pc.critic_lr, "encoder": rc.encoder_lr, "decoder": rc.decoder_lr}

    def chain(group):
        parts = [optax.clip_by_global_norm(pc.max_grad_norm)]
        if group == "decoder" and rc.decoder_weight_decay:
            parts.append(optax.add_decayed_weights(rc.decoder_weight_decay))
        parts.append(optax.adam(lrs[group], b1=0.9, b2=0.999, eps=pc.adam_eps))
        return optax.chain(*parts)

    labels = lambda params: {g: jax.tree.map(lambda _: g, params[g]) for g in params}  # noqa: E731
    return optax.multi_transform({g: chain(g) for g in groups}, labels)


def make_env(cfg: TrainConfig, auto_reset: bool = True):
    obs = "rgbd" if cfg.pixels else "kin"
    opts = dict(obs=obs, solver_iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations,
                contact_solve=cfg.contact_solve)
    if cfg.pixels:
        opts.update(render_every=cfg.render_every, obs_noise=cfg.obs_noise, obs_noise_std=tuple(cfg.obs_noise_std))
    return envs.make(cfg.task_name, cfg.agents, cfg.action.upper(), auto_reset=auto_reset, **opts)


def _obs_batch(obs) -> dict:
    """The stored part of an observation (uint8 pixels, or the KIN state)."""
    if obs.pixels is not None:
        return {"pixels": obs.pixels}
    return {"state": obs.state, "global_state": obs.global_state}


def make_train(cfg: TrainConfig) -> Trainer:
    validate(cfg)
    env = make_env(cfg)
    model = make_model(cfg, env.action_size)
    optimizer = make_optimizer(cfg, model.groups)
    pc = cfg.ppo
    e, t, n = pc.num_envs, pc.num_steps, cfg.agents
    m_pairs = pc.minibatch_pairs
    has_encoder = "encoder" in model.groups
    # Seeds are a vmap axis (named, so the env's render decision is taken over all seeds); one
    # seed runs unbatched, with the seed axis added back: no batching rules in its program.
    seed_axis = SEED_AXIS if cfg.num_seeds > 1 else None

    def over_seeds(fn):
        if seed_axis is not None:
            return jax.vmap(fn, axis_name=seed_axis)
        squeeze = lambda tree: jax.tree.map(lambda x: x[0], tree)  # noqa: E731
        return lambda *args: jax.tree.map(lambda x: x[None], fn(*map(squeeze, args)))

    def init(key) -> RunnerState:
        k_params, k_env, k_run = jax.random.split(key, 3)
        params = model.init(k_params, n)
        env_state = jax.vmap(env.reset)(jax.random.split(k_env, e))
        train = TrainState(
            params=params,
            opt_state=optimizer.init(params),
            phi_old=params["encoder"] if has_encoder else None,
            value_norm=losses.value_norm_init(),
        )
        return RunnerState(train, env_state, k_run, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def rollout(params, env_state, key):
        def step(carry, k):
            s = carry
            obs = s.obs
            action, logp, value = model.act(params, obs, k)
            s2 = env.step_batch(s, action, seed_axis)
            out = dict(obs=_obs_batch(obs), action=action, log_prob=logp, value=value,
                       reward=s2.reward[:, 0], done=s2.done,
                       ep_ret=jnp.where(s2.done, s2.episode.last_ret, 0.0))
            return s2, out

        return jax.lax.scan(step, env_state, jax.random.split(key, t))

    def update_minibatch(carry, mb):
        train, key = carry
        key, k_loss = jax.random.split(key)
        vn = losses.value_norm_update(train.value_norm, mb["return"], beta=pc.value_norm_beta)
        batch = dict(mb)
        batch["target"] = losses.value_norm_normalize(vn, mb["return"])
        phi_old = train.phi_old if has_encoder else None
        grad_fn = jax.value_and_grad(model.loss, has_aux=True)
        (_, metrics), grads = grad_fn(train.params, phi_old, batch, k_loss)
        for g in model.groups:
            metrics[f"grad_norm/{g}"] = optax.global_norm(grads[g])
        updates, opt_state = optimizer.update(grads, train.opt_state, train.params)
        params = optax.apply_updates(train.params, updates)
        return (train.replace(params=params, opt_state=opt_state, value_norm=vn), key), metrics

    def iteration(runner: RunnerState, _):
        train = runner.train
        if has_encoder:  # spec §1.1: refresh the trust-region anchor at the start of the iteration
            train = train.replace(phi_old=train.params["encoder"])
        key, k_roll, k_boot, k_upd = jax.random.split(runner.key, 4)
        env_state, traj = rollout(train.params, runner.env, k_roll)
        last_value = model.value(train.params, env_state.obs, k_boot)

        vn = train.value_norm
        values = losses.value_norm_denormalize(vn, traj["value"])  # [T, E]
        boot = losses.value_norm_denormalize(vn, last_value)
        adv, returns = losses.gae(traj["reward"], values, traj["done"], boot, gamma=pc.gamma, lam=pc.gae_lambda)
        adv_n = (adv - adv.mean()) / (adv.std() + 1e-5)

        flat = lambda x: x.reshape((t * e,) + x.shape[2:])  # noqa: E731  [T, E, ...] -> [T*E, ...]
        data = jax.tree.map(flat, dict(traj["obs"]))
        data.update(action=flat(traj["action"]), log_prob=flat(traj["log_prob"]), value=flat(traj["value"]),
                    advantage=flat(adv_n), **{"return": flat(returns)})

        def epoch(carry, k):
            perm = jax.random.permutation(k, t * e)
            mbs = jax.tree.map(lambda x: x[perm].reshape((pc.num_mini_batch, m_pairs) + x.shape[1:]), data)
            return jax.lax.scan(update_minibatch, carry, mbs)

        (train, _), metrics = jax.lax.scan(epoch, (train, k_upd), jax.random.split(k_upd, pc.ppo_epoch))
        metrics = jax.tree.map(jnp.mean, metrics)
        if model.posterior is not None:  # spec §9: KL(q_new || q_old) over all rollout images
            px = traj["obs"]["pixels"].reshape((pc.num_mini_batch, -1) + traj["obs"]["pixels"].shape[-3:])

            def drift(images):
                mu, ls = model.posterior(train.params["encoder"], images)
                mu_o, ls_o = model.posterior(train.phi_old, images)
                return jnp.mean(losses.gaussian_kl(mu, ls, mu_o, ls_o))

            metrics["posterior_drift"] = jnp.mean(jax.lax.map(drift, px))
        n_done = jnp.sum(traj["done"])
        metrics["episode_return"] = jnp.where(n_done > 0, jnp.sum(traj["ep_ret"]) / jnp.maximum(n_done, 1), jnp.nan)
        metrics["episodes"] = n_done.astype(jnp.float32)
        metrics["reward_mean"] = jnp.mean(traj["reward"])
        metrics["value_norm_mean"], metrics["value_norm_var"] = losses.value_norm_stats(train.value_norm)
        metrics["advantage_raw_std"] = adv.std()
        runner = RunnerState(train, env_state, key, runner.iteration + 1, runner.env_steps + t * e)
        return runner, metrics

    def chunk_one(runner):
        return jax.lax.scan(iteration, runner, None, length=cfg.log.iters_per_chunk)

    eval_env = make_env(cfg, auto_reset=False)
    episode_len = 242  # spec maqc §8: done at control step 242

    def evaluate_one(params, key):
        k_env, k_act = jax.random.split(key)
        s = jax.vmap(eval_env.reset)(jax.random.split(k_env, cfg.log.eval_episodes))

        def step(carry, k):
            s, ret, alive = carry
            action, _, _ = model.act(params, s.obs, k, deterministic=True)
            s = eval_env.step_batch(s, action, seed_axis)
            ret = ret + alive * s.reward[:, 0]
            return (s, ret, alive * (1.0 - s.done.astype(jnp.float32))), None

        init = (s, jnp.zeros((cfg.log.eval_episodes,)), jnp.ones((cfg.log.eval_episodes,)))
        (_, ret, _), _ = jax.lax.scan(step, init, jax.random.split(k_act, episode_len))
        return ret

    chunk = jax.jit(over_seeds(chunk_one), donate_argnums=0)
    evaluate = jax.jit(over_seeds(evaluate_one))
    init_seeds = jax.jit(jax.vmap(init))
    return Trainer(cfg, env, model, init, chunk, evaluate, init_seeds)


def seed_keys(cfg: TrainConfig) -> jax.Array:
    """Keys of the cfg.num_seeds seeds: seed s trains from PRNGKey(cfg.seed + s)."""
    return jnp.stack([jax.random.PRNGKey(cfg.seed + s) for s in range(cfg.num_seeds)])
