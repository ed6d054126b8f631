"""MAQC env throughput: env steps/s and drone steps/s for E parallel envs x N drones.

One env step = action layer + 5 physics steps (1/240 s each). Actions are drawn on the device
inside the compiled ``lax.scan``; compile time is reported separately from the steady state.

    python bench/env_throughput.py                       # the issue's grid, PID, KIN obs
    python bench/env_throughput.py --envs 64 --agents 4 --variants sphere,cylinder,none,nocontact,jax
    python bench/env_throughput.py --envs 32768 --agents 4 --variants jax_contacts --touching-ratio 4,2

Variants: ``sphere`` (default env), ``cylinder`` (exact cylinder drone-drone proxy), ``none``
(no drone-drone pairs, ground contacts only), ``nocontact`` (MJX with contacts disabled),
``jax`` (pure-JAX integrator, no MJX), ``landmarks`` (the vision scene's physics with the env's
defaults: 4 landmarks resting on the ground, state observations, no camera), ``landmarks_nopair``
(the same without the drone-landmark pairs: what those candidate pairs cost), ``landmarks_mjx``
(the landmarks with ``mjx.forward`` as is, ``contact_solve="mjx"``), ``landmarks_blocks`` (the
mass matrix and Newton Hessian by body blocks, ``contact_solve="blocks"``, the default; the hub's
Cholesky by the solver library), ``landmarks_blocked`` (the same with the hub factorised 6 x 6
block by block, ``BlockPlan.hub_solve="blocked"``), ``landmarks_mjxrows`` (the block solve with
MJX's own ``make_constraint`` instead of the contact rows built from static bodies),
``landmarks_sleep`` (the landmarks with ``sleeping_landmarks``: once they rest and while no drone
is near, the drones step in the drones-only scene; the untimed warm-up call lets them settle),
``jax_contacts`` and ``landmarks_jax_contacts`` (no MJX: the contacts in closed form,
``backend="jax_contacts"``, without and with the landmarks), ``jax_contacts_all`` (the same
without ``compact_contacts``: every env of the batch solves once one touches), ``landmarks_jax_contacts_sleep``
(the closed form with ``sleeping_landmarks``), ``landmarks_jax_contacts_sleep_all`` (the same
without ``compact_contacts``).
Envs step through ``env.step_batch`` (``vmap(env.step)`` with batch-level branches).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import envs  # noqa: E402
from envs.maqc.options import EnvOptions  # noqa: E402

VARIANTS = {
    "sphere": dict(),
    "cylinder": dict(drone_collision="cylinder"),
    "none": dict(drone_collision="none"),
    "nocontact": dict(drone_collision="none", _contacts=False),
    "jax": dict(backend="jax"),
    "landmarks": dict(landmarks=True),
    "landmarks_mjx": dict(landmarks=True, contact_solve="mjx"),
    "landmarks_nopair": dict(landmarks=True, _drone_landmark=False),
    "landmarks_blocks": dict(landmarks=True, contact_solve="blocks"),
    "landmarks_blocked": dict(landmarks=True, contact_solve="blocks", _hub_solve="blocked"),
    "landmarks_mjxrows": dict(landmarks=True, contact_solve="blocks", _mjx_rows=True),
    "landmarks_sleep": dict(landmarks=True, sleeping_landmarks=True),
    "jax_contacts": dict(backend="jax_contacts"),
    "jax_contacts_all": dict(backend="jax_contacts", compact_contacts=False),
    "landmarks_jax_contacts": dict(landmarks=True, backend="jax_contacts"),
    "landmarks_jax_contacts_sleep": dict(landmarks=True, backend="jax_contacts", sleeping_landmarks=True),
    "landmarks_jax_contacts_sleep_all": dict(landmarks=True, backend="jax_contacts", sleeping_landmarks=True,
                                             compact_contacts=False),
}


def _reput(env):
    """Upload a modified ``env.mj_model`` again (and redo the block plan, which depends on it)."""
    from mujoco import mjx

    from envs.maqc import contact_solver

    env.mjx_model = mjx.put_model(env.mj_model, impl="jax")
    if env.cfg.contact_solve == "blocks":
        hub_solve = env.block_plan.hub_solve if env.block_plan else "library"
        env.block_plan = contact_solver.plan_for(env.mj_model, env.num_agents)
        if env.block_plan:
            env.block_plan = dataclasses.replace(env.block_plan, hub_solve=hub_solve)
    return env


def make_env(task, n, action, variant, jacobian, **options):
    """The env of a ``VARIANTS`` entry; ``options``: further env options (``sub_batch_ratio``)."""
    opts = {**VARIANTS[variant], **options}
    opts.setdefault("obs", "kin")  # state observations: physics throughput (the camera has its own bench)
    contacts = opts.pop("_contacts", True)
    drone_landmark = opts.pop("_drone_landmark", True)
    hub_solve = opts.pop("_hub_solve", None)
    mjx_rows = opts.pop("_mjx_rows", False)
    if opts.get("backend") != "jax":
        opts["jacobian"] = jacobian
    env = envs.make(task, n, action, **opts)
    if not contacts:  # same model with MuJoCo's contact flag off
        import mujoco

        env.mj_model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        _reput(env)
    if not drone_landmark:  # landmarks keep the ground (its conaffinity has bit 4), lose the drones
        from envs.maqc.constants import LANDMARK_NAMES

        for name in LANDMARK_NAMES:
            env.mj_model.geom(name).conaffinity = 0
        _reput(env)
    if hub_solve:
        env.block_plan = dataclasses.replace(env.block_plan, hub_solve=hub_solve)
    if mjx_rows:
        env.block_plan = dataclasses.replace(env.block_plan, contact_bodies=None)
    return env


def set_solver(env, solver=None, iterations=None, ls_iterations=None):
    """Re-put the env's MJX model with another constraint solver ('newton' / 'cg') or iteration counts."""
    import mujoco

    opt = env.mj_model.opt
    if solver:
        opt.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}[solver.lower()]
    if iterations:
        opt.iterations = iterations
    if ls_iterations:
        opt.ls_iterations = ls_iterations
    return _reput(env)


