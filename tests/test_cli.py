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


def _finite_return(out: str, run_dir: Path | None = None) -> float:
    """The return train.py prints last; with ``run_dir``, that run's line of a several-run process."""
    prefix = f"{re.escape(str(run_dir))}: " if run_dir is not None else ""
    m = re.search(prefix + r"final episode return (\S+?);? ", out + " ")
    assert m, out[-2000:]
    return float(m.group(1))


def _check_run_dir(run_dir: Path, variant: str):
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["config"]["variant"] == variant and cfg["versions"]["jax"]
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if "train/value_loss" in r]
    assert [r["iteration"] for r in train] == [1, 2, 3, 4]
    assert all(math.isfinite(r["train/value_loss"]) for r in train)
    evals = [r for r in rows if "eval/return" in r]
    assert evals and all(math.isfinite(r["eval/return"]) for r in evals)
    for r in evals:  # each drone's term, leader first: they add up to the team return
        assert len(r["eval/agent_return_seeds"][0]) == cfg["config"]["agents"]
        assert sum(r["eval/agent_return_seeds"][0]) == pytest.approx(r["eval/return_seeds"][0], rel=1e-5)
    assert (run_dir / "checkpoints" / "4.json").is_file() and (run_dir / "policy" / "policy.json").is_file()


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    # 4 agents keep the fast suite fast; the slow test below trains every variant with 7
    p = _train("--task", "flock", "--agents", "4", "--preset", "cpu-smoke", "--run-dir", str(run_dir), "--tensorboard")
    return run_dir, p


def test_cpu_smoke_trvae_flock(smoke_run):
    run_dir, p = smoke_run
    assert p.returncode == 0, p.stderr[-3000:]
    assert math.isfinite(_finite_return(p.stdout)), p.stdout
    assert "compiled the training chunk" in p.stdout
    assert "Failed to import" not in p.stdout + p.stderr  # MJX's optional-Warp notice is dropped
    _check_run_dir(run_dir, "trvae")


def _tensorboard_scalars(folder: Path) -> dict:
    """{tag: [(step, value)]} read straight from the TFRecord event files (no TensorBoard needed)."""
    import struct

    from tensorboardX.proto import event_pb2

    out: dict = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


def test_tensorboard_events_hold_the_logged_metrics(smoke_run):
    run_dir, p = smoke_run
    assert p.returncode == 0, p.stderr[-3000:]
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    tb = _tensorboard_scalars(run_dir / "tb")
    for tag in ("train/value_loss", "train/posterior_loss", "eval/return"):
        want = [(r["env_steps"], r[tag]) for r in rows if tag in r and math.isfinite(r[tag])]
        assert want and [s for s, _ in tb[tag]] == [s for s, _ in want], tag
        assert [v for _, v in tb[tag]] == pytest.approx([v for _, v in want], rel=1e-6), tag


