"""Train MAPPO with a representation variant on MAQC: ``python train.py --task flock --agents 7``.

Defaults are the paper preset (TRVAE, PID, 2M env steps for flock, 1M for leader-follower).
``--preset cpu-smoke`` finishes in a minute or two on a laptop CPU; ``--preset throughput`` is
for GPUs. Any config field is set with ``--set NAME=VALUE`` (``--set repr.beta2=1e-5 --set
env.reset_controller=true``). Every run directory holds config.json, metrics.jsonl,
checkpoints/ and policy/. ``--grid repr.beta2=0,1e-6`` trains a sweep in one program
(``trvae_jax/sweep.py``): one run directory per grid point under ``--run-dir``.
"""

from __future__ import annotations

import argparse
import sys


def parse(argv=None) -> tuple[argparse.Namespace, argparse.ArgumentParser]:
    from envs.maqc.options import CONTACT_SOLVES
    from trvae_jax import variants
    from trvae_jax.config import PRECISIONS, PRESETS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--task", default="flock", help="flock or leader-follower")
    ap.add_argument("--agents", type=int, default=4, help="number of drones (agent 0 is the leader)")
    ap.add_argument("--action", default="PID", help="action layer: PID, DYN or RPM (the paper's cells), or ONE_D_PID, ONE_D_DYN, "
                    "ONE_D_RPM (one value per drone, the same for its four motors: the original MA2CL configs' default)")
    ap.add_argument("--variant", default="trvae", help=f"representation: {', '.join(variants.names())}; several "
                    "(pixels,ae,vae) train one after another as with --seeds, --run-dir holding {variant}")
    ap.add_argument("--preset", default="paper", help=f"named defaults: {', '.join(PRESETS)}")
    ap.add_argument("--num-seeds", type=int, default=1, help="seeds trained in one program (vmapped)")
    ap.add_argument("--seed", type=int, default=0, help="seed s uses PRNGKey(seed + s)")
    ap.add_argument("--seeds", default=None, metavar="S1,S2,...",
                    help="one-seed runs one after another in this process, each program compiled once: one run dir "
                         "each, --run-dir with {seed} in it (runs/flock-s{seed}); with several --variant's, seed by "
                         "seed (every variant's seed 2, then seed 3); --time-limit is theirs together, --resume "
                         "continues those with a checkpoint and starts the others")
    ap.add_argument("--total-steps", type=int, default=None, help="env steps per seed (default: the preset's / the task's)")
    ap.add_argument("--num-envs", type=int, default=None, help="parallel envs per seed (E)")
    ap.add_argument("--num-steps", type=int, default=None, help="rollout length per iteration (T)")
    ap.add_argument("--ppo-epoch", type=int, default=None)
    ap.add_argument("--num-mini-batch", type=int, default=None)
    ap.add_argument("--beta1", type=float, default=None, help="repr.beta1: KL to the prior (VAE, TRVAE; default 1e-7)")
    ap.add_argument("--beta2", type=float, default=None, help="repr.beta2: KL to the previous encoder (TRVAE; default 1e-6)")
    ap.add_argument("--obs-noise", default=None, help="env.obs_noise, the noisy-observation experiment: none, shared or agent")
    ap.add_argument("--obs-noise-std", default=None, metavar="SIGMAS",
                    help="env.obs_noise_std: comma-separated sigmas (one for shared, one per agent; default 10)")
    ap.add_argument("--reset-controller", action="store_true",
                    help="env.reset_controller: zero the PID controllers at every reset (the original never does)")
    ap.add_argument("--solver-iterations", type=int, default=None, help="env.solver_iterations: Newton iterations of the contact solve, closed form's or MJX's (default 2)")
    ap.add_argument("--ls-iterations", type=int, default=None, help="env.ls_iterations: line-search iterations of the contact solve (default 4)")
    ap.add_argument("--contact-solve", choices=CONTACT_SOLVES, default=None,
                    help="env.contact_solve, with --set env.backend=mjx: blocks (default, by body blocks) or mjx "
                         "(mjx.forward as is)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="sets",
                    help="any config field by its dotted name, e.g. ppo.actor_lr=1e-3, repr.rl_latent=mean, "
                         "env.reset_controller=true, log.eval_episodes=4 (repeatable; applied last)")
    ap.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2,...", dest="grid",
                    help="a sweep in one program: every value (x every other --grid's) x --num-seeds seeds, one run "
                         "dir per point under --run-dir (trvae_jax/sweep.py lists the fields that can vary)")
    ap.add_argument("--iters-per-chunk", type=int, default=None, help="iterations per compiled chunk / console line")
    ap.add_argument("--eval-every", type=int, default=None, help="deterministic evaluation every k iterations (0: never)")
    ap.add_argument("--tensorboard", action="store_true", help="also write TensorBoard events to <run-dir>/tb")
    ap.add_argument("--devices", default=None, metavar="N|all",
                    help="spread the one program over N local devices (default 1; trvae_jax/parallel.py)")
    ap.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                    help="several processes (hosts): process 0's address; with --num-processes and --process-id, "
                         "--devices then counts the devices of all processes (trvae_jax/parallel.py)")
    ap.add_argument("--num-processes", type=int, default=None, help="processes of a multi-process run")
    ap.add_argument("--process-id", type=int, default=None, help="this process's index, 0 .. --num-processes - 1")
    ap.add_argument("--device-mode", choices=("data", "members"), default=None,
                    help="data: each seed's envs split over the devices (default); members: the seeds split")
    ap.add_argument("--precision", choices=PRECISIONS, default=None,
                    help="bf16: the image networks compute in bfloat16 (params, optimiser, losses float32); default fp32")
    ap.add_argument("--time-limit", type=float, default=None, metavar="SECONDS",
                    help="log.time_limit_s: stop cleanly with a checkpoint before this many seconds; --resume continues")
    ap.add_argument("--run-dir", default=None, help="default: runs/<task>-<agents>a-<variant>-<time>")
    ap.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --run-dir")
    ap.add_argument("--overwrite", action="store_true", help="replace the run already in --run-dir (default: refuse)")
    return ap.parse_args(argv), ap


