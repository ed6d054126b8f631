"""Sweeps in one program (trvae_jax/sweep.py): a grid point trained among other members is the run
of that point's config alone, each point writes a run directory of its own that the rest of the
project reads unchanged, resume continues the sweep, and bad grids get one clear message."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trvae_jax import checkpoint, config, report
from trvae_jax import sweep as sweep_lib
from trvae_jax.run import run
from trvae_jax.trainer import make_train, seed_keys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cfg(**kw):
    over = dict(variant="truestate", agents=2, total_steps=64,
                ppo={"num_envs": 2, "num_steps": 8, "ppo_epoch": 2, "num_mini_batch": 2},
                log={"iters_per_chunk": 2, "eval_every": 2, "eval_episodes": 1, "checkpoint_every": 1})
    over.update(kw)
    return config.make_config("cpu-smoke", **over)


def _rows(d):
    return [json.loads(line) for line in open(os.path.join(d, "metrics.jsonl"))]


def test_grid_points_names_and_member_layout():
    s = sweep_lib.parse_grid(["repr.beta2=0,1e-6", "ppo.actor_lr=5e-4,1e-3,2e-3"])
    assert [tuple(p.values()) for p in s.points] == [(0.0, 5e-4), (0.0, 1e-3), (0.0, 2e-3),
                                                    (1e-6, 5e-4), (1e-6, 1e-3), (1e-6, 2e-3)]
    assert s.point_name(s.points[3]) == "repr.beta2=1e-06+ppo.actor_lr=0.0005"
    v = sweep_lib.member_values(s, 2)  # point-major: each point's value once per seed
    np.testing.assert_array_equal(v["repr.beta2"], np.float32([0, 0, 0, 0, 0, 0, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6]))
    np.testing.assert_array_equal(v["ppo.actor_lr"][:6], np.float32([5e-4, 5e-4, 1e-3, 1e-3, 2e-3, 2e-3]))
    assert sweep_lib.program_config(_cfg(num_seeds=2), s).num_seeds == 12


@pytest.mark.parametrize("items, message", [
    (["ppo.actor_lrr=1e-3"], "did you mean ppo.actor_lr"),
    (["ppo.num_envs=8,16"], "cannot vary inside one program"),
    (["repr.beta2=1e-6", "repr.beta2=1e-5"], "given twice"),
    (["repr.beta2=1e-6,1e-6"], "value 1e-06 is given twice"),
    (["repr.beta2=small"], "comma-separated numbers"),
    (["repr.beta2"], "NAME=V1,V2"),
    ([], "at least one --grid"),
])
def test_bad_grids_are_refused_by_name(items, message):
    with pytest.raises(config.ConfigError, match=message):
        sweep_lib.parse_grid(items)


def test_points_are_validated_and_unused_fields_refused():
    with pytest.raises(config.ConfigError, match=r"point ppo.actor_lr=-0.001: ppo.actor_lr must be"):
        sweep_lib.point_configs(_cfg(), sweep_lib.parse_grid(["ppo.actor_lr=1e-3,-1e-3"]))
    for variant, name in (("vae", "repr.beta2"), ("truestate", "repr.beta1"), ("mat", "ppo.critic_lr"),
                          ("pixels", "repr.encoder_lr"), ("trvae", "repr.ae_lambda")):
        with pytest.raises(config.ConfigError, match=f"variant '{variant}' does not use it"):
            sweep_lib.point_configs(_cfg(variant=variant), sweep_lib.parse_grid([f"{name}=1e-3,1e-2"]))
    for variant, name in (("trvae", "repr.beta2"), ("vae", "repr.beta1"), ("ae", "repr.ae_lambda"),
                          ("mat", "ppo.actor_lr"), ("truestate", "ppo.critic_lr")):
        assert len(sweep_lib.point_configs(_cfg(variant=variant), sweep_lib.parse_grid([f"{name}=1e-3,1e-2"]))) == 2


# Slow: both end-to-end sweep tests pass alone (88 s and 92 s on the 2-core CPU), but in one full-suite
# run of 2026-12-17 the first sat past 7 minutes after 160 other tests (cause not found; the suite
# was stopped). Out of the fast suite until that is understood: run with -m slow.
@pytest.mark.slow
def test_a_point_among_members_trains_as_its_own_run():
    """Two learning rates x 2 seeds in one program: each point's members give the metrics and
    parameters of that point's config trained alone (float reassociation aside), and the two
    points differ (the traced value reaches the optimiser)."""
    cfg = _cfg(num_seeds=2)
    s = sweep_lib.parse_grid(["ppo.actor_lr=5e-4,3e-3", "ppo.ent_coef=0.01"])
    prog = make_train(sweep_lib.program_config(cfg, s))
    r = prog.init_seeds(jnp.tile(seed_keys(cfg), (2, 1)))
    r = r.replace(hyper={n: jnp.asarray(v) for n, v in sweep_lib.member_values(s, 2).items()})
    r, m = prog.chunk(r)
    for i, point_cfg in enumerate(sweep_lib.point_configs(cfg, s)):
        alone = make_train(point_cfg)
        ra, ma = alone.chunk(alone.init_seeds(seed_keys(point_cfg)))
        sl = slice(2 * i, 2 * i + 2)
        for k in ("policy_loss", "value_loss", "grad_norm/actor", "episode_return"):
            np.testing.assert_allclose(np.asarray(m[k])[sl], np.asarray(ma[k]), rtol=2e-4, atol=1e-6, err_msg=k)
        # Adam turns float noise in near-zero gradients into steps of up to lr: compare to lr's scale
        jax.tree.map(lambda a, b: np.testing.assert_allclose(np.asarray(a)[sl], np.asarray(b), rtol=0, atol=0.1 * point_cfg.ppo.actor_lr),
                     r.train.params["actor"], ra.train.params["actor"])
    actor = jax.tree.leaves(r.train.params["actor"])
    moved = [float(np.max(np.abs(np.asarray(x)[0] - np.asarray(x)[2]))) for x in actor]
    assert max(moved) > 2e-3  # lr 5e-4 and 3e-3 (same seed, 4 Adam steps) ended in different actors


@pytest.mark.slow
def test_sweep_run_dirs_read_as_runs_and_resume_continues_the_sweep(tmp_path):
    d = str(tmp_path / "sweep")
    s = sweep_lib.parse_grid(["ppo.ent_coef=0,0.05"])
    whole = str(tmp_path / "whole")
    run(_cfg(num_seeds=2), whole, quiet=True, sweep=s)
    out = run(_cfg(num_seeds=2, total_steps=32), d, quiet=True, sweep=s)  # half the budget
    assert [os.path.basename(p["run_dir"]) for p in out["points"]] == ["ppo.ent_coef=0.0", "ppo.ent_coef=0.05"]
    meta = json.load(open(os.path.join(d, "sweep.json")))
    assert meta["grid"] == {"ppo.ent_coef": [0.0, 0.05]} and meta["config"]["num_seeds"] == 2
    assert os.path.isdir(os.path.join(d, "checkpoints"))
    # a longer budget resumes the same sweep (total_steps may differ on resume) to the whole run's numbers
    run(_cfg(num_seeds=2), d, resume=True, quiet=True, sweep=s)
    for name, ent in (("ppo.ent_coef=0.0", 0.0), ("ppo.ent_coef=0.05", 0.05)):
        p = os.path.join(d, name)
        cfg_p = config.from_dict(json.load(open(os.path.join(p, "config.json")))["config"])
        assert cfg_p.ppo.ent_coef == ent and cfg_p.num_seeds == 2
        assert f"ppo.ent_coef={ent!r}" in report.method_name(cfg_p)  # the report tells the points apart
        rows, ref = _rows(p), _rows(os.path.join(whole, name))
        assert [r["iteration"] for r in rows if "train/value_loss" in r] == [1, 2, 3, 4]
        train = [r for r in rows if "train/value_loss" in r]
        want = [r for r in ref if "train/value_loss" in r]
        assert all(len(r["train/episode_return_seeds"]) == 2 for r in train)
        np.testing.assert_allclose([r["train/value_loss"] for r in train], [r["train/value_loss"] for r in want], rtol=1e-5)
        evals = [r for r in rows if "eval/return" in r]
        assert len(evals) == 2 and len(evals[-1]["eval/return_seeds"]) == 2
        act = checkpoint.load_policy(p, seed_index=1)  # the point's export: its 2 seeds
        assert act(np.zeros((2, 12), np.float32)).shape == (2, 3)
    with pytest.raises(checkpoint.CheckpointError, match="not by the sweep"):
        run(_cfg(num_seeds=2, total_steps=128), d, resume=True, quiet=True, sweep=sweep_lib.parse_grid(["ppo.ent_coef=0,0.1"]))
    with pytest.raises(checkpoint.CheckpointError, match="different config|not by a run without"):
        run(_cfg(num_seeds=2, total_steps=128), d, resume=True, quiet=True)


def test_cli_grid_errors_are_one_line():
    p = subprocess.run([sys.executable, "train.py", "--variant", "vae", "--grid", "repr.beta2=0,1e-6"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "error: --grid repr.beta2: variant 'vae' does not use it" in p.stderr
    assert "Traceback" not in p.stderr
