#!/usr/bin/env bash
# Short GPU measurements in one device call (or after a long run, in what is left of the call):
#   bash bench/gpu_benches.sh [DEADLINE_S [GROUPS]]
# GROUPS (quoted, space-separated) picks and orders: cmdbuf replay rollout latency nnls graphs
# solver members learner profile iteration seed baselines contacts compact vision backends. The default
# runs all but vision (which contacts holds), in this order: paper-preset TRVAE iterations with
# sleeping landmarks under XLA's default CUDA graphs and with its loops and conds in them too;
# without and with the landmarks' fall replayed; the rollout step on training's physics (env,
# policy, both; issue 15's <= 1 ms); the block solve's Newton loop at the paper preset's E = 20
# (MJX's while_loop against a fixed count; the DYN layer's NNLS under a vmap over seeds; then both
# loops with XLA's while loops in CUDA graphs), the learner's step at 5 seeds vmapped and looped
# (seeds_learner) and 5, 10 and 40 seeds in one program against one, the learner's bf16 A/B and its
# seed-batching, its profile by network layer and pass and a whole iteration's by phase, whole
# TRVAE iterations with the learner's older and current forms, a whole 2M-step seed by train.py
# with an empty and then a filled XLA cache, the two baselines' end-to-end throughput, the physics
# of backend="jax_contacts" against MJX's (then the vision env on it), the closed form's
# sleeping-landmark and drones-only scenes and the vision env with compact_contacts' sub-batch
# sizes a factor 4 and 2 apart, and a paper-preset TRVAE iteration with each of the two backends,
# the closed form also with sleeping landmarks.
# Each bench has its own timeout, cut to what is left before DEADLINE_S (seconds of this script,
# default 580), so that one that hangs cannot eat the call and the last ones are skipped cleanly.
set -u
deadline=${1:-580}
all_groups="cmdbuf replay rollout latency nnls graphs solver members learner profile iteration seed baselines contacts compact vision backends"
groups=${2:-${all_groups/ vision/}}
for g in $groups; do
  case " $all_groups " in *" $g "*) ;; *) echo "unknown group: $g (the groups: $all_groups)" >&2; exit 2 ;; esac
