"""One training program over several devices of a host, by ``jax.sharding`` (``--devices N``).

The compiled chunk stays the single-device program; only where its inputs live changes. The
runner state is placed on a 1-D mesh of N local devices and XLA's sharding propagation (GSPMD)
partitions the whole chunk, inserting the collectives itself:

* ``"data"`` (default): the env batch E of every seed is split over the devices (axis 1 of the
  env state); parameters, optimiser state and keys are replicated. Rollouts run on each device's
  shard; GAE, advantage normalisation, ValueNorm, the minibatch permutation and the gradient
  means are whole-batch operations of the same program, so XLA reduces them across devices:
  every device holds the same parameters, and the metrics equal the one-device run up to float
  reassociation. The render-hold decision (a reduction over the batch) is taken over all envs.
* ``"members"``: the seeds (``--num-seeds``) are split over the devices; they never talk, so
  there is no cross-device traffic beyond the render decision over seeds.

Checkpoints hold host arrays (``checkpoint.save`` gathers them), so a run written on N devices
resumes on M: ``place`` puts the restored state on the new mesh.

**Several hosts** (``train.py --coordinator HOST:PORT --num-processes P --process-id I``, one
process per host, all with the same arguments): ``initialize`` calls ``jax.distributed.initialize``
before anything touches a device, the mesh then spans every device of every process
(``jax.devices()``) and ``--devices`` counts them all. Each process builds the same initial state
from the same seeds and contributes its own devices' part of it (``place``); the compiled chunk is
the same SPMD program on every process. Host reads (``to_host``) gather across processes, so every
process sees the same metrics and takes the same decisions (``agree`` broadcasts process 0's
time-limit decision, the one decision taken from a clock); only process 0 (``is_main``) writes
the run directory, which must be one directory all processes can read (a shared file system)
because a resume reads the checkpoint on every process. On CPUs the collectives go through
Gloo; on GPUs through NCCL.
"""

from __future__ import annotations

import re
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from trvae_jax.config import ConfigError, TrainConfig

MODES = ("data", "members")
AXIS = "devices"


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a multi-process run (call before any JAX computation); ``ConfigError`` on bad input."""
    if not isinstance(coordinator, str) or not re.fullmatch(r"[^\s:]+:\d+", coordinator):
        raise ConfigError(f"--coordinator must be HOST:PORT (process 0's address), got {coordinator!r}")
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise ConfigError(f"--num-processes must be an integer >= 1, got {num_processes!r}")
    if isinstance(process_id, bool) or not isinstance(process_id, int) or not 0 <= process_id < num_processes:
        raise ConfigError(f"--process-id must be in 0..{num_processes - 1}, got {process_id!r}")
    # CPU processes exchange through Gloo (XLA's CPU client has no collectives of its own); GPU
    # backends ignore this option and use NCCL.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)


def multi_process() -> bool:
    return jax.process_count() > 1


def is_main() -> bool:
    """Whether this process writes the run directory and prints (process 0)."""
    return jax.process_index() == 0


def check(cfg: TrainConfig, available: int | None = None) -> None:
    """Raise ``ConfigError`` if ``cfg.devices`` / ``cfg.device_mode`` cannot be laid out."""
    n, mode = cfg.devices, cfg.device_mode
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"devices must be an integer >= 1, got {n!r}")
    if mode not in MODES:
        raise ConfigError(f"device_mode must be one of {', '.join(MODES)}, got {mode!r}")
    if available is None and multi_process():
        if n != jax.device_count():
            raise ConfigError(f"--devices {n}: with {jax.process_count()} processes the program spans all their "
                              f"devices: pass --devices all (or {jax.device_count()})")
        available = jax.device_count()
    available = len(jax.local_devices()) if available is None else available
    if n > available:
        raise ConfigError(f"--devices {n}: this host has {available} {jax.default_backend()} device(s)")
    if mode == "data" and cfg.ppo.num_envs % n:
        raise ConfigError(f"--devices {n} (data parallel) splits the {cfg.ppo.num_envs} envs of a seed over the "
                          f"devices: ppo.num_envs must be a multiple of {n}")
    if mode == "members" and cfg.num_seeds % n:
        raise ConfigError(f"--devices {n} (member parallel) splits the {cfg.num_seeds} seeds over the devices: "
                          f"--num-seeds must be a multiple of {n}")


def mesh(cfg: TrainConfig) -> Mesh:
    return Mesh((jax.devices() if multi_process() else jax.local_devices())[: cfg.devices], (AXIS,))


def shardings(runner: Any, cfg: TrainConfig) -> Any:
    """The ``NamedSharding`` of every leaf of a RunnerState (leading seed axis) under ``cfg``."""
    m = mesh(cfg)
    replicated = NamedSharding(m, PartitionSpec())
    if cfg.devices == 1:
        return jax.tree.map(lambda _: replicated, runner)
    if cfg.device_mode == "members":
        return jax.tree.map(lambda x: NamedSharding(m, PartitionSpec(AXIS)) if x.ndim and x.size else replicated, runner)
    env_split = NamedSharding(m, PartitionSpec(None, AXIS))  # [K, E, ...]: E over the devices
    out = jax.tree.map(lambda _: replicated, runner)
    # zero-size leaves (MJX's empty fields) stay replicated: XLA returns them so
    return out.replace(env=jax.tree.map(lambda x: env_split if x.ndim >= 2 and x.size else replicated, runner.env))


def place(runner: Any, cfg: TrainConfig) -> Any:
    """``runner`` on the devices of ``cfg`` (a no-op layout for one device). Leaves already laid
    out so are not copied, so the run loop calls it after every chunk: the compiled chunk takes
    exactly the layout it was compiled for, whatever layout XLA gave its outputs."""
    if cfg.devices == 1:
        return runner
    if not multi_process():
        return jax.device_put(runner, shardings(runner, cfg))
    return jax.tree.map(_global, runner, shardings(runner, cfg))


def _global(x: Any, sharding: NamedSharding) -> jax.Array:
    """``x`` as one array over the devices of every process. Arrays already global are resharded
    (or kept); process-local values, the same on every process, give each device its slice."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return x if x.sharding == sharding else jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def replicate(tree: Any, cfg: TrainConfig) -> Any:
    """``tree`` (process-local values, the same on every process) replicated over the run's devices:
    what a jitted call taking global arrays needs of its other inputs when several processes run."""
    if not multi_process():
        return tree
    full = NamedSharding(mesh(cfg), PartitionSpec())
    return jax.tree.map(lambda x: _global(x, full), tree)


def to_host(tree: Any) -> Any:
    """``tree`` as NumPy arrays, gathered from every process (``jax.device_get`` in one process).
    Several processes: a collective, so every process must call it at the same point."""
    if not multi_process():
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process (the processes' clocks differ; their decisions must not)."""
    if not multi_process():
        return flag
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))


def barrier(name: str) -> None:
    """Wait until every process reaches ``name`` (a no-op in one process)."""
    if multi_process():
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
