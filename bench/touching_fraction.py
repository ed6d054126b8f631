"""The share of envs whose drones touch something (a contact row at distance <= 0) after each env
step, under random actions, in the closed form's drones-only scene: what ``compact_contacts``'
sub-batch has to hold (docs/benchmarks.md, "The touching envs' sub-batch").

    python bench/touching_fraction.py --envs 256 --steps 400
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from envs.maqc import contacts  # noqa: E402
from envs.maqc import rotation as rot  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=256)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--action", default="PID")
    args = ap.parse_args(argv)
    env = envs.make("flock", args.agents, args.action, obs="kin", backend="jax_contacts")
    lay, e = env._contacts, args.envs

    def touching(d):
        x = jnp.concatenate([jnp.zeros((1, 3), d.pos.dtype), d.pos])
        mat = jnp.concatenate([jnp.eye(3, dtype=d.pos.dtype)[None], rot.quat_to_mat(d.quat)])
        return jnp.any(contacts.collide(lay, env.c, x, mat)[0] <= 0)

    def run(s, key):
        def body(s, k):
            a = jax.random.uniform(k, (e, env.num_agents, env.action_size), minval=-1.0, maxval=1.0)
            s = env.step_batch(s, a)
            return s, jnp.mean(jax.vmap(touching)(s.drones))
        return jax.lax.scan(body, s, jax.random.split(key, args.steps))[1]

    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), e))
    share = np.asarray(jax.jit(run)(s, jax.random.PRNGKey(1)))
    print(f"# {jax.devices()[0].device_kind}, E = {e}, N = {args.agents}, {args.action}, random actions")
    print("| env steps | share of envs touching (mean, max) |")
    print("| --- | ---: |")
    for lo in range(0, args.steps, max(1, args.steps // 8)):
        part = share[lo : lo + max(1, args.steps // 8)]
        print(f"| {lo + 1}-{lo + len(part)} | {part.mean():.3f}, {part.max():.3f} |")


if __name__ == "__main__":
    main()
