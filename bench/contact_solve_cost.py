"""What the closed-form contact solve costs in the state-only scene's steady state (``backend="jax_contacts"``).

The batch of E envs first runs ``--warmup`` env steps of random PID actions (drones on the ground
and against each other: an active row in most envs), then, at that state:

* the env step (``step_batch``: action layer + 5 physics steps) in ms per batch step;
* ``contacts.drone_steps`` (the 5 physics steps) with the Newton and line-search iteration counts
  varied, so the rows' differences split the solve; 5 free-flight steps beside them;
* XLA's cost analysis of one physics step with every row active, per env: flops and bytes of
  memory traffic without a Newton step and with one (a ``scan`` body counts once in it, so more
  iterations add nothing there).

    python bench/contact_solve_cost.py --envs 1024
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from envs.maqc import contacts, dynamics  # noqa: E402
from envs.maqc import rotation as rot  # noqa: E402


def _median_s(f, *args, repeats=5):
    jax.block_until_ready(f(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def _solve_only(lay, c, d, rpm, iterations, ls_iterations):
    """One physics step's collide, rows and solve with every row active (distances shifted by 1 cm)."""
    ft = d.pos.dtype
    r_d = rot.quat_to_mat(d.quat)
    x = jnp.concatenate([jnp.zeros((1, 3), ft), d.pos])
    mat = jnp.concatenate([jnp.eye(3, dtype=ft)[None], r_d])
    qvel = jnp.concatenate([jnp.zeros((1, 6), ft), jnp.concatenate([d.vel, rot.mat_t_vec(r_d, d.ang_vel)], -1)])
    acc_d, w_dot_b = dynamics.free_accelerations(d, rpm, c, "PYB")
    acc0 = jnp.concatenate([jnp.zeros((1, 6), ft), jnp.concatenate([acc_d, w_dot_b], -1)])
    dist, point, frame = contacts.collide(lay, c, x, mat)
    rw = contacts.rows(lay, x, mat, qvel, dist - 0.01, point, frame)
    return contacts.solve(lay, rw, acc0, iterations, ls_iterations)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=1024)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=200, help="random-action env steps before the timings")
    args = ap.parse_args(argv)
    e, n = args.envs, args.agents
    env = envs.make("flock", n, "PID", backend="jax_contacts", obs="kin")
    lay, c = env._contacts, env.c

    def run(s, key, steps):
        def body(s, k):
            a = jax.random.uniform(k, (e, n, env.action_size), minval=-1.0, maxval=1.0)
            return env.step_batch(s, a), ()
        return jax.lax.scan(body, s, jax.random.split(key, steps))[0]

    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), e))
    s = jax.jit(lambda s, k: run(s, k, args.warmup))(s, jax.random.PRNGKey(1))
    dev = jax.devices()[0]
    print(f"# device: {dev.platform} {dev.device_kind}, jax {jax.__version__}, N = {n}, E = {e}, "
          f"after {args.warmup} random-action env steps")
    steps = 20
    t = _median_s(jax.jit(lambda s, k: run(s, k, steps)), s, jax.random.PRNGKey(2), repeats=3)
    print(f"env step: {t / steps * 1e3:.2f} ms per batch step, {e * steps / t:,.0f} env steps/s")
    drones = s.drones
    rpm = jnp.full((e, n, 4), c.hover_rpm, drones.pos.dtype)

    def free(d, r):
        zero = jnp.zeros_like(d.pos)
        for _ in range(c.aggr_phy_steps):
            d = dynamics.pyb_step(d, r, c, "PYB", contact_force=zero, contact_torque_b=zero)
        return d

    print(f"| Newton iterations, line-search iterations | ms per batch step ({c.aggr_phy_steps} physics steps) |")
    print("| --- | ---: |")
    print(f"| free flight alone | {_median_s(jax.jit(jax.vmap(free)), drones, rpm) * 1e3:.1f} |")
    with jax.default_matmul_precision("highest"):  # as step_batch runs them
        for it, ls in [(0, 0), (1, 0), (1, 4), (2, 4)]:
            f = jax.vmap(lambda d, r, it=it, ls=ls: contacts.drone_steps(
                lay, c, d, r, "PYB", it, ls, c.aggr_phy_steps, ("envs",))[0], axis_name="envs")
            print(f"| {it}, {ls} | {_median_s(jax.jit(f), drones, rpm) * 1e3:.1f} |")
        for it in (0, 1):
            f = jax.vmap(lambda d, r, it=it: _solve_only(lay, c, d, r, it, 0))
            cost = jax.jit(f).lower(drones, rpm).compile().cost_analysis()
            cost = cost[0] if isinstance(cost, list) else cost
            print(f"one physics step, every row active, {it} Newton step(s): {cost.get('flops', 0) / e:,.0f} flops "
                  f"and {cost.get('bytes accessed', 0) / e:,.0f} bytes per env")


if __name__ == "__main__":
    main()
