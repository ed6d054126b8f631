"""``train.py`` end to end (subprocess, as a user runs it) and its error messages."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _train(*args, timeout=900):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, str(ROOT / "train.py"), *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def _finite_return(out: str) -> float:
    m = re.search(r"final episode return (\S+?);? ", out + " ")
    assert m, out[-2000:]
    return float(m.group(1))


def _check_run_dir(run_dir: Path, variant: str):
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["config"]["variant"] == variant and cfg["versions"]["jax"]
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if "train/value_loss" in r]
    assert [r["iteration"] for r in train] == [1, 2, 3, 4]
    assert all(math.isfinite(r["train/value_loss"]) for r in train)
    assert any("eval/return" in r and math.isfinite(r["eval/return"]) for r in rows)
    assert (run_dir / "checkpoints" / "4.json").is_file() and (run_dir / "policy" / "policy.json").is_file()


def test_cpu_smoke_trvae_flock_7_agents(tmp_path):
    run_dir = tmp_path / "run"
    p = _train("--task", "flock", "--agents", "7", "--preset", "cpu-smoke", "--run-dir", str(run_dir))
    assert p.returncode == 0, p.stderr[-3000:]
    assert math.isfinite(_finite_return(p.stdout)), p.stdout
    assert "compiled the training chunk" in p.stdout
    _check_run_dir(run_dir, "trvae")


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["vae", "ae", "pixels", "truestate"])
def test_cpu_smoke_every_variant(tmp_path, variant):
    run_dir = tmp_path / variant
    p = _train("--task", "flock", "--agents", "7", "--preset", "cpu-smoke", "--variant", variant, "--run-dir", str(run_dir))
    assert p.returncode == 0, p.stderr[-3000:]
    assert math.isfinite(_finite_return(p.stdout)), p.stdout
    _check_run_dir(run_dir, variant)


@pytest.mark.parametrize("args, message", [
    (["--task", "swarm"], "unknown task 'swarm'"),
    (["--variant", "sac"], "unknown variant 'sac'"),
    (["--preset", "fast"], "unknown preset 'fast'"),
    (["--agents", "0"], "agents must be an integer >= 1"),
    (["--num-envs", "3", "--num-steps", "5", "--num-mini-batch", "4"], "do not divide"),
    (["--num-envs", "200000"], "rollout buffer needs"),
    (["--obs-noise", "agent", "--obs-noise-std", "1,2"], "one sigma per agent"),
])
def test_bad_input_one_clear_message(args, message):
    p = _train("--preset", "cpu-smoke", *args, timeout=300)  # the later flag wins
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert message in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]


def test_resume_without_checkpoint_is_an_error(tmp_path):
    p = _train("--preset", "cpu-smoke", "--run-dir", str(tmp_path / "empty"), "--resume", timeout=300)
    assert p.returncode == 2 and "no checkpoint" in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]
