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
"""

from __future__ import annotations

from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from trvae_jax.config import ConfigError, TrainConfig

MODES = ("data", "members")
AXIS = "devices"


def check(cfg: TrainConfig, available: int | None = None) -> None:
    """Raise ``ConfigError`` if ``cfg.devices`` / ``cfg.device_mode`` cannot be laid out."""
    n, mode = cfg.devices, cfg.device_mode
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"devices must be an integer >= 1, got {n!r}")
    if mode not in MODES:
        raise ConfigError(f"device_mode must be one of {', '.join(MODES)}, got {mode!r}")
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
    return Mesh(jax.local_devices()[: cfg.devices], (AXIS,))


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
    return jax.device_put(runner, shardings(runner, cfg))
