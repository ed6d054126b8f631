"""Learner throughput: images/s of one MAPPO(+representation) gradient step, per variant.

One step = the full minibatch loss of spec §7 (encoder, decoder, actor, critic, KL to phi_old),
its gradient and the grouped optimiser update, at the paper's minibatch of 1000 (env, time) pairs
x N agents (4000 images for N = 4); 20 steps are scanned inside one compiled call.

    python bench/learner_throughput.py --variants trvae,pixels --pairs 1000,4096
    python bench/learner_throughput.py --variants trvae,pixels --precision fp32,bf16   # an A/B in one process
    python bench/learner_throughput.py --variants trvae --seeds 1,5   # K seeds' steps vmapped (seeds_learner=vmap)
    python bench/learner_throughput.py --variants trvae --seeds 5 --seeds-learner vmap,loop   # TrainConfig.seeds_learner
    python bench/learner_throughput.py --variants trvae,pixels --cost   # XLA's flops and bytes of a step, and their rates
    python bench/learner_throughput.py --variants trvae --anchor given,encoded   # the anchor's posterior given or not
    python bench/learner_throughput.py --variants trvae --encoder-update joint,separate   # ReprConfig.encoder_update
    python bench/learner_throughput.py --variants trvae --strided-conv space_to_depth,direct   # networks.STRIDED_CONV
    python bench/learner_throughput.py --variants trvae --flat-optimizer false,true   # TrainConfig.flat_optimizer

With ``--seeds K`` the step is ``vmap``-ed over K independent parameter sets and minibatches (the
trainer's seed axis), and images/s counts all K: per-image cost against K = 1 says what batching
seeds buys in the learner (a vmapped conv over K kernels becomes one grouped convolution).
``--seeds-learner loop`` runs the K seeds' steps one after another inside the same vmapped program
instead (``jax.custom_batching.sequential_vmap``), as training does by default (``seeds_learner``
'auto' on one device; 'auto' here means 'loop' too).
``--cost`` adds XLA's cost analysis of the compiled program (one seed): the flops and the bytes of
memory traffic of one minibatch step (XLA counts a loop's body once: the scan's 20 steps read as
one), and what they come to per second at the step's measured time. On the CPU the bytes are the
CPU program's, whose fusions differ from the GPU's; the flops are the same arithmetic.
``--anchor``: ``given`` (the default, as the trainer runs VAE and TRVAE since it encodes the rollout
with phi_old once per update) hands the step the anchor's posterior of its images
(``batch["posterior_old"]``); ``encoded`` lets the loss encode them with phi_old itself, as every
minibatch step did before. The difference, times ``ppo_epoch`` x ``num_mini_batch`` steps, is
what the trainer saves per iteration.

A variant with an auxiliary task (``ma2cl``) runs it after every PPO step, as the trainer does, on
a rollout of the paper preset's size (``ppo.num_steps`` x ``ppo.num_envs`` random frames; one seed
only), so its ms per step is MA2CL's whole minibatch step against the other variants' (its
images/s counts the PPO minibatch's images only).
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

from envs.core import Observation  # noqa: E402
from trvae_jax import config, networks, variants  # noqa: E402
from trvae_jax.model import make_model  # noqa: E402
from trvae_jax.trainer import apply_grads, make_optimizer, minibatch_grads, optimizer_groups, optimizer_view  # noqa: E402


def bench(variant, pairs, n, steps=20, repeats=3, precision="fp32", seeds=1, seeds_learner="vmap", anchor="given",
          encoder_update="joint", flat_optimizer=None):
    flat = {} if flat_optimizer is None else {"flat_optimizer": flat_optimizer}  # None: the config's default
    cfg = config.make_config("paper", variant=variant, agents=n, precision=precision, repr={"encoder_update": encoder_update},
                             **flat)
    model = make_model(cfg, 3)
    groups = optimizer_groups(cfg, model)
    opt = make_optimizer(cfg, groups)
    # seed by seed, as the trainer inits (a vmapped init hangs the 2-core CPU: batched LAPACK)
    params = jax.jit(lambda ks: jax.lax.map(lambda k: model.init(k, n), ks))(jax.random.split(jax.random.PRNGKey(0), seeds))
    rng = np.random.default_rng(0)
    # the stored log-prob's and value's shapes are the model's own (MAT keeps one per action
    # dimension and one value per agent): read them off its act, as the trainer's rollout stores them
    obs = Observation(state=None, global_state=None, pixels=jax.ShapeDtypeStruct((pairs, n, 48, 64, 4), jnp.uint8))
    p0 = jax.tree.map(lambda x: x[0], params)
    _, logp_shape, value_shape = (x.shape for x in jax.eval_shape(model.act, p0, obs, jax.random.PRNGKey(0)))
    normal = lambda shape: jnp.asarray(rng.normal(size=(seeds,) + shape), jnp.float32)  # noqa: E731
    batch = dict(pixels=jnp.asarray(rng.integers(0, 256, (seeds, pairs, n, 48, 64, 4), dtype=np.uint8)),
                 action=jnp.zeros((seeds, pairs, n, 3)), log_prob=jnp.zeros((seeds,) + logp_shape) - 2.0,
                 value=jnp.zeros((seeds,) + value_shape), target=normal(value_shape), advantage=normal(value_shape))
    if seeds == 1:  # as the trainer runs one seed: no vmap at all
        params, batch = jax.tree.map(lambda x: x[0], (params, batch))
    aux, rollout = None, None
    if model.auxiliary is not None:
        if seeds != 1:
            raise SystemExit(f"--variants {variant}: its auxiliary task is timed for one seed only (--seeds 1)")
        t, e = cfg.ppo.num_steps, cfg.ppo.num_envs
        rollout = dict(pixels=jnp.asarray(rng.integers(0, 256, (t, e, n, 48, 64, 4), dtype=np.uint8)),
                       action=jnp.asarray(rng.uniform(-1, 1, (t, e, n, 3)), jnp.float32), done=jnp.zeros((t, e), bool))
        aux = jax.jit(model.auxiliary.init)(jax.random.PRNGKey(3), params)
    phi_old = params.get("encoder")
    if anchor == "given" and model.posterior is not None:
        def posterior(enc, px):  # [pairs, n, H, W, C] -> ([pairs, n, d], [pairs, n, d])
            return jax.tree.map(lambda x: x.reshape((pairs, n, -1)), model.posterior(enc, px.reshape((-1,) + px.shape[2:])))

        post = jax.jit(posterior if seeds == 1 else jax.vmap(posterior))(phi_old, batch["pixels"])
        batch = {**batch, "posterior_old": post}

    def one_step(p, o, b, phi, k):  # the trainer's minibatch step
        g, m = minibatch_grads(model, groups, p, phi, b, k)
        p, o = apply_grads(opt, p, o, g)
        return p, o, m["total_loss"]

    def one_aux_step(p, o, a, b, phi, ro, k):  # the PPO step, then the auxiliary task's (the trainer's order)
        k_loss, k_aux = jax.random.split(k)
        p, o, loss = one_step(p, o, b, phi, k_loss)
        p, a, _ = model.auxiliary.update(p, a, ro, k_aux)
        return p, o, a, loss

    per_seed = jax.custom_batching.sequential_vmap(one_step) if seeds_learner in ("loop", "auto") else one_step
    step_all = one_step if seeds == 1 else jax.vmap(per_seed, in_axes=(0, 0, 0, 0, None))

    def run(params, opt_state, aux, key, batch, rollout):  # arrays as arguments: closed over, they fold as constants
        def step(carry, k):
            if aux is None:
                p, o, loss = step_all(*carry, batch, phi_old, k)
                return (p, o), loss
            p, o, a, loss = one_aux_step(*carry, batch, phi_old, rollout, k)
            return (p, o, a), loss

        carry = (params, opt_state) if aux is None else (params, opt_state, aux)
        return jax.lax.scan(step, carry, jax.random.split(key, steps))

    init_one = lambda p: opt.init(optimizer_view(p, groups))  # noqa: E731
    init_opt = init_one if seeds == 1 else jax.vmap(init_one)
    f = jax.jit(run)
    t0 = time.perf_counter()
    c = f.lower(params, init_opt(params), aux, jax.random.PRNGKey(1), batch, rollout).compile()
    comp = time.perf_counter() - t0
    out = c(params, init_opt(params), aux, jax.random.PRNGKey(1), batch, rollout)
    jax.block_until_ready(out)
    ts = []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = c(params, init_opt(params), aux, jax.random.PRNGKey(2 + r), batch, rollout)
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t0)
    dt = sorted(ts)[len(ts) // 2]
    assert np.isfinite(np.asarray(out[1])).all()
    ca = c.cost_analysis()
    ca = (ca[0] if isinstance(ca, list) else ca) or {}
    cost = (ca.get("flops", float("nan")), ca.get("bytes accessed", float("nan"))) if seeds == 1 else (np.nan, np.nan)
    return comp, seeds * pairs * n * steps / dt, 1e3 * dt / steps, cost


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", default="trvae,pixels")
    ap.add_argument("--pairs", default="1000")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--precision", default="fp32", help="comma-separated: fp32, bf16 (TrainConfig.precision)")
    ap.add_argument("--seeds", default="1", help="comma-separated K: K seeds' steps vmapped in one program")
    ap.add_argument("--seeds-learner", default="vmap", help="comma-separated: vmap, loop (TrainConfig.seeds_learner)")
    ap.add_argument("--steps", type=int, default=20, help="minibatch steps scanned in one timed call")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls (the median is reported)")
    ap.add_argument("--anchor", default="given", help="comma-separated: given, encoded (see the docstring)")
    ap.add_argument("--encoder-update", default="joint", help="comma-separated: joint, separate (ReprConfig.encoder_update)")
    ap.add_argument("--strided-conv", default=networks.STRIDED_CONV,
                    help="comma-separated: space_to_depth, direct (networks.STRIDED_CONV: the GPU form of the trunk's "
                         "strided convolutions)")
    ap.add_argument("--flat-optimizer", default=str(config.make_config("paper").flat_optimizer).lower(),
                    help="comma-separated: false, true (TrainConfig.flat_optimizer: each group's optimiser on one vector)")
    ap.add_argument("--cost", action="store_true", help="add XLA's flops and bytes per step (one seed) and their rates")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"# device: {dev.platform} {dev.device_kind}, jax {jax.__version__}, N={args.agents}", flush=True)
    modes = args.seeds_learner.split(",")
    bad = [m for m in modes if m not in config.SEEDS_LEARNERS]
    if bad:
        ap.error(f"--seeds-learner: {', '.join(bad)} is not one of {', '.join(config.SEEDS_LEARNERS)}")
    anchors = args.anchor.split(",")
    if set(anchors) - {"given", "encoded"}:
        ap.error(f"--anchor takes given, encoded; got {args.anchor!r}")
    updates = args.encoder_update.split(",")
    if set(updates) - set(config.ENCODER_UPDATES):
        ap.error(f"--encoder-update takes {', '.join(config.ENCODER_UPDATES)}; got {args.encoder_update!r}")
    flats = [{"false": False, "true": True}.get(f) for f in args.flat_optimizer.split(",")]
    if None in flats:
        ap.error(f"--flat-optimizer takes false, true; got {args.flat_optimizer!r}")
    forms = args.strided_conv.split(",")
    if set(forms) - set(networks.STRIDED_CONV_FORMS):
        ap.error(f"--strided-conv takes {', '.join(networks.STRIDED_CONV_FORMS)}; got {args.strided_conv!r}")
    names = args.variants.split(",")
    try:
        stateful = [v for v in names if variants.get(v).observation != "rgbd"]
    except KeyError as e:  # the registry's message names the known variants
        ap.error(f"--variants: {e.args[0]}")
    if stateful:
        images = ", ".join(v for v in variants.names() if variants.get(v).observation == "rgbd")
        ap.error(f"--variants: {', '.join(stateful)}: a state variant, no images to time (images/s); the image "
                 f"variants: {images}")
    extra = " GFLOP per step | GB per step | TFLOP/s | TB/s |" if args.cost else ""
    print("| variant | precision | seeds | seeds learner | anchor | encoder update | strided conv | flat optimizer | "
          "images per step and seed | "
          "images/s, all seeds | ms per step | compile s |" + extra)
    print("| --- | --- | ---: | --- | --- | --- | --- | --- | ---: | ---: | ---: | ---: |" + " ---: |" * (4 * args.cost), flush=True)
    for v in names:
        for p in map(int, args.pairs.split(",")):
            for prec in args.precision.split(","):
                for k in map(int, args.seeds.split(",")):
                    for mode in modes if k > 1 else ["-"]:
                        for anc, upd, form, flat in ((a, u, f, fl) for a in anchors for u in updates for f in forms
                                                     for fl in flats):
                            networks.STRIDED_CONV = form  # read at trace time; each bench traces anew
                            jax.clear_caches()
                            comp, ips, ms, (flops, nbytes) = bench(
                                v, p, args.agents, steps=args.steps, repeats=args.repeats, precision=prec, seeds=k,
                                seeds_learner=mode, anchor=anc, encoder_update=upd, flat_optimizer=flat)
                            cols = (f" {flops / 1e9:.1f} | {nbytes / 1e9:.2f} | {flops / ms / 1e9:.3g} | "
                                    f"{nbytes / ms / 1e9:.3g} |") if args.cost else ""
                            print(f"| {v} | {prec} | {k} | {mode} | {anc} | {upd} | {form} | {flat} | {p * args.agents} | {ips:,.0f} | "
                                  f"{ms:.1f} | {comp:.1f} |" + cols, flush=True)


if __name__ == "__main__":
    main()
