"""How many Newton iterations a hard landing needs: motors off from the reset, 4 drones fall 0.1 m.

The scene of ``tests/test_contacts.py::test_landing_and_resting_landmarks_agree_with_mjx`` (Flock,
4 drones, 4 landmarks, RPM actions of -1, 48 control steps = 1 s). A converged contact solve
lands the drones and they rest upright at half their collision height; an unconverged one can
bounce them and tip them over. For each (backend, solver iterations) the rows give the highest
drone after the first touchdown, the final heights' spread from the resting height and the
largest final roll/pitch. The answer depends on the float rounding of the machine (on one CPU,
XLA's AVX-512 code and its AVX2 code gave different landings with 2 iterations), so run it where
the training runs: ``XLA_FLAGS=--xla_cpu_max_isa=AVX2`` picks the CPU's instruction set.

    python bench/landing_iterations.py --iterations 2,3,4,8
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
from envs.maqc.constants import DRONE  # noqa: E402


def landing(backend: str, iterations: int, agents: int = 4, steps: int = 48) -> dict:
    env = envs.make("flock", agents, "RPM", obs="kin", landmarks=True, backend=backend,
                    solver_iterations=iterations)
    s = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    touched, highest = False, 0.0
    for _ in range(steps):
        s = step(s, -jnp.ones((agents, 4)))
        z = np.asarray(s.drones.pos)[:, 2]
        touched |= bool(np.asarray(s.contact).any())
        if touched:
            highest = max(highest, float(z.max()))
    rpy = np.asarray(s.drones.rpy)
    return dict(highest=highest, rest_err=float(np.abs(z - DRONE.collision_h / 2).max()),
                tilt=float(np.abs(rpy[:, :2]).max()))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--iterations", default="2,3,4,8", help="comma-separated Newton iteration counts")
    p.add_argument("--backends", default="mjx,jax_contacts")
    a = p.parse_args()
    print(f"{jax.devices()[0].device_kind}; resting height {DRONE.collision_h / 2:.4f} m")
    print("backend        iters  highest after touchdown (m)  max |z - rest| at 1 s (m)  max |roll|,|pitch| (rad)")
    for b in a.backends.split(","):
        for it in (int(i) for i in a.iterations.split(",")):
            r = landing(b, it)
            print(f"{b:<14} {it:>5}  {r['highest']:>27.4f}  {r['rest_err']:>25.4f}  {r['tilt']:>24.4f}", flush=True)


if __name__ == "__main__":
    main()
