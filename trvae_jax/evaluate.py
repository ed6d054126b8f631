"""Evaluate a trained policy: ``python -m trvae_jax.evaluate --run-dir DIR [--episodes N] [--video out.mp4]``.

Loads the run's policy export, runs N deterministic episodes (latent mean, mean action) in one
jitted rollout (one episode when the env uses no randomness: then all N are the same) and writes ``DIR/eval.json`` (per-episode team return, mean, std, IQM). With
``--video`` it renders the first episode outside the rollout program: an overview camera of the
swarm, ray-cast with our own camera code (no OpenGL), next to every drone's RGB and depth-code
frames, written as H.264 mp4 with PyAV (``pip install trvae-jax[video]``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, NamedTuple

import numpy as np


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (rliable's aggregate)."""
    x = np.sort(np.asarray(x, float))
    n = len(x)
    lo, hi = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return float(np.mean(x[lo:hi] if hi > lo else x))


def leader_and_followers(agent_returns) -> str:
    """'leader -12.3, followers -4.5': agent 0's return and the others' sum (both MAQC tasks)."""
    a = np.asarray(agent_returns, float)
    return f"leader {a[0]:.2f}, followers {a[1:].sum():.2f}"


def distinct_episodes(env, episodes: int) -> int:
    """How many of ``episodes`` deterministic episodes can differ: 1 when the env uses no
    randomness (every episode from its fixed reset is the same), else all of them."""
    return 1 if env.deterministic_episodes else episodes


class Episodes(NamedTuple):
    """What ``episode_returns`` gives back."""

    returns: Any
    """f32[E]: each env's team return (the sum over steps of the reward every agent gets)."""
    agent_returns: Any
    """f32[E, N]: each agent's own reward term summed over the same steps (MAQC: agent 0 the
    leader's distance to its target, the others the followers' terms); they sum to ``returns``."""
    records: Any
    """What ``record(state)`` kept per step, stacked over time, or None."""


def episode_returns(act_fn, env, key, num_envs: int, *, axis_name: str | None = None, record=None) -> Episodes:
    """One episode from reset in each of ``num_envs`` envs, as one ``lax.scan`` (traceable).

    The one evaluation loop: the trainer's periodic evaluation and the ``evaluate`` CLI both
    call it. Args: ``act_fn(obs, key) -> actions [E, N, A]``; ``env`` without auto-reset;
    ``axis_name`` an outer vmap axis (seeds) for the env's render decision; ``record(state)``
    picks what to keep per step. A step counts while its env has not ended (the step that ends it
    included). The per-agent returns say which agent's term a return is made of (a plateau of the
    team return can be the leader's or the followers').
    """
    import jax
    import jax.numpy as jnp

    k_env, k_act = jax.random.split(key)
    s = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))

    def step(carry, k):
        s, ret, agent_ret, alive = carry
        s = env.step_batch(s, act_fn(s.obs, k), axis_name)
        ret = ret + alive * s.reward[:, 0]
        agent_ret = agent_ret + alive[:, None] * s.agent_reward
        alive = alive * (1.0 - s.done.astype(ret.dtype))
        return (s, ret, agent_ret, alive), (record(s) if record is not None else None)

    init = (s, jnp.zeros((num_envs,)), jnp.zeros((num_envs, env.num_agents)), jnp.ones((num_envs,)))
    (_, ret, agent_ret, _), rec = jax.lax.scan(step, init, jax.random.split(k_act, env.episode_steps))
    return Episodes(ret, agent_ret, rec)


def rollout(act, env, episodes: int, seed: int = 0, keep_poses: bool = False):
    """Deterministic episodes of a loaded policy, jitted: ``Episodes`` (team and per-agent returns
    [episodes], and the poses / frames of episode 0 for the video)."""
    import jax

    def record(s):
        lm = env.landmark_poses_of(jax.tree.map(lambda x: x[0], s.data)) if s.data is not None else None
        return s.drones.pos[0], s.drones.quat[0], lm, s.obs.pixels[0] if s.obs.pixels is not None else None

    run = lambda key: episode_returns(lambda obs, k: act(obs), env, key, episodes,  # noqa: E731
                                      record=record if keep_poses else None)
    return jax.jit(run)(jax.random.PRNGKey(seed))


