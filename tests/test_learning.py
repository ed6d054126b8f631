"""Learning happens: MAPPO on the KIN state, a short CPU config, against its own untrained policy.

100 iterations of 1000 env steps (10 envs x 100 steps, actor lr 1e-3, fresh PID controllers)
take the deterministic return from about -190 (the untrained policy hovers within about 10 of
where it starts) to about -95 on the 2-core CPU; the test asks for 50 better than the untrained
policy, which an update with a wrong sign, a dead gradient or a broken advantage cannot reach.
One seed's trajectory depends on the machine's float rounding: at actor lr 2e-3 the same test
ended at -105 on one CPU and at -160 on another (where 1e-3 reached -94 and 5e-3 -143), so the
test uses 1e-3.
"""

import jax
import numpy as np

from trvae_jax import config
from trvae_jax.trainer import make_train, seed_keys


def test_truestate_learns_on_a_short_cpu_config():
    cfg = config.make_config(
        "paper", variant="truestate", total_steps=100_000, env={"reset_controller": True},
        ppo={"num_envs": 10, "num_steps": 100, "actor_lr": 1e-3},
        log={"iters_per_chunk": 10, "eval_every": 0, "eval_episodes": 1},
    )
    tr = make_train(cfg)
    runner = tr.init_seeds(seed_keys(cfg))
    keys = jax.random.split(jax.random.PRNGKey(123), 1)
    before = float(np.asarray(tr.evaluate(runner.train.params, keys)[0]).mean())
    for _ in range(cfg.num_chunks):
        runner, _ = tr.chunk(runner)
    after = float(np.asarray(tr.evaluate(runner.train.params, keys)[0]).mean())
    assert before < -150 and after > before + 50, (before, after)