def bench(env, num_envs, steps, repeats, warmup):
    """Env steps/s of ``steps``-step calls, timed after ``warmup`` untimed env steps (whole calls).

    The state runs on from call to call. Without the warm-up a short call at a large E times only
    the first steps after the reset, where no drone touches anything yet and the closed-form
    contacts skip their solve: far faster than the steady state (docs/benchmarks.md, 2026-12-24)."""
    step = env.step_batch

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
    s = s0
    for w in range(max(1, -(-warmup // steps))):  # warm-up: the compiled call itself, then the steady state
        s = compiled(s, jax.random.PRNGKey(100 + w))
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
    ap.add_argument("--steps", type=int, default=0, help="env steps per timed call (0: auto, at least 50)")
    ap.add_argument("--warmup", type=int, default=200,
                    help="untimed env steps before the timed calls (whole calls; at least one call)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--task", default="flock")
    ap.add_argument("--action", default="PID")
    ap.add_argument("--variants", default="sphere")
    ap.add_argument("--jacobian", default="auto")
    ap.add_argument("--solver", default=None, help="MJX constraint solver: newton (the env's) or cg")
    ap.add_argument("--iterations", type=int, default=None, help="solver iterations (env default 2)")
    ap.add_argument("--ls-iterations", type=int, default=None, help="line-search iterations (env default 4)")
    ap.add_argument("--touching-ratio", default=str(EnvOptions.sub_batch_ratio),
                    help="comma-separated: the env option sub_batch_ratio, the ratio between the sizes of the "
                         "sub-batches of the touching (and the awake) envs")
    ap.add_argument("--json", default=None, help="append results as JSON lines to this file")
    args = ap.parse_args(argv)
    ratios = [int(r) if r.strip().isdigit() else 0 for r in args.touching_ratio.split(",")]
    if min(ratios) < 2:
        ap.error(f"--touching-ratio: each ratio must be an integer >= 2, got {args.touching_ratio!r}")
    dev = jax.devices()[0]
    print(f"# device: {dev.platform} {dev.device_kind}, jax {jax.__version__}, task {args.task}, action {args.action}, "
          f"jacobian {args.jacobian}, solver {args.solver or 'newton'} {args.iterations or 'default'} x "
          f"{args.ls_iterations or 'default'}", flush=True)
    print("| variant | N | E | touching ratio | env steps/s | drone steps/s | compile s |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |", flush=True)
    for variant, ratio in ((v, r) for v in args.variants.split(",") for r in ratios):
        for n in map(int, args.agents.split(",")):
            env = make_env(args.task, n, args.action, variant, args.jacobian, sub_batch_ratio=ratio)
            if args.solver or args.iterations or args.ls_iterations:
                env = set_solver(env, args.solver, args.iterations, args.ls_iterations)
            for e in map(int, args.envs.split(",")):
                steps = args.steps or max(50, min(200, 200_000 // (e * n)))
                try:
                    comp, sps, finite = bench(env, e, steps, args.repeats, args.warmup)
                except Exception as err:  # report and go on (e.g. out of memory)
                    print(f"| {variant} | {n} | {e} | {ratio} | failed: {type(err).__name__}: {str(err)[:80]} | | |",
                          flush=True)
                    continue
                flag = "" if finite else " (non-finite!)"
                print(f"| {variant} | {n} | {e} | {ratio} | {sps:,.0f}{flag} | {sps * n:,.0f} | {comp:.1f} |", flush=True)
                if args.json:
                    with open(args.json, "a") as f:
                        f.write(json.dumps(dict(device=dev.device_kind, variant=variant, agents=n, envs=e, steps=steps,
                                                touching_ratio=ratio,
                                                env_steps_per_s=sps, compile_s=comp, action=args.action)) + "\n")


if __name__ == "__main__":
    main()
