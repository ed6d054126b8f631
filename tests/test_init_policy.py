"""``init_policy``: training that starts from a policy export (fine-tuning, warm starts). The
exported groups must arrive in every seed as exported, the rest must start as a fresh run does,
seeds must map to the export's own seeds, and an export that does not fit is refused before any
run directory is touched."""

import os

import jax
import numpy as np
import pytest
from test_run import _cfg  # the run tests' tiny config (tests/ is on sys.path under pytest)

from trvae_jax import checkpoint
from trvae_jax.run import run
from trvae_jax.trainer import make_train, seed_keys


def _export(tmp_path, name, cfg):
    """An export of ``cfg``'s seeds whose params are no fresh init's: seed s's are 3 x init + s + 1."""
    tr = make_train(cfg)
    params = tr.init_seeds(seed_keys(cfg)).train.params
    bump = np.arange(cfg.num_seeds, dtype=np.float32) + 1.0
    params = jax.tree.map(lambda x: 3.0 * x + bump.reshape((-1,) + (1,) * (x.ndim - 1)), params)
    d = str(tmp_path / name)
    checkpoint.export_policy(d, params, cfg, tr.env.action_size)
    return d, params


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_started_seeds_hold_the_exported_actor_and_a_fresh_critic(tmp_path):
    d, exported = _export(tmp_path, "two", _cfg(num_seeds=2))
    cfg = _cfg(num_seeds=2, init_policy=d)
    started = make_train(cfg).init_seeds(seed_keys(cfg), checkpoint.policy_starts(cfg, 2))
    fresh = make_train(_cfg(num_seeds=2)).init_seeds(seed_keys(cfg))
    for a, b in zip(_leaves(started.train.params["actor"]), _leaves(exported["actor"])):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_leaves(started.train.params["critic"]), _leaves(fresh.train.params["critic"])):
        np.testing.assert_array_equal(a, b)  # the critic is a fresh run's, from the same seed keys
    assert not np.allclose(_leaves(started.train.params["actor"])[0], _leaves(fresh.train.params["actor"])[0])

    one = _cfg(seed=1, init_policy=d)  # seed 1 alone starts from the export's seed 1
    s1 = make_train(one).init_seeds(seed_keys(one), checkpoint.policy_starts(one, 1))
    for a, b in zip(_leaves(s1.train.params["actor"]), _leaves(exported["actor"])):
        np.testing.assert_array_equal(a[0], b[1])
    with pytest.raises(checkpoint.CheckpointError, match="holds seeds 0-1; this run trains seeds 2-2"):
        checkpoint.policy_starts(_cfg(seed=2, init_policy=d), 1)

    d1, exported1 = _export(tmp_path, "one", _cfg())  # one exported seed starts every seed
    many = checkpoint.policy_starts(_cfg(num_seeds=3, seed=5, init_policy=d1), 3)
    for a, b in zip(_leaves(many["actor"]), _leaves(exported1["actor"])):
        np.testing.assert_array_equal(a, np.repeat(b, 3, axis=0))


def test_an_explicit_initial_std_replaces_the_exported_one(tmp_path):
    """``ppo.action_std_init`` > 0 is this run's exploration setting: the started actor explores at
    that std (closed form: std = 0.5 sigmoid(rho)) with every other exported weight kept; 0 keeps the
    export's own std."""
    d, exported = _export(tmp_path, "one", _cfg())
    tiny = {"num_envs": 2, "num_steps": 8, "ppo_epoch": 1, "num_mini_batch": 2}
    for std0 in (0.1, 0.0):
        cfg = _cfg(init_policy=d, ppo={**tiny, "action_std_init": std0})
        actor = make_train(cfg).init_seeds(seed_keys(cfg), checkpoint.policy_starts(cfg, 1)).train.params["actor"]
        rho, rho_exported = np.asarray(actor["params"]["std"]["rho"]), np.asarray(exported["actor"]["params"]["std"]["rho"])
        want = 0.1 if std0 else 0.5 / (1.0 + np.exp(-rho_exported))
        np.testing.assert_allclose(0.5 / (1.0 + np.exp(-rho)), want, rtol=1e-5)
        mean_kernel = actor["params"]["mean"]["kernel"]
        np.testing.assert_array_equal(np.asarray(mean_kernel), np.asarray(exported["actor"]["params"]["mean"]["kernel"]))


def test_an_export_that_does_not_fit_is_refused_by_name(tmp_path):
    dyn, _ = _export(tmp_path, "dyn", _cfg(action="DYN"))
    with pytest.raises(checkpoint.CheckpointError, match="acts on the DYN layer; this run's layer is PID"):
        checkpoint.policy_starts(_cfg(init_policy=dyn), 1)
    with pytest.raises(checkpoint.CheckpointError, match="acts on the DYN layer; this run's layer is RPM"):
        checkpoint.policy_starts(_cfg(action="RPM", init_policy=dyn), 1)  # same shapes, another layer
    full, _ = _export(tmp_path, "full", _cfg(env={"state_obs": "full"}))
    with pytest.raises(checkpoint.CheckpointError, match="parameter .* has shape .* there and .* in this run's networks"):
        checkpoint.policy_starts(_cfg(init_policy=full), 1)
    with pytest.raises(checkpoint.CheckpointError, match="missing or corrupt"):
        checkpoint.policy_starts(_cfg(init_policy=str(tmp_path / "nowhere")), 1)


def test_a_bad_init_policy_leaves_the_run_directory_as_it_was(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "config.json").write_text("{}")
    with pytest.raises(checkpoint.CheckpointError, match="missing or corrupt"):
        run(_cfg(init_policy=str(tmp_path / "nowhere")), str(d), overwrite=True, quiet=True)
    assert os.listdir(d) == ["config.json"] and (d / "config.json").read_text() == "{}"


@pytest.mark.parametrize("variant", ["trvae"])
def test_the_trust_region_anchor_starts_at_the_started_encoder(tmp_path, variant):
    """TRVAE's phi_old is derived from the started params, not from the fresh init they replace."""
    d, exported = _export(tmp_path, variant, _cfg(variant=variant))
    cfg = _cfg(variant=variant, init_policy=d)
    started = make_train(cfg).init_seeds(seed_keys(cfg), checkpoint.policy_starts(cfg, 1))
    for a, b, c in zip(_leaves(started.train.phi_old), _leaves(started.train.params["encoder"]), _leaves(exported["encoder"])):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(b, c)
