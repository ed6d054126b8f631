"""The run loop's promises about its directory: nothing lost or silently overwritten, resume
continues the same history (no duplicated rows, wall-clock carried), a finished run stays
finished, a rejected resume leaves the run as it was."""

import dataclasses
import json
import os
import shutil

import pytest

from trvae_jax import checkpoint, config
from trvae_jax.run import run, run_in_turn


def _cfg(**kw):
    over = dict(variant="truestate", agents=2, total_steps=64,
                ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 1, "num_mini_batch": 2},
                log={"iters_per_chunk": 2, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1})
    over.update(kw)
    return config.make_config("cpu-smoke", **over)


def _rows(d):
    return [json.loads(line) for line in open(os.path.join(d, "metrics.jsonl"))]


def test_run_dir_is_never_silently_replaced_and_resume_keeps_one_history(tmp_path):
    d = str(tmp_path / "run")
    run(_cfg(), d, quiet=True)
    assert [r["iteration"] for r in _rows(d)] == [1, 2, 3, 4]
    with pytest.raises(config.ConfigError, match="already holds a run"):
        run(_cfg(), d, quiet=True)
    # killed after the iteration-2 checkpoint, with rows 3 and 4 already written
    shutil.rmtree(os.path.join(d, "checkpoints", "4"))
    os.remove(os.path.join(d, "checkpoints", "4.json"))
    before = _rows(d)
    run(_cfg(), d, resume=True, quiet=True)
    after = _rows(d)
    assert [r["iteration"] for r in after] == [1, 2, 3, 4]  # 3 and 4 replaced, not appended
    assert after[:2] == before[:2] and after[2]["wall_s"] > after[1]["wall_s"]  # wall-clock carried over
    assert after[2]["train/value_loss"] == pytest.approx(before[2]["train/value_loss"], rel=1e-6)  # same history
    assert run(_cfg(), d, resume=True, quiet=True)["complete"]  # finished: nothing to do
    cfg_json = open(os.path.join(d, "config.json")).read()
    with pytest.raises(checkpoint.CheckpointError, match="different config"):
        run(_cfg(agents=3), d, resume=True, quiet=True)
    assert open(os.path.join(d, "config.json")).read() == cfg_json  # the rejected resume changed nothing
    run(_cfg(), d, overwrite=True, quiet=True)
    assert [r["iteration"] for r in _rows(d)] == [1, 2, 3, 4]
    with pytest.raises(config.ConfigError, match="is a file"):
        run(_cfg(), os.path.join(d, "config.json"), quiet=True)


def test_time_limit_stops_with_a_checkpoint_and_resume_finishes_the_same_run(tmp_path):
    """A run cut by log.time_limit_s (here: after its first chunk) checkpoints, and --resume
    continues it to the metrics of the uninterrupted run; only the newest checkpoints stay."""
    whole, cut = str(tmp_path / "whole"), str(tmp_path / "cut")
    log = {"iters_per_chunk": 2, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1, "keep_checkpoints": 2}
    run(_cfg(total_steps=96, log=log), whole, quiet=True)
    s = run(_cfg(total_steps=96, log={**log, "checkpoint_every": 0, "time_limit_s": 1e-3}), cut, quiet=True)
    assert s["stopped"] and s["iterations"] == 2
    assert sorted(os.listdir(os.path.join(cut, "checkpoints"))) == ["2", "2.json"]
    assert run(_cfg(total_steps=96, log=log), cut, resume=True, quiet=True)["iterations"] == 6
    a, b = _rows(whole), _rows(cut)
    assert [r["iteration"] for r in b] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        assert rb["train/value_loss"] == pytest.approx(ra["train/value_loss"], rel=1e-6)
    assert sorted(os.listdir(os.path.join(whole, "checkpoints"))) == ["4", "4.json", "6", "6.json"]


def test_config_json_names_the_commit_the_gpu_call_stamps(tmp_path, monkeypatch):
    """A tree copied to another machine may carry a .git with another HEAD: TRVAE_JAX_COMMIT
    (bench/gpu_call.sh, from .commit) is what config.json records; without it, the checkout's HEAD."""
    import subprocess

    from trvae_jax import run as run_lib

    monkeypatch.setenv("TRVAE_JAX_COMMIT", "feedbee")
    assert run_lib._versions()["git"] == "feedbee"
    monkeypatch.delenv("TRVAE_JAX_COMMIT")
    head = subprocess.run(["git", "-C", os.path.dirname(run_lib.__file__), "rev-parse", "HEAD"],
                          capture_output=True, text=True).stdout.strip() or None
    assert run_lib._versions()["git"] == head


