"""What a trained policy does in flight, beside the constant actions of the same layer.

A return says how well a policy flies, not what it does. This plays each run's exported policy
for one deterministic episode (mean actions, from the deterministic reset, the run's own env
options) and reports, besides its team return, where its drones are: the share of drone-steps
near the ground (below ``--ground`` m: the drones start 0.1125 m up and rest at 0.0125 m), the
share upside down (|roll| or |pitch| above pi/2), the leader's mean height. Beside it, two
constant policies of the same task and layer: the zero action (on every layer a hover in place:
PID's waypoint is the drone's own position, DYN's thrust is the weight and its torques zero,
RPM's speeds are the hover RPM) and every component at the box's lower end, -1 (PID's waypoint
0.1 m down and to one side, DYN no thrust and torques at -5 % of their maximum, RPM 95 % of the
hover RPM), which puts the drones on the ground and leaves them there.

    python bench/policy_flight.py runs/ts-flock-DYN-s0 runs/ts-flock-RPM-s0
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from envs.maqc import tasks  # noqa: E402
from trvae_jax.evaluate import episode_returns  # noqa: E402


def flight_stats(pos: np.ndarray, rpy: np.ndarray, ground: float, target=None) -> dict:
    """From one episode's positions and Euler angles [T, A, 3]: the share of drone-steps below
    ``ground`` m, the share upside down (|roll| or |pitch| > pi/2), the leader's mean height and its
    position at the end; with the leader's ``target`` (x, y, z), the leader's term split into its
    (x, y) and height parts (-sum_t of the squared offsets: they add up to the leader's return)."""
    inverted = (np.abs(rpy[..., 0]) > np.pi / 2) | (np.abs(rpy[..., 1]) > np.pi / 2)
    out = {"low": float(np.mean(pos[..., 2] < ground)), "inverted": float(np.mean(inverted)),
           "leader_z": float(np.mean(pos[:, 0, 2])), "leader_end": tuple(float(x) for x in pos[-1, 0])}
    if target is not None:
        off = np.asarray(target, float) - pos[:, 0]
        out.update(leader_xy=-float(np.sum(off[:, :2] ** 2)), leader_height=-float(np.sum(off[:, 2] ** 2)))
    return out


def _episode(env, act):
    """One deterministic episode of ``act(obs) -> actions [E, A, k]`` (E = 1): team return, each
    agent's return [A], and the positions and Euler angles [T, A, 3]."""
    def record(s):
        return s.drones.pos[0], s.drones.rpy[0]

    run = lambda key: episode_returns(lambda obs, k: act(obs), env, key, 1, record=record)  # noqa: E731
    ret, agents, (pos, rpy) = jax.jit(run)(jax.random.PRNGKey(0))
    return float(np.asarray(ret)[0]), np.asarray(agents)[0], np.asarray(pos), np.asarray(rpy)


def constant_flight(env, value: float, ground: float = 0.05) -> dict:
    """The same env flown with every action component at ``value``."""
    a = jnp.full((1, env.num_agents, env.action_size), value, env.dtype)
    ret, agents, pos, rpy = _episode(env, lambda obs: jnp.broadcast_to(a, (obs.state.shape[0],) + a.shape[1:]))
    return {"return": ret, "agents": agents, **flight_stats(pos, rpy, ground, tasks.LEADER_TARGET[env.cfg.task])}


def policy_flight(run_dir: str, ground: float = 0.05) -> tuple[dict, object]:
    """The run's exported policy (its first seed), one deterministic episode, and its env."""
    from trvae_jax.checkpoint import load_policy
    from trvae_jax.trainer import make_env

    act_fn = load_policy(run_dir)
    env = make_env(act_fn.config, auto_reset=False)
    ret, agents, pos, rpy = _episode(env, act_fn)
    return {"return": ret, "agents": agents, **flight_stats(pos, rpy, ground, tasks.LEADER_TARGET[env.cfg.task])}, env


def _terms(r: dict) -> str:
    """The leader's return (its (x, y) and height parts) and the followers' sum, as two cells."""
    return f"{r['agents'][0]:.1f} ({r['leader_xy']:.1f} / {r['leader_height']:.1f}) | {r['agents'][1:].sum():.1f}"


def _xyz(p) -> str:
    return "(" + ", ".join(f"{x:.3f}" for x in p) + ")"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dirs", nargs="+", help="train.py run directories with a policy/ export")
    ap.add_argument("--ground", type=float, default=0.05, help="height (m) below which a drone counts as on the ground")
    args = ap.parse_args(argv)
    missing = [d for d in args.run_dirs if not os.path.isfile(os.path.join(d, "policy", "policy.json"))]
    if missing:
        ap.error(f"no policy/policy.json in {', '.join(missing)} (train.py exports it at the end of a run)")
    print("| run | team return | leader's term ((x, y) / height) | followers' terms | drone-steps below %g m | upside down | "
          "leader's mean height (m) | leader at the end (m) |" % args.ground)
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    baselines = {}
    for d in args.run_dirs:
        r, env = policy_flight(d, args.ground)
        cfg = env.cfg
        baselines.setdefault((cfg.task, cfg.action), env)
        print(f"| {d} | {r['return']:.1f} | {_terms(r)} | {100 * r['low']:.0f} % | {100 * r['inverted']:.0f} % | "
              f"{r['leader_z']:.3f} | {_xyz(r['leader_end'])} |", flush=True)
    for (task, layer), env in baselines.items():
        for value, name in ((0.0, "zero action (hover in place)"), (-1.0, "every component -1 (lands)")):
            r = constant_flight(env, value, args.ground)
            print(f"| {task} {layer}: {name} | {r['return']:.1f} | {_terms(r)} | {100 * r['low']:.0f} % | "
                  f"{100 * r['inverted']:.0f} % | {r['leader_z']:.3f} | {_xyz(r['leader_end'])} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
