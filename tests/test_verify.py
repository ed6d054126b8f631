"""The fidelity tool on the public fixtures, and on altered copies (it must be able to fail)."""

import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _verify(directory, *extra):
    cmd = [sys.executable, "-m", "envs.maqc.verify", str(directory), *extra]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=3000)


def _verify_in_two_halves(fixtures_dir, group, rest):
    """The fixture files matching ``group`` and those matching ``rest``, in two processes at once:
    the checks are compile-bound and single-threaded, and CI has two cores."""
    procs = [subprocess.Popen([sys.executable, "-m", "envs.maqc.verify", str(fixtures_dir), "--only", only], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for only in (group, rest)]
    outs = [p.communicate(timeout=3000) for p in procs]
    for p, (out, err) in zip(procs, outs):
        print(out[-6000:], err[-3000:])
        assert p.returncode == 0, out + err
        assert " 0 failed" in out and "FAIL" not in out
    return [int(out.rsplit(" passed,", 1)[0].rsplit("\n", 1)[-1]) for out, _ in outs]


def test_verify_public_fixtures_float32(fixtures_dir):
    """Every fixture file but the DYN and RPM closed loops (the slow test below): PID's closed loop
    (the paper's layer) in one process, the physics, camera, controllers, action layers, rewards
    and constants in the other."""
    rows = _verify_in_two_halves(fixtures_dir, r"closed_loop_pid", r"^(?!closed_loop_)")
    assert rows[0] >= 14 and rows[1] >= 70  # both halves ran their checks


# slow: about 120 s cold; their action layers (action_layers.npz) and DYN's open-loop physics
# (physics_*.npz) stay in the fast check above
@pytest.mark.slow
def test_verify_closed_loop_dyn_and_rpm_float32(fixtures_dir):
    rows = _verify_in_two_halves(fixtures_dir, r"closed_loop_dyn", r"closed_loop_rpm")
    assert min(rows) >= 10


# slow: the opt-in closed-form contacts against the fixtures (about 55 s); the default physics' fixtures stay fast
@pytest.mark.slow
def test_verify_physics_with_jax_contacts(fixtures_dir):
    """backend='jax_contacts' meets the physics fixtures' tolerances and finds PyBullet's first
    ground contacts at the same physics steps as backend='mjx' does (the same closed-form shape)."""
    backends = ("mjx", "jax_contacts")
    procs = [subprocess.Popen([sys.executable, "-m", "envs.maqc.verify", str(fixtures_dir), "--only", "physics_",
                               "--backend", b], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for b in backends]  # at once: compile-bound and single-threaded
    first = {}
    for b, p in zip(backends, procs):
        out, err = p.communicate(timeout=3000)
        assert p.returncode == 0 and " 0 failed" in out, out[-4000:] + err[-2000:]
        first[b] = [line.split("(diffs", 1)[1] for line in out.splitlines() if "first contact step" in line]
    assert len(first["mjx"]) == 2 and first["jax_contacts"] == first["mjx"]


@pytest.mark.slow
def test_verify_public_fixtures_float64(fixtures_dir):
    r = _verify(fixtures_dir, "--x64")
    print(r.stdout[-6000:], r.stderr[-3000:])
    assert r.returncode == 0, r.stdout + r.stderr


def test_verify_fails_on_corrupted_fixture(fixtures_dir, tmp_path):
    f = dict(np.load(fixtures_dir / "pid_cases.npz"))
    f["rpm"] = f["rpm"] + 1.0  # 1 RPM off: over the 0.1 RPM float32 tolerance
    np.savez(tmp_path / "pid_cases.npz", **f)
    r = _verify(tmp_path)
    assert r.returncode == 1, r.stdout
    assert "FAIL" in r.stdout and "pid_cases (200 calls): rpm" in r.stdout


@pytest.mark.slow
def test_verify_takes_sizes_from_the_files(fixtures_dir, tmp_path):
    """Other swarm sizes and case counts: a rewards file for N=5 made by an independent NumPy
    transcription of the code's rewards, and a 2-case cut of the single-drone physics."""
    rng = np.random.default_rng(7)
    pos = rng.uniform([-2, -2, 0], [2, 2, 2], size=(30, 5, 3))
    flock = np.empty((30, 5))
    lf = np.empty((30, 5))
    for k in range(30):
        p = pos[k]
        flock[k, 0] = -np.linalg.norm(np.array([0, 0, 1]) - p[0]) ** 2
        lf[k, 0] = -np.linalg.norm(np.array([0, 0, 0.5]) - p[0]) ** 2
        for i in range(1, 5):
            flock[k, i] = -((p[i - 1, 2] - p[i, 2]) ** 2)
            lf[k, i] = -(1 / 5) * np.linalg.norm(np.array([p[i, 0], p[i, 1], p[0, 2]]) - p[i]) ** 2
    np.savez(tmp_path / "rewards.npz", N5_pos=pos, N5_flock_reward=flock, N5_flock_reward_sum=flock.sum(1),
             N5_leader_follower_reward=lf, N5_leader_follower_reward_sum=lf.sum(1))
    ph = dict(np.load(fixtures_dir / "physics_single.npz"))
    keep = {k: (v[[0, 4]] if v.ndim and v.shape[0] == 6 else v) for k, v in ph.items()}
    keep["rpm"] = keep["rpm"][:, :100]
    for k in list(keep):
        if k.startswith(("DYN_", "PYB_")):
            keep[k] = keep[k][:, :100]
    np.savez(tmp_path / "physics_cut.npz", **keep)
    r = _verify(tmp_path)
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rewards N=5 flock" in r.stdout
    assert "physics_cut.npz PYB open loop (2 cases" in r.stdout
    # and the same folder with one reward off fails
    flock[3, 2] += 1e-3
    np.savez(tmp_path / "rewards.npz", N5_pos=pos, N5_flock_reward=flock, N5_flock_reward_sum=flock.sum(1))
    (tmp_path / "physics_cut.npz").unlink()
    r = _verify(tmp_path)
    assert r.returncode == 1 and "FAIL" in r.stdout


def test_verify_empty_dir_is_an_error(tmp_path):
    r = _verify(tmp_path)
    assert r.returncode == 2 and "no fixture files" in r.stderr
    r = _verify(tmp_path / "missing")
    assert r.returncode == 2 and "not a directory" in r.stderr