def test_a_run_resumed_on_another_tree_keeps_every_commit_it_ran_on(tmp_path, monkeypatch):
    """config.json's segments list each process of a resumed run (iteration it started at, its
    versions), so a run that spans GPU calls keeps the first call's commit; the report's summary
    names them all. A resume from an earlier checkpoint drops the segments it rewinds past."""
    from trvae_jax import report

    d = str(tmp_path / "run")
    log = {"iters_per_chunk": 2, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1}
    monkeypatch.setenv("TRVAE_JAX_COMMIT", "aaaaaaa")
    run(_cfg(total_steps=96, log={**log, "time_limit_s": 1e-3}), d, quiet=True)  # stops after iteration 2
    monkeypatch.setenv("TRVAE_JAX_COMMIT", "bbbbbbb")
    run(_cfg(total_steps=96, log={**log, "time_limit_s": 1e-3}), d, resume=True, quiet=True)  # iterations 3-4
    seg = json.load(open(os.path.join(d, "config.json")))["segments"]
    assert [(s["from_iteration"], s["versions"]["git"]) for s in seg] == [(0, "aaaaaaa"), (2, "bbbbbbb")]
    # each process's compile seconds are in its own entry (no evaluation here: eval_every=0)
    assert all(s["compile_s"] > 0 and s["eval_compile_s"] == 0 for s in seg)
    # rewound to the iteration-2 checkpoint and resumed on a third tree: the 'bbbbbbb' segment is gone
    for name in ("4", "4.json"):
        path = os.path.join(d, "checkpoints", name)
        shutil.rmtree(path) if os.path.isdir(path) else os.remove(path)
    monkeypatch.setenv("TRVAE_JAX_COMMIT", "ccccccc")
    run(_cfg(total_steps=96, log=log), d, resume=True, quiet=True)
    seg = json.load(open(os.path.join(d, "config.json")))["segments"]
    assert [(s["from_iteration"], s["versions"]["git"]) for s in seg] == [(0, "aaaaaaa"), (2, "ccccccc")]
    assert report.summarize_run(d)[0]["commit"] == "aaaaaaa+ccccccc"
    assert report.summarize_run(d)[0]["compile_s"] == pytest.approx(sum(s["compile_s"] for s in seg), abs=0.01)
    # a config.json written before segments were kept reads as one segment from iteration 0
    meta = json.load(open(os.path.join(d, "config.json")))
    meta["versions"]["git"] = "ddddddd"
    del meta["segments"]
    json.dump(meta, open(os.path.join(d, "config.json"), "w"))
    assert report.summarize_run(d)[0]["commit"] == "ddddddd"
    assert report.summarize_run(d)[0]["compile_s"] is None  # not recorded then


def _in_turn(seeds, pattern, variants=("truestate",), **kw):
    return run_in_turn([dataclasses.replace(_cfg(variant=v), seed=s) for s in seeds for v in variants], pattern,
                       quiet=True, **kw)


def test_runs_in_turn_reuse_their_program_and_match_each_run_alone(tmp_path):
    """train.py --seeds (and several --variant's): each run's history is that of the run trained
    alone (a reused chunk carries nothing from the run before), the seeds differ, a run reuses the
    trainer of its own program only, and every directory is checked before anything trains."""
    pattern = str(tmp_path / "row-{variant}-s{seed}")
    alone = str(tmp_path / "alone")
    run(_cfg(seed=1), alone, quiet=True)
    out = _in_turn([0, 1], pattern, variants=("truestate", "pixels"))
    assert [s["run_dir"] for s in out] == [pattern.format(variant=v, seed=s) for s in (0, 1) for v in ("truestate", "pixels")]
    assert out[2]["trainer"] is out[0]["trainer"] and out[3]["trainer"] is out[1]["trainer"]
    assert out[1]["trainer"] is not out[0]["trainer"]
    last_segment = lambda d: json.load(open(os.path.join(d, "config.json")))["segments"][-1]  # noqa: E731
    # each run dir records whether its program was compiled for it or reused (seed 1's are reused)
    assert [last_segment(pattern.format(variant=v, seed=s))["reused_program"]
            for s in (0, 1) for v in ("truestate", "pixels")] == [False, False, True, True]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s" and not k.startswith("perf/")} for r in rows]  # noqa: E731
    assert strip(_rows(pattern.format(variant="truestate", seed=1))) == strip(_rows(alone))
    assert strip(_rows(pattern.format(variant="truestate", seed=0))) != strip(_rows(alone))
    # seed 2 is new, seed 0 is taken: without --resume nothing trains, not even seed 2
    with pytest.raises(config.ConfigError, match="already holds a run"):
        _in_turn([2, 0], pattern)
    assert not os.path.exists(pattern.format(variant="truestate", seed=2))
    # with it, the complete run costs nothing and the new one starts fresh
    done = os.path.join(pattern.format(variant="truestate", seed=0), "config.json")
    before = open(done).read()
    out = _in_turn([0, 2], pattern, resume=True)
    assert open(done).read() == before  # a complete run's files stay as they were
    assert out[0]["complete"] and [r["iteration"] for r in _rows(pattern.format(variant="truestate", seed=2))] == [1, 2, 3, 4]
    # a time limit too short for one run's start-up starts none
    short = _cfg(seed=3, log={"iters_per_chunk": 2, "eval_every": 0, "eval_episodes": 1, "time_limit_s": 5.0})
    out = run_in_turn([short], pattern, quiet=True)
    assert out[0]["not_started"] and not os.path.exists(pattern.format(variant="truestate", seed=3))
    with pytest.raises(config.ConfigError, match=r"must hold \{variant\}, e.g."):
        _in_turn([4], str(tmp_path / "s{seed}"), variants=("truestate", "pixels"))
