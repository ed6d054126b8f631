"""Run by tests/test_parallel.py in a subprocess with 4 forced host devices (XLA_FLAGS must be set
before JAX starts, so this cannot run inside the test process). Prints one JSON object."""

import json
import os
import sys

os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"

import numpy as np  # noqa: E402

from trvae_jax import config, parallel  # noqa: E402
from trvae_jax.run import run  # noqa: E402
from trvae_jax.trainer import make_train, seed_keys  # noqa: E402


def cfg_of(devices, mode, **kw):
    over = dict(variant="truestate", agents=2, num_seeds=2, devices=devices, device_mode=mode, total_steps=96,
                ppo={"num_envs": 4, "num_steps": 8, "ppo_epoch": 2, "num_mini_batch": 2},
                log={"iters_per_chunk": 1, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1})
    over.update(kw)
    return config.make_config("cpu-smoke", **over)


def chunks(cfg, n=2):
    tr = make_train(cfg)
    r = parallel.place(tr.init_seeds(seed_keys(cfg)), cfg)
    out = []
    for _ in range(n):  # the second call must reuse the compiled chunk (chex counts traces)
        r, m = tr.chunk(r)
        out.append({k: np.asarray(v).tolist() for k, v in m.items()})
    spec = list(r.env.obs.state.sharding.spec) if cfg.devices > 1 else "single"
    return out, spec


def main(tmp):
    res = {"metrics": {}, "specs": {}}
    # (2 devices, data parallel, is the run below that stops and resumes on 4)
    for name, (n, mode) in {"1": (1, "data"), "data4": (4, "data"), "members2": (2, "members")}.items():
        res["metrics"][name], res["specs"][name] = chunks(cfg_of(n, mode))
    # a checkpoint written on 2 devices resumes on 4, and ends where the 1-device run ends
    whole, moved = os.path.join(tmp, "whole"), os.path.join(tmp, "moved")
    run(cfg_of(1, "data"), whole, quiet=True)
    cut = run(cfg_of(2, "data", log={"iters_per_chunk": 1, "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 1,
                               "time_limit_s": 1e-3}), moved, quiet=True)
    res["cut_at"] = cut["iterations"] if cut.get("stopped") else None
    run(cfg_of(4, "data"), moved, resume=True, quiet=True)
    rows = lambda d: [json.loads(x) for x in open(os.path.join(d, "metrics.jsonl"))]  # noqa: E731
    res["whole"] = [r["train/value_loss"] for r in rows(whole)]
    res["moved"] = [r["train/value_loss"] for r in rows(moved)]
    print(json.dumps(res))


if __name__ == "__main__":
    main(sys.argv[1])