def test_evaluate_writes_eval_json_and_a_video(smoke_run):
    av = pytest.importorskip("av")  # in the [test] extra: CI always has it
    import numpy as np

    run_dir, p = smoke_run
    assert p.returncode == 0, p.stderr[-3000:]
    video, still = run_dir / "eval.mp4", run_dir / "still.png"
    e = subprocess.run([sys.executable, "-m", "trvae_jax.evaluate", "--run-dir", str(run_dir), "--episodes", "2",
                        "--video", str(video), "--still", str(still), "--still-step", "120"],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert e.returncode == 0, e.stderr[-3000:]
    ev = json.loads((run_dir / "eval.json").read_text())
    # deterministic policy, no observation noise: the 2 episodes are one (test_trainer checks they are equal)
    assert (ev["episodes"], ev["distinct_episodes"], len(ev["returns"])) == (2, 1, 1)
    assert math.isfinite(ev["returns"][0]) and ev["mean"] == ev["iqm"] == pytest.approx(ev["returns"][0])
    assert sum(ev["agent_returns_mean"]) == pytest.approx(ev["mean"], rel=1e-5)
    with av.open(str(video)) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    frame = decoded[0]
    assert frame.shape == (288, 2 * (192 + 4 * 64), 3)  # overview + 4 drone columns, 2x
    assert frame.std() > 10  # not blank
    assert len(decoded) == 242
    # the still is the video's frame 120, losslessly (the mp4 is H.264: close, not equal)
    import matplotlib.image

    png = np.round(matplotlib.image.imread(str(still))[..., :3] * 255).astype(int)
    assert png.shape == frame.shape
    assert np.abs(png - decoded[120].astype(int)).mean() < 6.0


@pytest.fixture(scope="module")
def baselines_run(tmp_path_factory):
    """Both baselines through train.py at smoke size (2 agents), one process, one after the other
    (``--variant ma2cl,mat``, as bench/gpu_seeds.sh runs them): what a user types, in the fast
    suite at the price of one process start."""
    root = tmp_path_factory.mktemp("baselines")
    p = _train("--agents", "2", "--preset", "cpu-smoke", "--variant", "ma2cl,mat", "--run-dir", str(root / "{variant}"))
    return root, p


@pytest.mark.parametrize("variant", ["ma2cl", "mat"])
def test_cpu_smoke_baselines(baselines_run, variant):
    """Each baseline's run dir holds its own metrics, and its policy export acts."""
    root, p = baselines_run
    assert p.returncode == 0, p.stderr[-3000:]
    run_dir = root / variant
    assert math.isfinite(_finite_return(p.stdout, run_dir)), p.stdout[-3000:]
    _check_run_dir(run_dir, variant)
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    if variant == "ma2cl":  # the auxiliary loss near chance (log of B N candidates) at the start
        losses = [r["train/ma2cl_loss"] for r in rows if "train/ma2cl_loss" in r]
        assert len(losses) == 4 and all(0.5 * math.log(126 * 2) < x < 2 * math.log(126 * 2) for x in losses), losses
    else:  # MAT has no separate critic: its one transformer gets the whole loss's gradient
        train = [r for r in rows if "train/value_loss" in r]
        assert all("train/grad_norm/critic" not in r for r in train)
        assert all(0 < r["train/grad_norm/transformer"] < math.inf for r in train), train
    from trvae_jax.checkpoint import load_policy

    act = load_policy(str(run_dir))
    import numpy as np

    obs = np.zeros((3, 2, 48, 64, 4), np.uint8)
    a = np.asarray(act(obs))
    assert a.shape == (3, 2, 3) and np.isfinite(a).all()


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
    (["--obs-noise-std", "5"], "obs_noise is 'none'"),
    (["--set", "ppo.actorlr=1e-3"], "did you mean ppo.actor_lr"),
    (["--set", "env.reset_controller=maybe"], "expected true or false"),
    (["--seeds", "0,x", "--run-dir", "r-s{seed}"], "--seeds takes comma-separated integers"),
    (["--seeds", "1,1", "--run-dir", "r-s{seed}"], "two runs would share a run dir: r-s1"),
    (["--seeds", "0,1", "--run-dir", "r"], "--run-dir for several runs must hold {seed}"),
    (["--seeds", "0,1"], "runs in turn need --run-dir"),
    (["--variant", "pixels,ae", "--seeds", "0,1", "--run-dir", "r-s{seed}"], "must hold {variant} and {seed}"),
    (["--seeds", "0,1", "--run-dir", "r-{agents}-s{seed}"], "only {seed} and {variant} are filled in"),
    (["--variant", "pixels,sac", "--run-dir", "r-{variant}"], "unknown variant 'sac'"),
    (["--seeds", "0,1", "--num-seeds", "2", "--run-dir", "r-s{seed}"], "exclude --num-seeds"),
])
def test_bad_input_one_clear_message(args, message):
    p = _train("--preset", "cpu-smoke", *args, timeout=300)  # the later flag wins
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert message in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]


def test_resume_without_checkpoint_is_an_error(tmp_path):
    p = _train("--preset", "cpu-smoke", "--run-dir", str(tmp_path / "empty"), "--resume", timeout=300)
    assert p.returncode == 2 and "no checkpoint" in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]


@pytest.mark.slow
def test_resume_after_kill_9_continues_bit_identically(tmp_path):
    """A TRVAE run killed by SIGKILL (no clean stop: mid-chunk or mid-checkpoint) resumes from its
    newest complete checkpoint and ends with every metric value equal to the uninterrupted run's."""
    import signal
    import time

    args = ["--preset", "cpu-smoke", "--variant", "trvae", "--agents", "2", "--total-steps", "768",
            "--iters-per-chunk", "1", "--eval-every", "2", "--set", "log.eval_episodes=1"]
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    p = _train(*args, "--run-dir", str(whole))
    assert p.returncode == 0, p.stderr[-3000:]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, str(ROOT / "train.py"), *args, "--run-dir", str(cut)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    t0 = time.time()
    while not (cut / "checkpoints" / "2.json").exists():
        assert proc.poll() is None and time.time() - t0 < 900, "the run ended before its second checkpoint"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    p = _train(*args, "--run-dir", str(cut), "--resume")
    assert p.returncode == 0, p.stderr[-3000:]
    assert re.search(r"resumed from \S+/checkpoints/(\d+) \(iteration \1,", p.stdout), p.stdout[-2000:]

    def values(d):
        clock = ("wall_s", "perf/env_steps_per_s", "eval/seconds")
        return [{k: v for k, v in json.loads(x).items() if k not in clock} for x in (d / "metrics.jsonl").open()]

    a, b = values(whole), values(cut)
    assert [r["iteration"] for r in b] == [r["iteration"] for r in a] and len(a) == 6 + 3  # 6 train rows, 3 evals
    assert b == a  # every value equal, not merely close
