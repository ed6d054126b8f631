"""What return each formation gives on Flock-PID or Leader-PID: a map for reading a team return.

The reward (spec maqc.md section 8) is the leader's -|t - p_0|^2 (t = (0, 0, 1) for flock,
(0, 0, 0.5) for leader-follower) plus each follower's height term: -(z_{i-1} - z_i)^2 in flock,
-(1/N) (z_0 - z_i)^2 in leader-follower. The drones start on a diagonal at 0.1125 m, the
leader already above the target's (x, y), so a return says how high the drones fly and how far
each is from the height it is compared with. This flies scripted formations through the PID
layer (each drone's waypoint its start (x, y) and a height of the formation's: the env does not
clip actions, as the original does not, so the waypoint is the target itself unless
``--max-action`` bounds it) for one episode and prints the team return with the leader's term and the
followers' sum, so that a policy's per-agent evaluation (``eval/agent_return_seeds``) can be
placed among them.

    python bench/formations.py --agents 4
    python bench/formations.py --task leader-follower --agents 4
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
from envs.maqc.tasks import LEADER_TARGET  # noqa: E402
from trvae_jax.evaluate import episode_returns  # noqa: E402

PID_STEP = 0.1  # the PID layer's waypoint is p + 0.1 a (spec maqc.md section 6.3)


def formations(z0: np.ndarray, goal_z: float = 1.0) -> dict[str, np.ndarray]:
    """Target heights [N] per formation, by name, from the drones' start heights ``z0`` [N] and the
    leader's target height ``goal_z``."""
    out = {"hover in place": z0}
    for h in (0.25, 0.3, 0.35, 0.5, 0.75, 1.0):
        out[f"all at {h:g} m"] = np.full_like(z0, h)
    out[f"leader at {goal_z:g} m, followers in place"] = np.concatenate([[goal_z], z0[1:]])
    out[f"leader and follower 1 at {goal_z:g} m, the rest in place"] = np.concatenate([[goal_z, goal_z], z0[2:]])
    return out


def make_fly(env, max_action: float | None = None):
    """``fly(targets [N, 3]) -> (team return, per-agent returns [N], positions [T, N, 3])``: one
    episode with each drone's waypoint at its target (the action bounded by ``max_action``, if
    given); one compiled program for every formation."""
    def act_to(target):
        def act(obs, k):
            del k
            pos = obs.state[..., :3] * jnp.asarray([15.0, 15.0, 5.0], env.dtype)  # KIN: position / (15, 15, 5)
            a = (target - pos) / PID_STEP
            return a if max_action is None else jnp.clip(a, -max_action, max_action)
        return act

    run = jax.jit(lambda target: episode_returns(act_to(target), env, jax.random.PRNGKey(0), 1,
                                                 record=lambda s: s.drones.pos[0]))

    def fly(target):
        ep = run(jnp.asarray(target, env.dtype))
        return float(ep.returns[0]), np.asarray(ep.agent_returns[0]), np.asarray(ep.records)

    return fly


def start_positions(env) -> np.ndarray:
    """The drones' positions at the (deterministic) reset [N, 3]."""
    return np.asarray(env.reset(jax.random.PRNGKey(0)).drones.pos)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=("flock", "leader-follower"), default="flock")
    ap.add_argument("--agents", type=int, default=4)
    ap.add_argument("--max-action", type=float, default=None, help="bound |a| per component (1: the action box)")
    args = ap.parse_args(argv)
    if args.agents < 2:
        ap.error("--agents must be >= 2 (a formation needs followers)")
    task = args.task.replace("-", "_")
    env = envs.make(task, args.agents, "PID", obs="kin", reset_controller=True)
    n = args.agents
    start = start_positions(env)
    fly = make_fly(env, args.max_action)
    bound = "unbounded" if args.max_action is None else f"|a| <= {args.max_action:g}"
    print(f"{args.task}, PID, N = {n}, one episode of {env.episode_steps} steps, fresh controllers, actions {bound}")
    print("| formation | team return | leader's term | followers' terms | leader's final height (m) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, heights in formations(start[:, 2], LEADER_TARGET[task][2]).items():
        ret, agents, pos = fly(np.concatenate([start[:, :2], heights[:, None]], axis=1))
        print(f"| {name} | {ret:.1f} | {agents[0]:.1f} | {agents[1:].sum():.1f} | {pos[-1, 0, 2]:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
