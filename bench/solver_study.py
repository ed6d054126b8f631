"""How many MJX solver iterations the contacts need: trajectories against a converged solve.

E envs of the vision scene (4 drones + 4 landmarks, so landmarks rest on the ground throughout)
run T control steps of the same random PID actions with several (solver, line-search)
iteration counts; each is compared with the (8, 16) solve: the largest drone and landmark
position differences, and the lowest drone height (ground penetration).

    python bench/solver_study.py --envs 16 --steps 240
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from bench.env_throughput import set_solver  # noqa: E402


def trajectories(n, e, t, it, ls, key, solver="newton", jacobian="auto"):
    env = envs.make("flock", n, "PID", obs="kin", landmarks=True, solver_iterations=it, ls_iterations=ls,
                    jacobian=jacobian)
    if solver != "newton":
        set_solver(env, solver)
    acts = jax.random.uniform(key, (t, e, n, 3), minval=-1.0, maxval=1.0)

    def run(s):
        def body(s, a):
            s = env.step_batch(s, a)
            return s, (s.drones.pos, s.data.qpos[:, 7 * n:])

        return jax.lax.scan(body, s, acts)[1]

    s0 = jax.vmap(env.reset)(jax.random.split(key, e))
    pos, lm = jax.jit(run)(s0)
    return np.asarray(pos), np.asarray(lm)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=240)
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--settings", default="1x4,2x4,4x8",
                    help="solver x line-search iterations to compare; 'cg:8x4' for the CG solver, "
                         "'...:sparse' / '...:dense' for the jacobian")
    args = ap.parse_args(argv)
    key = jax.random.PRNGKey(0)
    ref_pos, ref_lm = trajectories(args.agents, args.envs, args.steps, 8, 16, key)
    print(f"# {jax.devices()[0].device_kind}: N={args.agents}, E={args.envs}, T={args.steps}, against (8, 16)")
    print("| solver x line search | drone position, max diff (m) | envs with any diff | landmark position, max diff (m) | lowest drone z (m) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for item in args.settings.split(","):
        parts = item.split(":")
        solver = parts.pop(0) if parts[0] in ("cg", "newton") else "newton"
        jac = parts.pop() if parts[-1] in ("sparse", "dense") else "auto"
        it, ls = (int(x) for x in parts[0].split("x"))
        pos, lm = trajectories(args.agents, args.envs, args.steps, it, ls, key, solver, jac)
        d = np.abs(pos - ref_pos).max(-1)  # [T, E, A]
        moved = int(np.sum(d.max(axis=(0, 2)) > 1e-6))
        print(f"| {item.replace(':', ' ').replace('x', ' x ')} | {d.max():.2e} | {moved} of {args.envs} | {np.abs(lm - ref_lm).max():.2e} | "
              f"{pos[..., 2].min():.4f} |", flush=True)
    print(f"| 8 x 16 (reference) | 0 | 0 | 0 | {ref_pos[..., 2].min():.4f} |")


if __name__ == "__main__":
    main()
