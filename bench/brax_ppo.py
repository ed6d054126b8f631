"""Brax's own PPO on MAQC (``envs.adapters.BraxEnv``): an independent trainer as a cross-check.

Brax's ``ppo.train`` treats the swarm as one centralised agent (the N agents' KIN observations
concatenated, the N actions as one vector) on the same env as our MAPPO (same physics, PID
layer, rewards, episode end). If the env or our learner were wrong in a way that makes Flock-PID
easy or hard, an unrelated PPO would disagree with our MAPPO-TrueState curve. Prints one line per
Brax evaluation (deterministic policy, ``num_eval_envs`` episodes from the fixed reset) and the
wall-clock; the PPO settings below are printed too (MAPPO's where Brax has the same knob).

    python bench/brax_ppo.py --steps 2000000              # Flock-PID, 4 agents, fresh controllers
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="flock")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--action", default="PID")
    ap.add_argument("--steps", type=int, default=2_000_000, help="env steps (Brax num_timesteps)")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--unroll", type=int, default=50, help="unroll_length")
    ap.add_argument("--evals", type=int, default=21, help="num_evals (the first is before training)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--carry-controller", action="store_true",
                    help="keep the PID state over resets (the original); default fresh controllers")
    args = ap.parse_args(argv)

    from envs import adapters  # first: it imports MJX without MJX's optional-Warp notices

    ppo = importlib.import_module("brax.training.agents.ppo.train")

    if not hasattr(jax, "device_put_replicated"):  # brax 0.14.2's PPO calls it; jax 0.10 removed it
        jax.device_put_replicated = lambda x, devices: jax.tree.map(
            lambda y: jax.numpy.broadcast_to(y, (len(devices),) + np.shape(y)), x)
    env = adapters.BraxEnv(args.task, args.agents, args.action, reset_controller=not args.carry_controller)
    settings = dict(
        num_timesteps=args.steps, episode_length=env.env.episode_steps, num_envs=args.envs,
        unroll_length=args.unroll, batch_size=args.envs, num_minibatches=4, num_updates_per_batch=5,
        learning_rate=5e-4, entropy_cost=1e-2, discounting=0.99, gae_lambda=0.95, clipping_epsilon=0.2,
        max_grad_norm=0.5, normalize_observations=True, reward_scaling=0.1, num_evals=args.evals,
        num_eval_envs=4, deterministic_eval=True, seed=args.seed)
    dev = jax.devices()[0]
    print(f"# brax PPO on {args.task}, {args.agents} agents, {args.action}, "
          f"{'carried' if args.carry_controller else 'fresh'} controllers; device {dev.platform} {dev.device_kind}, "
          f"jax {jax.__version__}", flush=True)
    print("# " + ", ".join(f"{k}={v}" for k, v in settings.items()), flush=True)
    print("| env steps | deterministic eval return | wall s |\n| ---: | ---: | ---: |", flush=True)
    t0 = time.perf_counter()

    def progress(step, metrics):
        print(f"| {step:,} | {float(metrics['eval/episode_reward']):.1f} | {time.perf_counter() - t0:.0f} |", flush=True)

    ppo.train(environment=env, progress_fn=progress, **settings)
    print(f"# total {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
