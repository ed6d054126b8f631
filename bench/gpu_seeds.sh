#!/usr/bin/env bash
# Seeds one after another in one process: bash bench/gpu_seeds.sh NAME DEADLINE_S "SEEDS" [train.py args]
#
# Trains seed s of a row as its own one-seed run in runs/NAME-s<s> (`train.py --seeds`: the seeds
# after the first reuse the first's compiled chunk, so they skip the start-up, trace and compile).
# With VARIANTS="pixels ae vae" and {variant} in NAME (flock-pid-{variant}-reset), several rows
# train seed by seed in the one process: every variant's first seed, then every variant's second.
# Why one-seed programs and not --num-seeds: on an H100 one 5-seed TRVAE program (19 min
# extrapolated at f5601da) takes longer than five one-seed programs in a row (16 min of device
# time at 370fa89; docs/benchmarks.md). Each run dir resumes from runs/carry/NAME-s<s>.tgz (or
# .tgz.part-*) or from an earlier call's checkpoint on the same machine; a complete one costs
# nothing. The process stops cleanly with a checkpoint DEADLINE_S seconds after this script began
# (seeds not begun with 30 s left are not started). The run dirs this call wrote (not one carried
# in complete) come back in one bundle, $OUT/NAME.tar.part-NN (bench/run_transfer.py: within the
# device tool's 8 files and 64 MiB, which other files in $OUT share; what does not fit is named),
# with the XLA cache if room is left. Here: python3 bench/run_transfer.py unpack FILES --into runs
# --carry runs/carry. The wheels are installed once per call (bench/gpu_lib.sh); set
# NO_CACHE_PACK=1 when a caller packs the cache itself, NO_PACK_RUNS=1 when it packs the run dirs.
set -u
. bench/gpu_lib.sh
name=$1 deadline=$2 seeds=$3; shift 3
install_wheels || exit 1
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache
[ -s .commit ] && export TRVAE_JAX_COMMIT=$(cat .commit)  # the copied tree's commit (bench/gpu_call.sh)
unpack_cache
variants=${VARIANTS:-}
[ -z "$variants" ] && [[ $name == *"{variant}"* ]] && { echo "NAME $name holds {variant}: set VARIANTS" >&2; exit 2; }
names=()
for s in $seeds; do for v in ${variants:-_}; do names+=("${name//\{variant\}/$v}-s$s"); done; done
for n in "${names[@]}"; do
  dir=runs/$n
  [ -d "$dir/checkpoints" ] && continue
  if [ -f "runs/carry/$n.tgz" ]; then tar xzf "runs/carry/$n.tgz" -C runs || exit 1
  elif ls runs/carry/"$n".tgz.part-* >/dev/null 2>&1; then cat runs/carry/"$n".tgz.part-* | tar xz -C runs || exit 1; fi
done
start_mark=$(mktemp)  # run dirs not written after this (carried in complete) do not go back
left=$((deadline - SECONDS))
echo "commit ${TRVAE_JAX_COMMIT:-unstamped}; $(nvidia-smi --query-gpu=name --format=csv,noheader | head -1); seeds $seeds of $name${variants:+ ($variants)}, ${left} s left"
vflag=(); [ -n "$variants" ] && vflag=(--variant "${variants// /,}")
python3 train.py "$@" "${vflag[@]}" --seeds "${seeds// /,}" --run-dir "runs/$name-s{seed}" --resume --time-limit "$left" \
  --set log.keep_checkpoints=1
rc=$?
list_cache
if [ -n "${OUT:-}" ] && [ -z "${NO_PACK_RUNS:-}" ]; then
  dirs=()
  for n in "${names[@]}"; do
    [ -d "runs/$n" ] && [ -n "$(find "runs/$n" -newer "$start_mark" -print -quit)" ] && dirs+=("runs/$n")
  done
  extra=()
  if [ -z "${NO_CACHE_PACK:-}" ] && [ $((deadline - SECONDS)) -ge 10 ]; then
    tmp=$(mktemp -d) && pack_cache "$tmp" && [ -f "$tmp/jax-cache-gpu.tgz" ] && extra=(--extra "$tmp/jax-cache-gpu.tgz")
  fi
  python3 bench/run_transfer.py pack "$OUT" --name "${name//\{variant\}/rows}" "${extra[@]}" "${dirs[@]}"
  ls -la "$OUT"
fi
exit $rc
