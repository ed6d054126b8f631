"""Compile time of the training chunk and the evaluation, one after the other or side by side.

``run.run`` compiles the evaluation in a second thread beside the chunk (since 6eaa1c3); this
times both ways on the cpu-smoke preset:

    JAX_PLATFORMS=cpu JAX_COMPILATION_CACHE_DIR=$(mktemp -d) python bench/compile_overlap.py seq pixels
    JAX_PLATFORMS=cpu JAX_COMPILATION_CACHE_DIR=$(mktemp -d) python bench/compile_overlap.py par pixels
"""

import sys
import threading
import time

import jax

from trvae_jax import config as config_lib
from trvae_jax.trainer import make_train, seed_keys


def main() -> None:
    mode = sys.argv[1]
    cfg = config_lib.make_config(preset="cpu-smoke", variant=sys.argv[2] if len(sys.argv) > 2 else "pixels")
    trainer = make_train(cfg)
    runner = trainer.init_seeds(seed_keys(cfg))
    keys = jax.random.split(jax.random.PRNGKey(1), cfg.num_seeds)
    t0 = time.perf_counter()
    if mode == "seq":
        trainer.chunk.lower(runner).compile()
        t1 = time.perf_counter()
        trainer.evaluate.lower(runner.train.params, keys).compile()
    else:
        th = threading.Thread(target=lambda: trainer.evaluate.lower(runner.train.params, keys).compile())
        th.start()
        trainer.chunk.lower(runner).compile()
        t1 = time.perf_counter()
        th.join()
    print(f"{mode}: chunk {t1 - t0:.1f} s, both {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
