"""Where a finished run's training wall-clock went, from its own metrics.jsonl: chunks, evaluation, host.

    python bench/run_wallclock.py RUN_DIR [RUN_DIR ...]

``run.py`` stamps each iteration's row with ``wall_s`` once its chunk's metrics are on the host, and
with ``perf/env_steps_per_s`` from that chunk's own seconds (dispatch to metrics on the host); each
evaluation row carries its ``eval/seconds``. Between two chunks' stamps lie the next chunk, the
evaluation after the earlier one (if any) and the host's work (writing metrics, logging, a
checkpoint): so the host's share is each gap less the other two. The first chunk's stamp holds that
chunk alone. A resumed run's rows before its last ``segments`` entry came from another process and
are left out. The compile is not in the metrics: the run's log prints it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from trvae_jax import config as config_lib  # noqa: E402


def split(rows: list[dict], iters_per_chunk: int, steps_per_chunk: int) -> dict:
    """{"chunks": [s], "eval": [s], "host": [s], "checkpoint_like": [s]}: each chunk's seconds, each
    evaluation's, the host's between successive chunks, and those host gaps over 50 ms (checkpoints).

    ``rows``: one process's metrics rows in file order; ``steps_per_chunk``: env steps of all the
    program's seeds in one chunk (what ``perf/env_steps_per_s`` was divided into)."""
    train = [r for r in rows if "perf/env_steps_per_s" in r]
    if len(train) % iters_per_chunk:
        raise ValueError(f"{len(train)} training rows are not whole chunks of {iters_per_chunk} iterations")
    ends = train[iters_per_chunk - 1::iters_per_chunk]
    chunk_s = np.array([steps_per_chunk / r["perf/env_steps_per_s"] for r in ends])
    wall = np.array([r["wall_s"] for r in ends])
    evals = {r["iteration"]: r["eval/seconds"] for r in rows if "eval/seconds" in r}
    eval_after = np.array([evals.get(r["iteration"], 0.0) for r in ends])
    host = np.diff(wall) - chunk_s[1:] - eval_after[:-1]
    return {"chunks": chunk_s, "eval": eval_after, "host": host, "checkpoint_like": host[host > 0.05]}


def _report(run_dir: str) -> str:
    for name in ("config.json", "metrics.jsonl"):
        if not os.path.isfile(os.path.join(run_dir, name)):
            raise SystemExit(f"{run_dir}: no {name}, so not a run dir that train.py wrote")
    with open(os.path.join(run_dir, "config.json")) as f:
        meta = json.load(f)
    cfg = config_lib.from_dict(meta["config"])
    first_it = (meta.get("segments") or [{"from_iteration": 0}])[-1]["from_iteration"]
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        rows = [r for r in map(json.loads, filter(str.strip, f)) if r.get("iteration", 0) > first_it]
    if not rows:
        raise SystemExit(f"{run_dir}: no metrics rows after iteration {first_it} (its latest process's start)")
    per_chunk = cfg.log.iters_per_chunk
    s = split(rows, per_chunk, cfg.steps_per_iteration * per_chunk * cfg.num_seeds)
    total = s["chunks"].sum() + s["eval"].sum() + s["host"].sum()
    return (f"{run_dir}: {total:.1f} s from the first chunk's dispatch to the last chunk's metrics "
            f"(iterations {first_it + 1}-{rows[-1]['iteration']})\n"
            f"  chunks    {s['chunks'].sum():7.1f} s  ({len(s['chunks'])} of {per_chunk} iterations, "
            f"median {np.median(s['chunks']):.3f} s)\n"
            f"  eval      {s['eval'].sum():7.1f} s  ({int((s['eval'] > 0).sum())} evaluations)\n"
            f"  host      {s['host'].sum():7.1f} s  (median {1e3 * np.median(s['host']):.1f} ms a gap; "
            f"{len(s['checkpoint_like'])} gaps over 50 ms, {s['checkpoint_like'].sum():.1f} s: checkpoints)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+")
    for d in ap.parse_args().run_dirs:
        print(_report(d))


if __name__ == "__main__":
    main()
