"""Behaviour-clone the scripted closed-loop flight into a truestate policy export (a warm start).

On the DYN and RPM layers MAPPO on the true state learns to put the drones on the ground
(docs/results.md), while a closed loop flies those layers under the preset's exploration noise
(``bench/scripted_flight.py --noise``). Training from a clone of that closed loop tells the two
remaining explanations apart:

* MAPPO cannot *find* attitude feedback from its open-loop start (an exploration problem): then,
  started from a policy that already flies, it keeps flying and improves;
* MAPPO's update *loses* a flying policy (a learner problem on this layer): then it falls back
  to the ground from there as well.

Per seed: (1) roll the scripted closed loop of ``bench/scripted_flight.py`` (the DSL PID inverted
into the layer's action, waypoint reach 2, in the box unless ``--no-box``) with N(0, ``--noise``^2)
added to its actions, so that the states cover the perturbed ones a noisy policy visits, and
record (the drone's state observation, the script's action there); (2) fit the mean of that
seed's freshly initialised truestate actor (the preset's MLP and std) to it by MSE with Adam. The
seeds' clones go into one policy export at ``--out`` (``policy/`` as a run writes it), and
training starts from it through ``init_policy`` as any run does, seed ``s`` from clone ``s``:

    python bench/script_clone.py --action DYN --state-obs kin --seeds 5 --out runs/clone-flock-DYN-kin
    python train.py --action DYN --variant truestate --set env.state_obs=kin \\
        --set init_policy=runs/clone-flock-DYN-kin --total-steps 1000000 --seed 0 --run-dir runs/warm-flock-DYN-kin-s0

The script needs each drone's angular velocity, which KIN keeps only as a direction, so
``--state-obs full`` (20 values, its magnitude included) fits better; KIN is Table 1's observation.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from bench import scripted_flight  # noqa: E402
from trvae_jax import checkpoint, config  # noqa: E402
from trvae_jax.model import mlp_nets  # noqa: E402
from trvae_jax.trainer import make_env, make_train, seed_keys  # noqa: E402


def collect(env, layer: str, episodes: int, noise: float, reach: float, key, box: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(state observations [M, S], the script's actions there [M, A], clipped to the box if ``box``)
    over ``episodes`` noisy episodes of the scripted closed loop from the deterministic reset."""
    act = scripted_flight.script(env, layer, reach, box)

    def step(carry, k):
        s, ctrl = carry
        ctrl, label, _ = act(s, ctrl)
        s2 = env.step(s, label + noise * jax.random.normal(k, label.shape, label.dtype))
        return (s2, ctrl), (s.obs.state, label)

    def episode(k):
        s0 = env.reset(jax.random.PRNGKey(0))
        _, (obs, label) = jax.lax.scan(step, (s0, s0.ctrl), jax.random.split(k, env.episode_steps))
        return obs, label

    obs, label = jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))
    return np.asarray(obs).reshape(-1, obs.shape[-1]), np.asarray(label).reshape(-1, label.shape[-1])


def fit_actor(actor, params, obs: np.ndarray, label: np.ndarray, steps: int, key, lr: float = 1e-3,
              batch: int = 4096) -> tuple[dict, float]:
    """The actor's params with its mean fitted to ``label`` by MSE (Adam); the final MSE over all."""
    opt = optax.adam(lr)
    obs, label = jnp.asarray(obs), jnp.asarray(label)

    def mse(p, x, y):
        return jnp.mean((actor.apply(p, x)[0] - y) ** 2)

    @jax.jit
    def update(carry, k):
        p, o = carry
        idx = jax.random.randint(k, (batch,), 0, obs.shape[0])
        loss, g = jax.value_and_grad(mse)(p, obs[idx], label[idx])
        upd, o = opt.update(g, o, p)
        return (optax.apply_updates(p, upd), o), loss

    (params, _), _ = jax.lax.scan(update, (params, opt.init(params)), jax.random.split(key, steps))
    return params, float(mse(params, obs, label))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="flock")
    ap.add_argument("--action", default="DYN", choices=("DYN", "RPM"))
    ap.add_argument("--state-obs", default="full", choices=("kin", "full"))
    ap.add_argument("--noise", type=float, default=0.366, help="std of the noise on the script's actions while collecting")
    ap.add_argument("--no-box", action="store_true",
                    help="clone the script's unclipped actions (RPM: within the box it cannot answer the noise)")
    ap.add_argument("--episodes", type=int, default=64, help="scripted episodes to clone, per seed")
    ap.add_argument("--fit-steps", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0, help="the first seed")
    ap.add_argument("--seeds", type=int, default=1, help="clones, of seeds --seed ... --seed + --seeds - 1")
    ap.add_argument("--out", required=True, help="where the policy export goes (refused if it holds one)")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.fit_steps < 1 or args.seeds < 1 or args.noise < 0:
        ap.error("--episodes, --fit-steps and --seeds must be >= 1, --noise >= 0")
    if os.path.exists(os.path.join(args.out, "policy")):
        ap.error(f"--out {args.out} already holds a policy export: choose another folder or remove it")

    cfg = config.make_config("paper", task=args.task, action=args.action, variant="truestate", seed=args.seed,
                             num_seeds=args.seeds, env={"state_obs": args.state_obs})
    tr = make_train(cfg)
    env = make_env(cfg, auto_reset=False)
    actor, _ = mlp_nets(cfg, env.action_size)
    runner = tr.init_seeds(seed_keys(cfg))
    clones = []
    for k in range(args.seeds):
        seed = args.seed + k
        t0 = time.time()
        obs, label = collect(env, args.action, args.episodes, args.noise, 2.0, jax.random.PRNGKey(seed + 100),
                             box=not args.no_box)
        fresh = jax.tree.map(lambda x, k=k: x[k], runner.train.params["actor"])
        cloned, err = fit_actor(actor, fresh, obs, label, args.fit_steps, jax.random.PRNGKey(seed + 200))
        clones.append(cloned)
        print(f"seed {seed}: {obs.shape[0]} (state, action) pairs, {100 * np.mean(np.abs(label) >= 1.0):.1f} % of the "
              f"components at or beyond the box; clone MSE {err:.4f} against the actions' variance "
              f"{float(np.mean(np.var(label, axis=0))):.4f} ({time.time() - t0:.0f} s)", flush=True)
    params = {**runner.train.params, "actor": jax.tree.map(lambda *xs: jnp.stack(xs), *clones)}
    ev = np.asarray(tr.evaluate(params, jax.random.split(jax.random.PRNGKey(cfg.seed + 10_000), args.seeds))[0]).mean(axis=1)
    print("the clones' deterministic returns: " + ", ".join(f"{x:.2f}" for x in ev))
    out = checkpoint.export_policy(args.out, params, cfg, env.action_size)
    print(f"wrote {out}; train from it with --set init_policy={args.out} (and --set env.state_obs={args.state_obs})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