def _overview_frames(pos, quat, lm, width=192, height=144):
    """Overview: a camera 2 m behind-left of and 1.1 m above the swarm centre, looking at it."""
    import jax
    import jax.numpy as jnp

    from envs.maqc import camera

    cfg = camera.CameraConfig(width=width, height=height, near=0.05, far=12.0)

    def one(p, q, lmp, lmq):
        centre = jnp.mean(p, axis=0)
        eye = centre + jnp.array([-1.4, -1.4, 1.1])
        basis = camera.look_at(eye[None], centre[None])
        return camera.render_views(*basis, p, q, lmp, lmq, cfg).rgba[0]

    lmp, lmq = lm if lm is not None else (jnp.zeros((pos.shape[0], 0, 3)), jnp.zeros((pos.shape[0], 0, 4)))
    return np.asarray(jax.jit(jax.vmap(one))(pos, quat, lmp, lmq))


def compose(overview: np.ndarray, pixels: np.ndarray | None) -> np.ndarray:
    """One video frame: the overview on the left, a column per drone (RGB over depth code), 2x."""
    h = overview.shape[0]
    if pixels is None:
        img = overview[..., :3]
    else:
        cols = []
        for i in range(pixels.shape[0]):
            rgb = pixels[i, ..., :3]
            dep = np.repeat(pixels[i, ..., 3:4], 3, axis=-1)
            col = np.concatenate([rgb, dep], axis=0)  # 96 x 64
            pad = np.full((h - col.shape[0], col.shape[1], 3), 255, np.uint8) if h > col.shape[0] else None
            cols.append(col if pad is None else np.concatenate([col, pad], axis=0)[:h])
        img = np.concatenate([overview[..., :3]] + cols, axis=1)
    img = np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)
    return img[: img.shape[0] // 2 * 2, : img.shape[1] // 2 * 2]  # even sizes for H.264


def write_mp4(path: str, frames: np.ndarray, fps: int = 24) -> None:
    try:
        import av
    except ImportError as e:
        raise SystemExit(f"--video needs PyAV: pip install 'trvae-jax[video]' ({e})") from None
    with av.open(path, mode="w") as out:
        stream = out.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True, help="a train.py run directory (uses its policy/ export)")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0, help="seed of the evaluation envs (the policy of trained seed 0)")
    ap.add_argument("--video", default=None, help="write an mp4 of the first episode here")
    ap.add_argument("--still", default=None, help="write one frame of that video as a PNG here (no PyAV needed)")
    ap.add_argument("--still-step", type=int, default=120, help="control step of the --still frame")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")

    from trvae_jax.checkpoint import CheckpointError, load_policy
    from trvae_jax.trainer import make_env

    try:
        act_fn = load_policy(args.run_dir, seed_index=0)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg = act_fn.config
    env = make_env(cfg, auto_reset=False)
    if not 0 <= args.still_step < env.episode_steps:
        ap.error(f"--still-step must be in [0, {env.episode_steps})")
    distinct = distinct_episodes(env, args.episodes)
    if distinct < args.episodes:
        print(f"the env and the deterministic policy use no randomness: the {args.episodes} episodes are one; running it once")
    ret, agent_ret, rec = rollout(act_fn, env, distinct, args.seed, keep_poses=bool(args.video or args.still))
    ret, agent_ret = np.asarray(ret, float), np.asarray(agent_ret, float)
    out = {"run_dir": args.run_dir, "variant": cfg.variant, "task": cfg.task_name, "agents": cfg.agents,
           "episodes": args.episodes, "distinct_episodes": distinct, "episode_steps": env.episode_steps,
           "returns": ret.tolist(), "mean": float(ret.mean()), "std": float(ret.std()), "iqm": iqm(ret),
           "agent_returns_mean": agent_ret.mean(axis=0).tolist()}
    with open(os.path.join(args.run_dir, "eval.json"), "w") as f:
        json.dump(out, f, indent=1)
    print(f"{args.episodes} deterministic episodes: return {out['mean']:.2f} +- {out['std']:.2f} (IQM {out['iqm']:.2f}; "
          f"{leader_and_followers(out['agent_returns_mean'])}); wrote {os.path.join(args.run_dir, 'eval.json')}")
    if args.video or args.still:
        pos, quat, lm, pixels = (None if x is None else (tuple(np.asarray(y) for y in x) if isinstance(x, tuple) else np.asarray(x))
                                 for x in rec)
        over = _overview_frames(pos, quat, lm)
        frames = np.stack([compose(over[t], None if pixels is None else pixels[t]) for t in range(len(over))])
        if args.still:
            from envs.maqc.render_sheet import write_png

            write_png(args.still, frames[args.still_step])
            print(f"wrote {args.still} (step {args.still_step}, {frames.shape[2]}x{frames.shape[1]})")
        if args.video:
            write_mp4(args.video, frames)
            print(f"wrote {args.video} ({len(frames)} frames, {frames.shape[2]}x{frames.shape[1]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
