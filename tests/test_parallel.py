"""--devices: the one program over several devices (trvae_jax/parallel.py), on 4 forced host
CPU devices: 1, 2 and 4 devices agree (data parallel on 4, member parallel on 2, and a data
parallel run on 2 that resumes on 4), the sharded chunk compiles
once, a checkpoint of 2 devices resumes on 4; bad layouts get a clear error."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trvae_jax import config, parallel

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def multi(tmp_path_factory):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, str(ROOT / "tests" / "multidevice_worker.py"), str(tmp_path_factory.mktemp("md"))],
                       capture_output=True, text=True, timeout=900, env=env, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_one_two_and_four_devices_give_the_same_metrics(multi):
    """Same config, same seeds: float reassociation only (sums split over devices)."""
    ref = multi["metrics"]["1"]
    for name in ("data4", "members2"):
        for a, b in zip(ref, multi["metrics"][name]):  # two chunks, the second from the compiled program
            for k in ("value_loss", "policy_loss", "entropy", "reward_mean", "advantage_raw_std"):
                np.testing.assert_allclose(b[k], a[k], rtol=2e-4, atol=2e-6, err_msg=f"{name} {k}")
    assert multi["specs"]["data4"] == [None, "devices"]  # envs stay split after a chunk
    assert multi["specs"]["members2"] == ["devices"]  # seeds split


def test_a_checkpoint_written_on_two_devices_resumes_on_four(multi):
    assert multi["cut_at"] == 1  # the 2-device run stopped after 1 of 3 iterations ...
    assert len(multi["whole"]) == len(multi["moved"]) == 3  # ... and the 4-device resume finished it
    np.testing.assert_allclose(multi["moved"], multi["whole"], rtol=2e-4)


@pytest.mark.parametrize("over, match", [
    (dict(devices=3), "ppo.num_envs must be a multiple of 3"),
    (dict(devices=8), "this host has 4"),
    (dict(devices=2, device_mode="members", num_seeds=3), "--num-seeds must be a multiple of 2"),
    (dict(devices=0), "devices must be an integer >= 1"),
    (dict(device_mode="pipeline"), "device_mode must be one of data, members"),
])
def test_layouts_that_cannot_be_made_are_refused(over, match):
    cfg = config.make_config("cpu-smoke", **{"ppo": {"num_envs": 4}, **over})
    with pytest.raises(config.ConfigError, match=match):
        parallel.check(cfg, available=4)
