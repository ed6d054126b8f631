"""backend='jax_contacts' against backend='mjx' on the same scenes: how far the drones and the
landmarks end up apart after 0.25, 1 and 2 s (12, 48 and 96 env steps), and how often the two
flag a drone in contact on the same steps.

    python bench/contacts_vs_mjx.py                # float32, the env's 2 x 4 iterations
    python bench/contacts_vs_mjx.py --iterations 4 --ls-iterations 8
    python bench/contacts_vs_mjx.py --mjx-iterations 30 --mjx-ls-iterations 20   # against MJX converged

Scenes (4 drones; the landmarks only in ``push``):

* ``landing``: motors off from the reset; the drones fall 0.1 m, land and rest;
* ``bump``: drones 0 and 1 hover 0.15 m apart at 0.5 m and fly into each other (PID): they
  touch within a few steps and keep pressing against each other; the others hold their position;
* ``push``: the vision scene's physics; drone 0 starts 0.15 m from the sphere landmark, low,
  and flies through it (PID), pushing it along the ground; the other landmarks drop and rest;
* ``crash``: random RPM actions from the reset, landmarks on: the drones tumble into the ground
  (chaotic after the crash).

Both backends run MuJoCo's soft-contact model with the same constants; MJX solves the whole
Newton system with 2 iterations and 4 line-search steps, warm-started from the previous step's
accelerations, ``contacts.py`` takes body-block steps from the unconstrained accelerations
(docs/physics.md, "Contacts in closed form"). Differences are the two solvers' residuals, and
after a crash the chaos of the flight.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from envs.maqc import dynamics  # noqa: E402

CHECK = (12, 48, 96)  # env steps: 0.25, 1, 2 s


def _place(env, s, pos):
    """The reset state with the drones moved to ``pos`` [A, 3] (MJX's data mirrors them)."""
    drones = s.drones.replace(pos=jnp.asarray(pos, s.drones.pos.dtype))
    if env.cfg.backend == "mjx":
        qpos, qvel = dynamics.drones_to_qpos_qvel(drones, s.data.qpos, s.data.qvel)
        return s.replace(drones=drones, data=s.data.replace(qpos=qpos, qvel=qvel))
    return s.replace(drones=drones)


def scene(name: str, backend: str, opts: dict):
    """(env, initial state, actions [T, A, k]) of a scene."""
    a = 4
    if name == "landing":
        env = envs.make("flock", a, "RPM", obs="kin", backend=backend, **opts)
        return env, env.reset(jax.random.PRNGKey(0)), -jnp.ones((CHECK[-1], a, 4))
    if name == "bump":
        env = envs.make("flock", a, "PID", obs="kin", backend=backend, **opts)
        pos = np.array([[0.0, 0.0, 0.5], [0.15, 0.0, 0.5], [0.0, 1.0, 0.5], [0.5, 1.0, 0.5]])
        act = np.zeros((CHECK[-1], a, 3))
        act[:, 0, 0], act[:, 1, 0] = 1.0, -1.0
        return env, _place(env, env.reset(jax.random.PRNGKey(0)), pos), jnp.asarray(act)
    if name == "push":
        env = envs.make("flock", a, "PID", obs="kin", landmarks=True, backend=backend, **opts)
        pos = np.array([[0.85, 0.0, 0.04], [0.0, 0.5, 0.5], [0.5, 0.5, 0.5], [-0.5, 0.5, 0.5]])
        act = np.zeros((CHECK[-1], a, 3))
        act[:, 0, 0] = 1.0
        return env, _place(env, env.reset(jax.random.PRNGKey(0)), pos), jnp.asarray(act)
    if name == "crash":
        env = envs.make("flock", a, "RPM", obs="kin", landmarks=True, backend=backend, **opts)
        act = jax.random.uniform(jax.random.PRNGKey(3), (CHECK[-1], a, 4), minval=-1.0, maxval=1.0)
        return env, env.reset(jax.random.PRNGKey(0)), act
    raise ValueError(f"unknown scene {name!r}")


def rollout(env, s, actions):
    """Drone positions [T, A, 3], landmark positions [T, L, 3] and contact flags [T, A]."""
    def body(s, a):
        s = env.step(s, a)
        return s, (s.drones.pos, env.landmark_poses(s)[0], s.contact)

    return [np.asarray(x) for x in jax.jit(lambda s, a: jax.lax.scan(body, s, a)[1])(s, actions)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="landing,bump,push,crash")
    ap.add_argument("--iterations", type=int, default=None, help="jax_contacts' Newton iterations (env default)")
    ap.add_argument("--ls-iterations", type=int, default=None)
    ap.add_argument("--mjx-iterations", type=int, default=None,
                    help="MJX's Newton iterations (env default; e.g. 30, with --mjx-ls-iterations 20: converged)")
    ap.add_argument("--mjx-ls-iterations", type=int, default=None)
    args = ap.parse_args(argv)
    ref = {k: v for k, v in dict(solver_iterations=args.mjx_iterations,
                                 ls_iterations=args.mjx_ls_iterations).items() if v}
    mine = {k: v for k, v in dict(solver_iterations=args.iterations, ls_iterations=args.ls_iterations).items() if v}
    print(f"# {jax.devices()[0].platform}, float32; jax_contacts {mine or 'env defaults'}; mjx {ref or 'env defaults'}")
    print("| scene | drones apart, 0.25 / 1 / 2 s (m) | landmarks apart (m) | contact flags equal | drone moved (m) |")
    print("| --- | --- | --- | ---: | ---: |")
    for name in args.scenes.split(","):
        out = {}
        for backend, opts in (("mjx", ref), ("jax_contacts", mine)):
            env, s, act = scene(name, backend, opts)
            out[backend] = rollout(env, s, act)
        (p0, l0, f0), (p1, l1, f1) = out["mjx"], out["jax_contacts"]
        dp = " / ".join(f"{np.abs(p1[t - 1] - p0[t - 1]).max():.1e}" for t in CHECK)
        dl = " / ".join(f"{np.abs(l1[t - 1] - l0[t - 1]).max():.1e}" for t in CHECK) if l0.size else "-"
        moved = np.abs(p0[-1] - p0[0]).max()
        print(f"| {name} | {dp} | {dl} | {(f0 == f1).mean():.1%} | {moved:.2f} |", flush=True)


if __name__ == "__main__":
    main()
