#!/usr/bin/env bash
# Rows of docs/results.md one after another in one device call, under one deadline:
#   bash bench/gpu_queue.sh DEADLINE_S 'NAME;TRAIN_ARGS' ['NAME;TRAIN_ARGS' ...]
# e.g. bash bench/gpu_queue.sh 575 \
#   'flock-pid-n6-trvae5-jcsr-reset;--agents 6 --variant trvae --num-seeds 5 --reset-controller' \
#   'flock-pid-n7-ae5-jcsr-reset;--agents 7 --variant ae --num-seeds 5 --reset-controller'
#
# Each row is a bench/gpu_call.sh (one run dir, e.g. a 5-seed program; it resumes from a checkpoint
# on this machine or from runs/carry), given what is left of DEADLINE_S, so that the time a row
# leaves goes to the next one instead of idling: a row that ends early is followed by the next,
# which a later call resumes. A row starts only with MIN_START_S (default 240: a 5-seed program's
# compile, about 65-110 s, and a first chunk) left. Every row's archive comes back as that row's
# $OUT/NAME.tar.part-NN, the XLA cache once, after the last (bench/gpu_lib.sh's pack_cache).
# The same command can run in each call of a session: a row that came back whole is in runs/ of
# the warm machine, where gpu_call.sh finds it complete and trains nothing; on a fresh machine it
# would start again, so drop rows that came back whole from the command before a new session.
set -u
. bench/gpu_lib.sh
deadline=$1; shift
[ $# -ge 1 ] || { echo "usage: bash bench/gpu_queue.sh DEADLINE_S 'NAME;TRAIN_ARGS' ..." >&2; exit 2; }
for spec in "$@"; do  # every row checked before any starts
  IFS=';' read -r name args <<< "$spec"
  [ -n "$name" ] && [ -n "$args" ] || { echo "bad row (want 'NAME;TRAIN_ARGS'): $spec" >&2; exit 2; }
done
install_wheels || exit 1
unpack_cache  # marks the call's start: the cache packed at the end is this call's and the carried
min_start=${MIN_START_S:-240}
for spec in "$@"; do
  IFS=';' read -r name args <<< "$spec"
  # a row that came back whole from an earlier call on this machine: nothing to train or pack again
  if [ -f "runs/$name/.came_back_whole" ]; then echo "==== $name: whole (an earlier call of this machine)"; continue; fi
  left=$((deadline - 15 - SECONDS))  # 15 s for the last pack
  if [ "$left" -lt "$min_start" ]; then echo "not started (${left} s left, MIN_START_S=$min_start): $name"; continue; fi
  echo "==== $name, ${left} s left"
  log=$(mktemp)
  # shellcheck disable=SC2086  # the row's train.py arguments are words
  NO_CACHE_PACK=1 bash bench/gpu_call.sh "$name" "$left" $args 2>&1 | tee "$log" | grep -v '^it \|eval: det\|^  [0-9]'
  # run_transfer.py pack's line of a run dir that reached its budget and came back in full
  grep -qE "^  $name: iteration ([0-9]+) of \1, whole$" "$log" && touch "runs/$name/.came_back_whole"
  rm -f "$log"
done
if [ -n "${OUT:-}" ]; then
  tmp=$(mktemp -d) && pack_cache "$tmp" && [ -f "$tmp/jax-cache-gpu.tgz" ] && mv "$tmp/jax-cache-gpu.tgz" "$OUT/"
  ls -la "$OUT"
fi