def main(argv=None) -> int:
    args, ap = parse(argv)
    from trvae_jax import checkpoint
    from trvae_jax.config import ConfigError, make_config, merge, parse_sets

    if args.resume and not args.run_dir:
        ap.error("--resume needs --run-dir")
    variant_list = [v.strip() for v in args.variant.split(",") if v.strip()]
    seeds = None
    if args.seeds is not None or len(variant_list) > 1:
        try:
            seeds = [int(x) for x in (args.seeds or str(args.seed)).replace(" ", ",").split(",") if x.strip()]
        except ValueError:
            ap.error(f"--seeds takes comma-separated integers, got {args.seeds!r}")
        if not args.run_dir:  # what it must hold ({seed}, {variant}) run_in_turn checks
            ap.error("runs in turn need --run-dir, e.g. --run-dir 'runs/flock-pid-{variant}-s{seed}'")
        if args.num_seeds != 1 or args.grid or args.devices not in (None, "1"):
            ap.error("runs in turn are one-seed runs on one device: they exclude --num-seeds, --grid and --devices")
        if args.seeds is not None and args.seed != 0:
            ap.error("--seeds names every seed: leave out --seed")
    if args.resume and args.overwrite:
        ap.error("--resume continues the run in --run-dir and --overwrite replaces it: choose one")
    ppo = {k: v for k, v in dict(num_envs=args.num_envs, num_steps=args.num_steps, ppo_epoch=args.ppo_epoch,
                                  num_mini_batch=args.num_mini_batch).items() if v is not None}
    log = {k: v for k, v in dict(iters_per_chunk=args.iters_per_chunk, eval_every=args.eval_every,
                                  time_limit_s=args.time_limit).items() if v is not None}
    if args.tensorboard:
        log["tensorboard"] = True
    rep = {k: v for k, v in dict(beta1=args.beta1, beta2=args.beta2).items() if v is not None}
    env = {k: v for k, v in dict(obs_noise=args.obs_noise, solver_iterations=args.solver_iterations,
                                  ls_iterations=args.ls_iterations, contact_solve=args.contact_solve).items() if v is not None}
    if args.reset_controller:
        env["reset_controller"] = True
    if args.obs_noise_std is not None:
        try:
            env["obs_noise_std"] = tuple(float(x) for x in str(args.obs_noise_std).split(",") if x.strip())
        except ValueError:
            ap.error(f"--obs-noise-std must be comma-separated numbers, got {args.obs_noise_std!r}")
    over = dict(task=args.task.replace("-", "_"), agents=args.agents, action=args.action.upper(), variant=args.variant,
                seed=args.seed, num_seeds=args.num_seeds, ppo=ppo, log=log, repr=rep, env=env)
    if args.total_steps is not None:
        over["total_steps"] = args.total_steps
    multi = (args.coordinator, args.num_processes, args.process_id)
    if any(x is not None for x in multi):
        if any(x is None for x in multi):
            ap.error("a multi-process run needs all of --coordinator, --num-processes and --process-id")
        from trvae_jax import parallel

        try:
            parallel.initialize(*multi)  # before anything touches a device
        except ConfigError as e:
            ap.error(str(e))
    if args.devices is not None:
        if args.devices == "all":
            import jax

            over["devices"] = len(jax.devices())  # one process: its own; several: all of theirs
        elif args.devices.isdigit():
            over["devices"] = int(args.devices)
        else:
            ap.error(f"--devices takes a number or 'all', got {args.devices!r}")
    if args.device_mode is not None:
        over["device_mode"] = args.device_mode
    if args.precision is not None:
        over["precision"] = args.precision
    try:
        if seeds is not None:
            import dataclasses

            from trvae_jax.run import run_in_turn

            by_variant = {v: make_config(args.preset, **merge({**over, "variant": v}, parse_sets(args.sets)))
                          for v in variant_list}
            cfgs = [dataclasses.replace(by_variant[v], seed=s) for s in seeds for v in variant_list]
            summaries = run_in_turn(cfgs, args.run_dir, resume=args.resume, overwrite=args.overwrite)
        else:
            from trvae_jax.run import run
            from trvae_jax.sweep import parse_grid

            cfg = make_config(args.preset, **merge(over, parse_sets(args.sets)))
            sweep = parse_grid(args.grid) if args.grid else None
            summary = run(cfg, args.run_dir, resume=args.resume, overwrite=args.overwrite, sweep=sweep)
    except (ConfigError, checkpoint.CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if seeds is not None:
        for s in summaries:
            if s.get("not_started"):
                print(f"{s['run_dir']}: not started (time limit)")
            elif not s.get("complete"):
                print(f"{s['run_dir']}: final episode return {s.get('last_return', float('nan')):.3f}"
                      + (f"; deterministic eval {s['eval_return']}" if s.get("eval_return") else ""))
        return 0
    if summary.get("complete"):
        return 0
    for p in summary.get("points", []):
        print(f"{p['run_dir']}: final episode return {p['last_return']:.3f}"
              + (f"; deterministic eval {p['eval_return']}" if p.get("eval_return") else ""))
    ret = summary.get("last_return", float("nan"))  # the newest iteration that finished an episode
    print(f"final episode return {ret:.3f}" + (f"; deterministic eval {summary['eval_return']}" if summary.get("eval_return") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
