"""End-to-end training throughput of a preset: env steps/s of whole iterations, compile time.

Runs ``--chunks`` compiled chunks of ``make_train(cfg)`` (rollout with rendering, GAE, all
epochs and minibatches) and reports the steady state and the extrapolated wall-clock of the
preset's full budget (compile included).

    python bench/train_throughput.py --preset paper --variant trvae --agents 4
    python bench/train_throughput.py --variant trvae --strided-conv direct --set flat_optimizer=false   # the learner's older forms
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from trvae_jax import config, networks  # noqa: E402
from trvae_jax.trainer import make_train, seed_keys  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--variant", default="trvae")
    ap.add_argument("--task", default="flock")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--action", default="PID", help="the action layer: PID, DYN, RPM, ONE_D_DYN, ...")
    ap.add_argument("--num-seeds", type=int, default=1)
    ap.add_argument("--iters-per-chunk", type=int, default=2)
    ap.add_argument("--chunks", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="sets",
                    help="any config field as train.py takes it, e.g. ppo.ppo_epoch=1, env.solver_iterations=4")
    ap.add_argument("--strided-conv", default=networks.STRIDED_CONV, choices=networks.STRIDED_CONV_FORMS,
                    help="networks.STRIDED_CONV: the GPU form of the image trunk's strided convolutions")
    args = ap.parse_args(argv)
    networks.STRIDED_CONV = args.strided_conv  # read when the chunk is traced
    cfg = config.make_config(args.preset, variant=args.variant, task=args.task, agents=args.agents, action=args.action,
                             num_seeds=args.num_seeds,
                             **config.merge({"log": {"iters_per_chunk": args.iters_per_chunk}}, config.parse_sets(args.sets)))
    tr = make_train(cfg)
    r = tr.init_seeds(seed_keys(cfg))
    t0 = time.perf_counter()
    chunk = tr.chunk.lower(r).compile()
    comp = time.perf_counter() - t0
    times = []
    for _ in range(args.chunks):
        t0 = time.perf_counter()
        r, m = chunk(r)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    dt = float(np.median(times[1:] if len(times) > 1 else times))
    steps = cfg.steps_per_iteration * args.iters_per_chunk * cfg.num_seeds
    full = comp + cfg.num_iterations / args.iters_per_chunk * dt
    dev = jax.devices()[0].device_kind
    print(f"{dev}: {args.preset} {args.variant} set={args.sets} strided_conv={args.strided_conv} {args.task} {args.action} N={args.agents} seeds={cfg.num_seeds} E={cfg.ppo.num_envs} "
          f"T={cfg.ppo.num_steps}: compile {comp:.1f} s, {dt / args.iters_per_chunk:.2f} s per iteration, "
          f"{steps / dt:,.0f} env steps/s (all seeds); full budget {cfg.budget:,} steps/seed = {cfg.num_iterations} "
          f"iterations: {full / 60:.1f} min extrapolated (chunk times {[round(t, 2) for t in times]}); "
          f"value loss finite: {bool(np.isfinite(np.asarray(m['value_loss'])).all())}", flush=True)


if __name__ == "__main__":
    main()
