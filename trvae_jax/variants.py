"""The variant registry: which networks and which loss a ``--variant`` name trains.

A variant is one factory ``make(cfg, action_dim) -> Model`` registered under a name with the
observation it learns from. The trainer, the checkpoints, the policy export and the config
validation only ask the registry, never compare variant strings. The built-in variants
(``trvae``, ``vae``, ``ae``, ``pixels``, ``ma2cl``, ``mat``, ``truestate``) are registered by ``trvae_jax.model``;
a variant of your own plugs in the same way::

    from trvae_jax.model import Model
    from trvae_jax.variants import register

    @register("mine", observation="rgbd", doc="my representation")
    def make_mine(cfg, action_dim) -> Model: ...

and then trains with ``train.py --variant mine`` (import your module first, e.g. from a script
that calls ``trvae_jax.run.run``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

OBSERVATIONS = ("rgbd", "kin")


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    observation: str
    """'rgbd' (every drone's camera frame) or 'kin' (the KIN state vector)."""
    make: Callable
    """(cfg: TrainConfig, action_dim: int) -> Model."""
    doc: str = ""


_REGISTRY: dict[str, Variant] = {}
# Names the paper uses that are not built yet, with the reason shown to a user who asks for one.
PLANNED: dict[str, str] = {}


def register(name: str, *, observation: str, doc: str = "") -> Callable:
    """Decorator: register ``make(cfg, action_dim) -> Model`` as variant ``name``."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"variant {name!r}: observation must be one of {OBSERVATIONS}, got {observation!r}")

    def deco(make: Callable) -> Callable:
        if name in _REGISTRY and _REGISTRY[name].make is not make:
            raise ValueError(f"variant {name!r} is registered already (by {_REGISTRY[name].make.__module__})")
        _REGISTRY[name] = Variant(name, observation, make, doc)
        return make

    return deco


def _load_builtins() -> None:
    import trvae_jax.model  # noqa: F401  (imported for its registrations)


def names() -> tuple[str, ...]:
    _load_builtins()
    return tuple(_REGISTRY)


def get(name: str) -> Variant:
    """The registered variant ``name``; a ``KeyError`` naming the known ones otherwise."""
    _load_builtins()
    if name not in _REGISTRY:
        why = f"variant {name!r}: {PLANNED[name]}" if name in PLANNED else f"unknown variant {name!r}"
        raise KeyError(f"{why}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]
