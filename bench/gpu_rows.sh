#!/usr/bin/env bash
# Several rows side by side on one GPU, in one device call:
#   bash bench/gpu_rows.sh DEADLINE_S 'NAME;SEEDS;TRAIN_ARGS[;VARIANTS]' ['NAME;SEEDS;TRAIN_ARGS' ...]
# e.g. bash bench/gpu_rows.sh 570 'flock-pid-vae-jcs-reset;0 1 2 3 4;--variant vae --reset-controller'
#
# Each row is a bench/gpu_seeds.sh (its seeds one after another, each resumable) running as its own
# process at the same time as the others; a fourth field is that row's VARIANTS (gpu_seeds.sh's
# {variant} rows). The idea: at the paper preset (E = 20) one training
# program leaves the card idle between its many small kernels, which other processes' programs
# could fill. Measured, it does not pay: three rows side by side reach 0.64x the env steps/s of the
# same seeds one after another (docs/benchmarks.md, "commit f0860e7"; the processes' contexts take
# turns on the card). So rows run with bench/gpu_seeds.sh; this script stays to repeat that
# measurement, e.g. on another card or with MPS. The wheels and the carried XLA cache are
# installed once, before the rows start, so that the rows do not race on them. The run dirs the
# rows wrote come back in one bundle, $OUT/rows.tar.part-NN, with the cache if room is left
# (bench/run_transfer.py; here: python3 bench/run_transfer.py unpack FILES --into runs --carry
# runs/carry). Each row's log is printed when all have ended.
# SERIAL=1 runs the rows one after another instead, each with what is left of the one deadline:
# a queue of rows with different seeds or arguments in one call (two gpu_seeds.sh in a row would
# each count their deadline from their own start and together overrun the call's limit).
set -u
. bench/gpu_lib.sh
deadline=$1; shift
[ $# -ge 1 ] || { echo "usage: bash bench/gpu_rows.sh DEADLINE_S 'NAME;SEEDS;TRAIN_ARGS' ..." >&2; exit 2; }
install_wheels || exit 1
unpack_cache
out=${OUT:-/tmp/gpu_rows_out}
mkdir -p "$out"
logs=$(mktemp -d)
start_mark=$(mktemp)  # run dirs not written after this (carried in complete) do not go back
for spec in "$@"; do  # every row checked before any starts
  IFS=';' read -r name seeds _ <<< "$spec"
  [ -n "$name" ] && [ -n "$seeds" ] || { echo "bad row (want 'NAME;SEEDS;TRAIN_ARGS[;VARIANTS]'): $spec" >&2; exit 2; }
done
names=()
for spec in "$@"; do
  IFS=';' read -r name seeds args variants <<< "$spec"
  left=$((deadline - 25 - SECONDS))
  if [ -n "${SERIAL:-}" ] && [ "$left" -lt 60 ]; then echo "not started (${left} s left): $name"; continue; fi
  names+=("$name")
  echo "started $name ($seeds${variants:+; $variants}), ${left} s left: $args"
  # shellcheck disable=SC2086  # the row's train.py arguments are words
  NO_PACK_RUNS=1 VARIANTS=$variants \
    bash bench/gpu_seeds.sh "$name" "$left" "$seeds" $args > "$logs/${#names[@]}.log" 2>&1 &
  [ -n "${SERIAL:-}" ] && wait
done
wait
for i in "${!names[@]}"; do echo "==== ${names[$i]}"; grep -v '^-r\|^total\|^d' "$logs/$((i + 1)).log"; done
dirs=()
for name in "${names[@]}"; do
  for d in runs/${name//\{variant\}/*}-s[0-9]*; do
    [ -d "$d" ] && [ -n "$(find "$d" -newer "$start_mark" -print -quit)" ] && dirs+=("$d")
  done
done
tmp=$(mktemp -d) && pack_cache "$tmp"
extra=(); [ -f "$tmp/jax-cache-gpu.tgz" ] && extra=(--extra "$tmp/jax-cache-gpu.tgz")
python3 bench/run_transfer.py pack "$out" --name rows "${extra[@]}" "${dirs[@]}"
ls -la "$out"
