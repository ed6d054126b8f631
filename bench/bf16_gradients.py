"""How far the bf16 learner's gradient is from float32's, next to how far two loss-noise keys' are.

    python bench/bf16_gradients.py [--variant trvae] [--envs 4] [--steps 50] [--drift 0.01]

Renders a real rollout (the paper preset's Flock-PID scene, a fresh policy's sampled actions,
E envs x T steps, N = 4 images a pair), then takes ``model.loss``'s gradient at the same parameters
on that minibatch three times: float32 with key k, ``precision="bf16"`` with key k, and float32
with another key k'. Per parameter group it prints the cosine and the relative distance
|g - g_fp32| / |g_fp32| of bf16's gradient and of the other key's. The other key changes only
the latent samples (z ~ q, the loss's noise), so its distance is noise every minibatch step
already takes (the smallest part of it: another minibatch changes the data too). The advantages
and value targets are standard normal draws (a fresh policy has no trained critic to give them),
so another minibatch's gradient would mostly measure those draws, and is not printed. The
trust-region anchor is the encoder moved by ``--drift`` (a relative Gaussian step of each of its
parameters), so that KL_old and its gradient are not zero as they are at an iteration's first
step. Diagnosis only: it does not replace the 5-seed learning comparison issue 15 asks for.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from trvae_jax import config  # noqa: E402
from trvae_jax.model import make_model  # noqa: E402
from trvae_jax.trainer import make_env  # noqa: E402


def rollout_batch(cfg, model, params, steps: int, key) -> dict:
    """A minibatch as ``model.loss`` reads it, from ``steps`` env steps of the sampled policy."""
    env = make_env(cfg)
    k_reset, k_roll, k_adv = jax.random.split(key, 3)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, cfg.ppo.num_envs))

    @jax.jit
    def roll(s, key):
        def step(s, k):
            action, logp, value = model.act(params, s.obs, k)
            return env.step_batch(s, action), (s.obs.pixels, action, logp, value)
        return jax.lax.scan(step, s, jax.random.split(key, steps))[1]

    pixels, action, logp, value = roll(s, k_roll)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731  [T, E, ...] -> [T*E, ...]
    b = flat(value).shape[0]
    ka, kt = jax.random.split(k_adv)
    return dict(pixels=flat(pixels), action=flat(action), log_prob=flat(logp), value=flat(value),
                advantage=jax.random.normal(ka, (b,)), target=flat(value) + jax.random.normal(kt, (b,)))


def distances(g: dict, ref: dict) -> dict:
    """{group: (cosine, |g - ref| / |ref|)} over each top-level parameter group's leaves."""
    out = {}
    for name in ref:
        a, r = (np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(t[name])]) for t in (g, ref))
        nr = np.linalg.norm(r)
        out[name] = (float(a @ r / (np.linalg.norm(a) * nr)), float(np.linalg.norm(a - r) / nr))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # not ma2cl: its model.loss is pixels' PPO loss (its auxiliary task takes its own step)
    ap.add_argument("--variant", default="trvae", choices=["trvae", "vae", "ae", "pixels"])
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--drift", type=float, default=0.01, help="the anchor's relative step from the encoder")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg32 = config.make_config("paper", variant=args.variant, ppo={"num_envs": args.envs},
                               env={"reset_controller": True, "sleeping_landmarks": True})
    cfg16 = dataclasses.replace(cfg32, precision="bf16")
    env_action = make_env(cfg32).action_size
    m32, m16 = make_model(cfg32, env_action), make_model(cfg16, env_action)
    k_init, k_roll, k_drift, k_loss, k_other = jax.random.split(jax.random.PRNGKey(args.seed), 5)
    params = m32.init(k_init)
    batch = rollout_batch(cfg32, m32, params, args.steps, k_roll)
    phi_old = params.get("encoder")
    if phi_old is not None:
        leaves, tree = jax.tree.flatten(phi_old)
        ks = jax.random.split(k_drift, len(leaves))
        phi_old = jax.tree.unflatten(tree, [x + args.drift * jnp.std(x) * jax.random.normal(k, x.shape)
                                            for x, k in zip(leaves, ks)])

    def grads(model, key):
        (_, metrics), g = jax.jit(jax.value_and_grad(model.loss, has_aux=True))(params, phi_old, batch, key)
        return g, metrics

    g32, met32 = grads(m32, k_loss)
    g16, met16 = grads(m16, k_loss)
    d16, d_other = distances(g16, g32), distances(grads(m32, k_other)[0], g32)
    dev = jax.devices()[0]
    print(f"# {dev.platform} {dev.device_kind}, jax {jax.__version__}: {args.variant}, {batch['value'].shape[0]} pairs "
          f"x {batch['pixels'].shape[1]} images of a real rollout, anchor drift {args.drift:g}")
    print("| parameter group | bf16: cosine | bf16: relative distance | another key: cosine "
          "| another key: relative distance |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name in g32:
        print(f"| {name} | " + " | ".join(f"{d[name][0]:.4f} | {d[name][1]:.2e}" for d in (d16, d_other)) + " |")
    print("\n| loss term | fp32 | bf16 | relative difference |")
    print("| --- | ---: | ---: | ---: |")
    for name in sorted(met32):
        a, b = float(np.asarray(met32[name]).mean()), float(np.asarray(met16[name]).mean())
        print(f"| {name} | {a:.6g} | {b:.6g} | {abs(b - a) / max(abs(a), 1e-30):.2e} |")


if __name__ == "__main__":
    main()
