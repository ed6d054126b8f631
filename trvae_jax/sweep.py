"""Sweeps in one program: seeds x a grid of hyperparameter values, trained as one vmapped chunk.

``train.py --variant trvae --num-seeds 5 --grid repr.beta2=0,1e-6,1e-4`` trains 3 x 5 = 15
members in one compiled program: the seed axis of ``--num-seeds`` becomes a member axis of
``points x seeds`` (point-major; every point uses the same seeds ``seed .. seed + K - 1``), and
each member carries its values in ``RunnerState.hyper``, which the chunk puts into the config at
trace time (``config.with_values``). So only numbers that never change a shape or the program can
vary: ``SWEEPABLE``. Repeated ``--grid`` flags give their cartesian product.

Layout under ``--run-dir``::

    sweep.json                 the grid, its points and their directories, the base config
    checkpoints/               resume checkpoints of the whole program (all members)
    <point>/                   one run directory per grid point, e.g. ``repr.beta2=1e-06``:
        config.json            that point's config (num_seeds = K)
        metrics.jsonl          its rows (means over its K seeds, per-seed returns)
        policy/                its K seeds' policy export

A point directory reads like any run's: ``trvae_jax.plot``, ``trvae_jax.evaluate`` and
``trvae_jax.report`` take it unchanged (the report names the method by its differing field,
``trvae[repr.beta2=1e-06]``). ``--resume`` continues the whole sweep from its root.
"""

from __future__ import annotations

import collections
import dataclasses
import difflib
import itertools
from typing import Any

import numpy as np

from trvae_jax import config as config_lib
from trvae_jax.config import ConfigError, TrainConfig

# Config fields a sweep may vary inside one program: the code uses them only in arithmetic (losses,
# GAE, optimiser steps), never for a shape or a Python branch.
SWEEPABLE = (
    "ppo.actor_lr", "ppo.critic_lr", "ppo.clip_eps", "ppo.ent_coef", "ppo.value_coef", "ppo.gamma",
    "ppo.gae_lambda", "ppo.huber_delta", "ppo.max_grad_norm",
    "repr.beta1", "repr.beta2", "repr.ae_lambda", "repr.encoder_lr", "repr.decoder_lr",
)


@dataclasses.dataclass(frozen=True)
class Sweep:
    grid: dict[str, tuple[float, ...]]
    """Field -> its values, in the order given."""

    @property
    def points(self) -> tuple[dict[str, float], ...]:
        """The grid's cartesian product, the first field slowest."""
        names = list(self.grid)
        return tuple(dict(zip(names, vals)) for vals in itertools.product(*(self.grid[n] for n in names)))

    def point_name(self, point: dict[str, float]) -> str:
        """The point's directory name: ``repr.beta2=1e-06`` (fields joined by ``+``)."""
        return "+".join(f"{k}={v!r}" for k, v in point.items())

    def members(self, num_seeds: int) -> int:
        return len(self.points) * num_seeds

    def to_dict(self) -> dict:
        return {"grid": {k: list(v) for k, v in self.grid.items()},
                "points": [{"name": self.point_name(p), "values": p} for p in self.points]}


def parse_grid(items: list[str]) -> Sweep:
    """``["repr.beta2=0,1e-6", "ppo.actor_lr=5e-4,1e-3"]`` -> a ``Sweep``; a ``ConfigError`` names
    the bad item (unknown or unsweepable field, a repeated field, no values, a non-number, a
    repeated value)."""
    fields = config_lib.field_names()
    grid: dict[str, tuple[float, ...]] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name or not text.strip():
            raise ConfigError(f"--grid takes NAME=V1,V2,..., got {item!r}")
        if name not in fields:
            close = difflib.get_close_matches(name, list(fields), n=4, cutoff=0.6)
            raise ConfigError(f"--grid {name}: no such config field" + (f"; did you mean {', '.join(close)}?" if close else ""))
        if name not in SWEEPABLE:
            raise ConfigError(f"--grid {name}: cannot vary inside one program (it sets a shape, a mode or the program "
                              f"itself; run it as separate runs); sweepable: {', '.join(SWEEPABLE)}")
        if name in grid:
            raise ConfigError(f"--grid {name} is given twice: put all its values in one flag")
        try:
            values = tuple(float(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise ConfigError(f"--grid {item}: the values must be comma-separated numbers") from None
        repeated = [v for v, c in collections.Counter(values).items() if c > 1]
        if repeated:
            raise ConfigError(f"--grid {name}: value {repeated[0]!r} is given twice")
        grid[name] = values
    if not grid:
        raise ConfigError("a sweep needs at least one --grid NAME=V1,V2,...")
    return Sweep(grid)


def _used(cfg: TrainConfig, name: str) -> bool:
    """Does ``cfg.variant`` read field ``name``? (Its parameter groups and loss terms say.)"""
    from envs.maqc.control import ACTION_SIZE
    from trvae_jax.model import make_model

    model = make_model(cfg, ACTION_SIZE[cfg.action.upper()])
    group = {"ppo.actor_lr": "actor", "ppo.critic_lr": "critic", "repr.encoder_lr": "encoder",
             "repr.decoder_lr": "decoder"}.get(name)
    if group is not None:
        return group in model.groups or (group == "actor" and "transformer" in model.groups)
    term = {"repr.beta1": "kl_prior", "repr.beta2": "kl_old", "repr.ae_lambda": "latent_l2"}.get(name)
    if term is not None:
        return model.encoder_terms is not None and term in model.encoder_terms(collections.defaultdict(float))
    return True  # the PPO fields: every variant's loss or GAE reads them


def point_configs(cfg: TrainConfig, sweep: Sweep) -> list[TrainConfig]:
    """Each point's config (``cfg`` with its values), validated; a ``ConfigError`` names the point."""
    for name in sweep.grid:
        if not _used(cfg, name):
            raise ConfigError(f"--grid {name}: variant {cfg.variant!r} does not use it, so every point would train the "
                              "same thing")
    out = []
    for point in sweep.points:
        c = config_lib.with_values(cfg, point)
        try:
            config_lib.validate(c)
        except ConfigError as e:
            raise ConfigError(f"--grid point {sweep.point_name(point)}: {e}") from None
        out.append(c)
    return out


def program_config(cfg: TrainConfig, sweep: Sweep) -> TrainConfig:
    """The config the one program is built from: ``cfg`` with one member per (point, seed)."""
    return dataclasses.replace(cfg, num_seeds=sweep.members(cfg.num_seeds))


def member_values(sweep: Sweep, num_seeds: int) -> dict[str, Any]:
    """``RunnerState.hyper`` of all members: {field: f32[points * seeds]}, point-major."""
    return {name: np.repeat(np.asarray([p[name] for p in sweep.points], np.float32), num_seeds)
            for name in sweep.grid}
