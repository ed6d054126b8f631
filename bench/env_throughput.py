"""MAQC env throughput: env steps/s and drone steps/s for E parallel envs x N drones.

One env step = action layer + 5 physics steps (1/240 s each). Actions are drawn on the device
inside the compiled ``lax.scan``; compile time is reported separately from the steady state.

    python bench/env_throughput.py                       # the issue's grid, PID, KIN obs
    python bench/env_throughput.py --envs 64 --agents 4 --variants sphere,cylinder,none,nocontact,jax

Variants: ``sphere`` (default env), ``cylinder`` (exact cylinder drone-drone proxy), ``none``
(no drone-drone pairs, ground contacts only), ``nocontact`` (MJX with contacts disabled),
``jax`` (pure-JAX integrator, no MJX).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402

VARIANTS = {
    "sphere": dict(),
    "cylinder": dict(drone_collision="cylinder"),
    "none": dict(drone_collision="none"),
    "nocontact": dict(drone_collision="none", _contacts=False),
    "jax": dict(backend="jax"),
}


def make_env(task, n, action, variant, jacobian):
    opts = dict(VARIANTS[variant])
    opts.setdefault("obs", "kin")  # state observations: physics throughput (the camera has its own bench)
    contacts = opts.pop("_contacts", True)
    if opts.get("backend") != "jax":
        opts["jacobian"] = jacobian
    env = envs.make(task, n, action, **opts)
    if not contacts:  # same model with MuJoCo's contact flag off
        from mujoco import mjx

        import mujoco

        env.mj_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        env.mjx_model = mjx.put_model(env.mj_model, impl="jax")
    return env


def bench(env, num_envs, steps, repeats):
    step = jax.vmap(env.step)

    def run(s, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.num_agents, env.action_size), minval=-1.0, maxval=1.0)
            return step(s, a), ()

        s, _ = jax.lax.scan(body, s, jax.random.split(key, steps))
        return s

    s0 = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    t0 = time.perf_counter()
    compiled = jax.jit(run, donate_argnums=0).lower(s0, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    s = compiled(s0, jax.random.PRNGKey(1))  # warm-up
    jax.block_until_ready(s)
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        s = compiled(s, jax.random.PRNGKey(2 + r))
        jax.block_until_ready(s)
        times.append(time.perf_counter() - t0)
    best = sorted(times)[len(times) // 2]  # median
    finite = bool(jnp.all(jnp.isfinite(s.drones.pos)))
    return compile_s, num_envs * steps / best, finite


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", default="1,64,1024,8192")
    ap.add_argument("--agents", default="4,7,16")
    ap.add_argument("--steps", type=int, default=0, help="env steps per timed call (0: auto)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--task", default="flock")
    ap.add_argument("--action", default="PID")
    ap.add_argument("--variants", default="sphere")
    ap.add_argument("--jacobian", default="auto")
    ap.add_argument("--json", default=None, help="append results as JSON lines to this file")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"# device: {dev.platform} {dev.device_kind}, jax {jax.__version__}, task {args.task}, action {args.action}", flush=True)
    print("| variant | N | E | env steps/s | drone steps/s | compile s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |", flush=True)
    for variant in args.variants.split(","):
        for n in map(int, args.agents.split(",")):
            env = make_env(args.task, n, args.action, variant, args.jacobian)
            for e in map(int, args.envs.split(",")):
                steps = args.steps or max(8, min(200, 200_000 // (e * n)))
                try:
                    comp, sps, finite = bench(env, e, steps, args.repeats)
                except Exception as err:  # report and go on (e.g. out of memory)
                    print(f"| {variant} | {n} | {e} | failed: {type(err).__name__}: {str(err)[:80]} | | |", flush=True)
                    continue
                flag = "" if finite else " (non-finite!)"
                print(f"| {variant} | {n} | {e} | {sps:,.0f}{flag} | {sps * n:,.0f} | {comp:.1f} |", flush=True)
                if args.json:
                    with open(args.json, "a") as f:
                        f.write(json.dumps(dict(device=dev.device_kind, variant=variant, agents=n, envs=e, steps=steps,
                                                env_steps_per_s=sps, compile_s=comp, action=args.action)) + "\n")


if __name__ == "__main__":
    main()