done
. bench/gpu_lib.sh
install_wheels || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
echo "commit $(cat .commit 2>/dev/null); $(nvidia-smi --query-gpu=name --format=csv,noheader | head -1)"
run() {  # run SECONDS CMD...: CMD under a timeout of at most SECONDS, none if no time is left
  local want=$1 left=$((deadline - SECONDS)); shift
  [ "$left" -gt 20 ] || { echo "skipped (no time left): $*"; return; }
  local limit=$((want < left ? want : left))
  timeout "$limit" "$@" 2>&1 | grep -v warp
  local rc=${PIPESTATUS[0]}
  # last, so that a caller's `| tail -1` shows it: a bench that printed nothing was cut, not silent
  [ "$rc" -eq 124 ] && echo "timed out after $limit s: $*"
  return 0
}
g_cmdbuf() {
  # XLA:GPU captures runs of kernels in CUDA graphs (command buffers) but by default ends a graph at
  # every cond and while loop, and a cond reads its predicate back to the host (ConditionalThunk:
  # a copy and a host block), so each batch-level branch of an env step (the sleeping batch, the
  # drones' contact test, the render hold) is a round trip. +CONDITIONAL,+WHILE puts them in the
  # graphs as conditional nodes (predicates stay on the device). At E = 8192 this gained nothing
  # (docs/benchmarks.md, the vision env); E = 20 is launch-bound. 6 chunks of the trainer's 5
  # iterations: 2 chunks of 2 could not tell the two apart (docs/benchmarks.md, commit d76e00e).
  local jcs="--set env.backend=jax_contacts --set env.sleeping_landmarks=true"
  for f in "" "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"; do
    echo "XLA_FLAGS=${f:-(default)}"
    # shellcheck disable=SC2086  # $jcs holds two --set pairs
    XLA_FLAGS=$f run 130 python3 bench/train_throughput.py --variant trvae $jcs --iters-per-chunk 5 --chunks 6 | tail -1
  done
}
g_replay() {
  # replay_landmark_fall (docs/physics.md): the first ~26 steps of every episode in the drones-only
  # branch too; a fresh policy's drones rarely touch, so this is the most it buys at E = 20
  local jcs="--set env.backend=jax_contacts --set env.sleeping_landmarks=true"
  for r in false true; do
    # shellcheck disable=SC2086  # $jcs holds two --set pairs
    run 100 python3 bench/train_throughput.py --variant trvae $jcs --set env.replay_landmark_fall=$r | tail -1
  done
  # shellcheck disable=SC2086
  run 100 python3 bench/train_throughput.py --variant pixels $jcs --set env.replay_landmark_fall=true | tail -1
}
g_latency() {
  for o in while fixed; do
    run 80 python3 bench/rollout_latency.py --envs 20 --agents 4 --what physics,physics-lm,env,rollout --env-options solver_loop=$o
  done
}
g_rollout() {
  # issue 15's target, a paper-preset rollout step <= 1 ms, on training's physics (closed-form
  # contacts, sleeping landmarks), random PID actions: the env step, the policy, the two together
  run 150 python3 bench/rollout_latency.py --envs 20 --agents 4 --what physics-lm,env,act,rollout \
    --env-options backend=jax_contacts,sleeping_landmarks=true
}
g_nnls() {
  # the DYN layer's exact NNLS alone and under a vmap over 5 seeds (its constant support inverses)
  run 40 python3 bench/dyn_action_vmap.py --calls 50
}
g_graphs() {
  # the Newton loop pair again with XLA's loops in CUDA graphs (on-device loop predicates: conditional graph nodes)
  for o in while fixed; do
    XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
      run 70 python3 bench/rollout_latency.py --envs 20 --agents 4 --what physics-lm,rollout --env-options solver_loop=$o
  done
}
g_solver() {
  for o in while fixed; do
    run 100 python3 bench/train_throughput.py --variant trvae --set env.backend=mjx --set env.solver_loop=$o | tail -1
  done
}
g_members() {
  # members in one program (issue 13's sweep target: 5 seeds <= 1.5x one seed's wall-clock). At 370fa89
  # the learner's step vmapped over 5 seeds took 11x one seed's (H100); seeds_learner=loop (what the
  # default, auto, picks on one device) runs the seeds' updates one after another in the same program:
  # the learner step both ways, then whole iterations (the closed form with sleeping landmarks, as the
  # rows run) at 1 seed and at 5, 10 and 40 looped (the 1/5/10/40 members; the 5 vmapped
  # seeds' iteration was 2.4x slower than looped at 47d2bbe and is not repeated). A one-seed
  # program compiles for about 66 s (ba6a857): the timeouts leave the benches their chunks
  # after it.
  local jcs="--set env.backend=jax_contacts --set env.sleeping_landmarks=true"
  run 100 python3 bench/learner_throughput.py --variants trvae --seeds 5 --seeds-learner vmap,loop
  # shellcheck disable=SC2086  # $jcs holds two --set pairs
  run 150 python3 bench/train_throughput.py --variant trvae --num-seeds 1 $jcs | tail -1
  # shellcheck disable=SC2086
  run 180 python3 bench/train_throughput.py --variant trvae --num-seeds 5 $jcs --set seeds_learner=loop | tail -1
  # shellcheck disable=SC2086
  run 200 python3 bench/train_throughput.py --variant trvae --num-seeds 10 $jcs --set seeds_learner=loop | tail -1
  # shellcheck disable=SC2086
  run 230 python3 bench/train_throughput.py --variant trvae --num-seeds 40 $jcs --set seeds_learner=loop --iters-per-chunk 1 | tail -1
}
g_learner() {
  run 110 python3 bench/learner_throughput.py --variants trvae,pixels --precision fp32,bf16 --cost
  run 60 python3 bench/learner_throughput.py --variants trvae --anchor encoded,given
  run 60 python3 bench/learner_throughput.py --variants trvae --seeds 5 | tail -1
}
g_profile() {
  # where the TRVAE learner step's time goes, by network, layer and pass (issue 15's 1.2M images/s,
  # met in bf16 at ba6a857 with the folded strided convs and the flat optimiser, the defaults since
  # 6770cec: docs/benchmarks.md), then whole paper-preset iterations by phase with the learner's
  # older forms and with the defaults: at ba6a857 the learner step's 3 ms gain (fp32), 60 ms over
  # an iteration's 20 minibatch steps, showed as 10 ms of the iteration (the iteration group)
  for p in bf16 fp32; do
    run 90 python3 bench/profile_top.py learner --precision "$p" --top 12 --depth 3
  done
  for f in "--strided-conv direct --config flat_optimizer=false" ""; do
    # shellcheck disable=SC2086  # $f holds two options
    run 150 python3 bench/profile_top.py iteration --config env.sleeping_landmarks=true $f --top 10 --depth 2
  done
}
g_iteration() {
  # whole paper-preset TRVAE iterations (the rows' scene: closed-form contacts, sleeping landmarks)
  # with the learner's forms before 3a73787's A/Bs (direct strided convs, leafwise optimiser) and
  # with the defaults since: what they change end to end, compile included (issue 15's 2 min seed)
  local jcs="--set env.sleeping_landmarks=true"
  # shellcheck disable=SC2086  # $jcs holds a --set pair
  run 130 python3 bench/train_throughput.py --variant trvae $jcs --strided-conv direct --set flat_optimizer=false \
    --iters-per-chunk 5 --chunks 4 | tail -1
  # shellcheck disable=SC2086
  run 130 python3 bench/train_throughput.py --variant trvae $jcs --iters-per-chunk 5 --chunks 4 | tail -1
}
g_seed() {
  # issue 15's "2M steps, 1 seed, incl. compile <= 2 min", as a user meets it: one Flock-PID TRVAE
  # seed of the rows (paper preset, fresh controllers, sleeping landmarks) by train.py from a fresh
  # process and an empty XLA cache, then the same seed again from a new process with the cache the
  # first filled (what a carried cache gives a resumed or repeated run; not yet shown on a GPU)
  local d; d=$(mktemp -d)
  for pass in cold warm; do
    local t0=$SECONDS
    JAX_COMPILATION_CACHE_DIR=$d/cache run 290 python3 train.py --variant trvae --reset-controller \
      --set env.sleeping_landmarks=true --run-dir "$d/run-$pass" | grep -E "compiled|^done|^final|timed out"
    echo "XLA cache $pass: $((SECONDS - t0)) s from the process's start to its end"
  done
  rm -rf "$d"
}
g_baselines() {
  # the minibatch step alone (MA2CL's with its auxiliary step; the paper: MA-TRVAE trains about 20 %
  # faster than MA2CL), then whole iterations from fresh policies on the rows' scene (sleeping landmarks)
  run 150 python3 bench/learner_throughput.py --variants trvae,ma2cl,mat,pixels
  for v in trvae ma2cl mat; do
    # 130 s: a chunk compiles in 40-75 s with a cold XLA cache (MAT 41.5 and 74.3 s, docs/benchmarks.md);
    # under the 70 s this group gave before, MA2CL's line was cut and nothing came back
    run 130 python3 bench/train_throughput.py --variant "$v" --set env.sleeping_landmarks=true --iters-per-chunk 5 --chunks 3 | tail -1
  done
}
g_contacts() {
  # backend='jax_contacts' (contacts in closed form, no MJX) against MJX's physics, state and vision scenes;
  # timed after a warm-up (200 env steps, the benches' default since 2026-12-24): timed from the reset, a
  # short call at a large E sees only contact-free steps, which the closed form skips (docs/benchmarks.md)
  run 240 python3 bench/env_throughput.py --envs 20,1024,32768 --agents 4 \
    --variants sphere,jax_contacts,landmarks,landmarks_jax_contacts
  g_vision
}
g_compact() {
  # compact_contacts' sub-batches (the default; against the whole batch's path at c6943d8 and
  # 1d4fd8f, docs/benchmarks.md) with sizes a factor 4 apart (env.sub_batch_ratio's default)
  # and 2: the landmarks' scene with sleeping landmarks, whose E = 32,768 the 200 s cut at 1d4fd8f
  # and the call's end at 7e7e17d; the vision env (issue 15's >= 1M env steps/s; 750k at c6943d8
  # with 4), whose awake envs' sub-batches the same ratio spaces; last the closed form's
  # drones-only scene (issue 15's >= 10M env steps/s: 10.28M with 2 at 7e7e17d)
  run 250 python3 bench/env_throughput.py --envs 32768 --agents 4 --variants landmarks_jax_contacts_sleep \
    --touching-ratio 4,2 --repeats 2
  for r in 4 2; do
    run 150 python3 bench/camera_throughput.py --what env --envs 32768 --agents 4 --repeats 2 \
      --set backend=jax_contacts --set sleeping_landmarks=true --set sub_batch_ratio=$r
  done
  run 200 python3 bench/env_throughput.py --envs 8192,32768 --agents 4 --variants jax_contacts \
    --touching-ratio 4,2 --repeats 2
}
g_vision() {
  # the vision env on training's physics (issue 15's >= 1M env steps/s at N = 4; N = 16 to report)
  run 150 python3 bench/camera_throughput.py --what env --envs 8192,32768 --agents 4 --repeats 2 \
    --set backend=jax_contacts --set sleeping_landmarks=true
  run 120 python3 bench/camera_throughput.py --what env --envs 1024,8192 --agents 16 --repeats 2 \
    --set backend=jax_contacts --set sleeping_landmarks=true
}
g_backends() {
  # what decides the default backend for the runs: whole paper-preset TRVAE iterations (rollout
  # with rendering, learner) with MJX's contacts and with the closed-form ones (whose solve is
  # skipped on batch steps with no active row; with sleeping landmarks those are most steps),
  # one card, one call
  for b in "env.backend=mjx" "env.backend=jax_contacts" "env.backend=jax_contacts --set env.sleeping_landmarks=true"; do
    # shellcheck disable=SC2086  # $b holds one or two --set pairs
    run 100 python3 bench/train_throughput.py --variant trvae --set $b | tail -1
  done
}
for g in $groups; do echo "== $g"; "g_$g"; done

