"""Contact sheet of every drone's camera: ``python -m envs.maqc.render_sheet --task flock --agents 4 --out DIR``.

Rows are drones; columns RGB, the depth code (alpha channel), metric depth on a log scale
(white = near) and the segmentation (drones coloured, landmarks orange), 4x nearest upscaling: the layout of the fixtures' ``png/*_sheet.png``, so ours and
the original's can be put side by side. ``--steps K`` renders after K random PID steps instead of
the reset scene. PNGs are written with the standard library (no imaging dependency).
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import zlib

import numpy as np


def write_png(path: str, rgb: np.ndarray) -> None:
    """Write uint8 [H, W, 3] as an 8-bit RGB PNG."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[r].tobytes() for r in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


PALETTE = np.array([[220, 20, 60], [40, 170, 60], [250, 220, 0], [0, 110, 200], [150, 60, 200],
                    [0, 200, 200], [240, 130, 200], [120, 80, 40]], np.uint8)


def seg_colours(seg: np.ndarray, num_drones: int) -> np.ndarray:
    """Segmentation ids -> colours: sky white, ground grey, drones a palette, landmarks orange."""
    out = np.full(seg.shape + (3,), 255, np.uint8)
    out[seg == 0] = 200
    for i in range(num_drones):
        out[seg == i + 1] = PALETTE[i % len(PALETTE)]
    out[seg > num_drones] = (240, 120, 40)
    return out


def sheet(rgba: np.ndarray, depth: np.ndarray, near: float, far: float, seg: np.ndarray | None = None,
          scale: int = 4) -> np.ndarray:
    """[A, H, W, 4] frames, metric depth [A, H, W] (inf = empty), optional ids -> uint8 sheet."""
    rows = []
    for i in range(rgba.shape[0]):
        code = np.repeat(rgba[i, ..., 3:4], 3, axis=-1)
        d = np.where(np.isfinite(depth[i]), depth[i], far)
        logd = (np.log(far) - np.log(np.clip(d, near, far))) / (np.log(far) - np.log(near))
        depth_img = np.repeat((255 * logd).astype(np.uint8)[..., None], 3, axis=-1)
        gap = np.full((rgba.shape[1], 2, 3), 128, np.uint8)
        cols = [rgba[i, ..., :3], gap, code, gap, depth_img]
        if seg is not None:
            cols += [gap, seg_colours(seg[i], rgba.shape[0])]
        rows.append(np.concatenate(cols, axis=1))
        rows.append(np.full((2, rows[-1].shape[1], 3), 128, np.uint8))
    img = np.concatenate(rows[:-1], axis=0)
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="flock", help="flock or leader_follower")
    ap.add_argument("--agents", type=int, default=4, help="number of drones (>= 1)")
    ap.add_argument("--steps", type=int, default=0, help="random PID steps before rendering (0 = reset scene)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="output directory")
    args = ap.parse_args(argv)
    if args.steps < 0:
        ap.error("--steps must be >= 0")

    import jax

    import envs
    from envs.maqc import camera

    try:
        env = envs.make(args.task, args.agents, "PID")
    except ValueError as e:
        ap.error(str(e))
    key = jax.random.PRNGKey(args.seed)
    s = jax.jit(env.reset)(key)
    step = jax.jit(env.step)
    for k in jax.random.split(key, args.steps):
        s = step(s, 0.5 * jax.random.uniform(k, (env.num_agents, 3), minval=-1.0, maxval=1.0))
    lm_pos, lm_quat = env.landmark_poses(s)
    frames = jax.jit(camera.render)(s.drones.pos, s.drones.quat, lm_pos, lm_quat)
    cfg = camera.CameraConfig()
    img = sheet(np.asarray(frames.rgba), np.asarray(frames.depth), cfg.near, cfg.far, np.asarray(frames.seg))
    os.makedirs(args.out, exist_ok=True)
    scene = "reset" if args.steps == 0 else f"after_{args.steps}_pid_steps"
    path = os.path.join(args.out, f"n{env.num_agents}_{args.task}_{scene}_sheet.png")
    write_png(path, img)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
