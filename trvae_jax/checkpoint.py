"""Resume checkpoints (orbax) and the small policy export with ``load_policy``.

Layout under a run directory::

    checkpoints/<iteration>/        orbax checkpoint of the whole RunnerState (all seeds)
    checkpoints/<iteration>.json    its metadata: resolved config, counters, versions
    policy/params.msgpack           encoder + actor parameters of every seed
    policy/policy.json              config and the observation / action contract

A missing, unreadable or mismatched checkpoint raises ``CheckpointError`` naming the path and
the problem; nothing is overwritten on failure.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from trvae_jax import config as config_lib

# Fields that may differ between a checkpoint and the run that resumes it (how the same training
# is laid out or logged, not what it computes).
RESUMABLE_DIFFERENCES = ("total_steps", "log", "memory_budget_gb", "devices", "device_mode", "seeds_learner")


class CheckpointError(RuntimeError):
    """A checkpoint cannot be used; the message names the path and why."""


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def _checkpointer():
    """Orbax's checkpointer for this process alone. The trees written are host arrays already
    gathered from every device (and process), so one process writes them and each process reads
    them on its own; orbax's default would make every process of a multi-process run take part
    in every save (trvae_jax/parallel.py)."""
    ocp = _ocp()
    me = jax.process_index()
    return ocp.StandardCheckpointer(
        multiprocessing_options=ocp.options.MultiprocessingOptions(primary_host=me, active_processes={me}))


def latest(run_dir: str) -> str | None:
    """Path of the newest complete checkpoint in ``run_dir/checkpoints`` (or None)."""
    root = os.path.join(run_dir, "checkpoints")
    if not os.path.isdir(root):
        return None
    its = _complete(root)
    return os.path.join(root, str(its[-1])) if its else None


def save(run_dir: str, runner, cfg: config_lib.TrainConfig, extra: dict | None = None, keep: int = 0) -> str:
    """Write the RunnerState (leading seed axis) as checkpoints/<iteration>; returns the path.

    ``keep > 0`` then deletes all but the newest ``keep`` complete checkpoints (the new one is
    complete, metadata included, before anything older goes)."""
    it = int(np.asarray(runner.iteration).reshape(-1)[0])
    root = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    os.makedirs(root, exist_ok=True)
    path = os.path.join(root, str(it))
    tmp = path + ".partial"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    ckptr = _checkpointer()
    ckptr.save(tmp, _to_flat(jax.device_get(runner)))
    ckptr.wait_until_finished()
    if os.path.exists(path):
        shutil.rmtree(path)
    os.replace(tmp, path)  # only complete checkpoints carry the final name
    meta = {"iteration": it, "env_steps": int(np.asarray(runner.env_steps).reshape(-1)[0]),
            "num_leaves": len(jax.tree.leaves(runner)), "config": config_lib.to_dict(cfg), **(extra or {})}
    with open(path + ".json", "w") as f:
        json.dump(meta, f, indent=1)
    if keep > 0:
        _prune(root, keep)
    return path


def _complete(root: str) -> list[int]:
    """Iterations of the complete checkpoints under ``root`` (directory and metadata), oldest first."""
    return sorted(int(m.group(1)) for f in os.listdir(root) if (m := re.fullmatch(r"(\d+)\.json", f))
                  and os.path.isdir(os.path.join(root, m.group(1))))


def _prune(root: str, keep: int) -> None:
    for it in _complete(root)[:-keep]:
        os.remove(os.path.join(root, f"{it}.json"))  # metadata first: a half-deleted one is never "latest"
        shutil.rmtree(os.path.join(root, str(it)))


def _to_flat(tree) -> dict:
    """Leaves keyed by their index (orbax cannot store zero-size arrays: they are rebuilt)."""
    return {f"{i:05d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(tree)) if np.size(x) > 0}


def _flat_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if k in RESUMABLE_DIFFERENCES and not prefix:
            continue
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _flat_diff(va, vb, f"{prefix}{k}.")
        elif (list(va) if isinstance(va, (list, tuple)) else va) != (list(vb) if isinstance(vb, (list, tuple)) else vb):
            out.append(f"{prefix}{k}: {va!r} in the checkpoint, {vb!r} now")
    return out


def restore(path: str, template, cfg: config_lib.TrainConfig):
    """Load the checkpoint at ``path`` into the structure of ``template`` (a RunnerState)."""
    meta_path = path.rstrip("/") + ".json"
    if not os.path.isdir(path) or not os.path.isfile(meta_path):
        raise CheckpointError(f"no checkpoint at {path} (expected the folder and {os.path.basename(meta_path)})")
    try:
        with open(meta_path) as f:
            meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint metadata {meta_path} is unreadable: {e}") from None
    written = meta.get("config", {})
    try:  # fields added since the checkpoint was written read as their defaults
        written = config_lib.to_dict(config_lib.from_dict(written))
    except (TypeError, ValueError):  # a field this code does not know: the diff names it
        pass
    diff = _flat_diff(written, config_lib.to_dict(cfg))
    if diff:
        raise CheckpointError(f"checkpoint {path} was written by a different config:\n  " + "\n  ".join(diff)
                              + "\n(resume with the checkpoint's values, e.g. --set NAME=VALUE; its config.json has them all)")
    leaves, treedef = jax.tree.flatten(template)
    if meta.get("num_leaves") != len(leaves):
        raise CheckpointError(f"checkpoint {path} holds {meta.get('num_leaves')} arrays; this code's training state has "
                              f"{len(leaves)}: it was written by a different version of the trainer")
    abstract = {f"{i:05d}": jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype)
                for i, x in enumerate(leaves) if np.size(x) > 0}
    try:
        restored = _checkpointer().restore(os.path.abspath(path), abstract)
    except Exception as e:  # orbax raises many types for truncated / corrupt files
        raise CheckpointError(f"checkpoint {path} is corrupt or incomplete: {type(e).__name__}: {str(e)[:300]}") from None
    out = []
    for i, x in enumerate(leaves):
        if np.size(x) == 0:
            out.append(jnp.zeros(np.shape(x), np.asarray(x).dtype))
            continue
        got = restored.get(f"{i:05d}")
        if got is None or tuple(np.shape(got)) != tuple(np.shape(x)) or np.asarray(got).dtype != np.asarray(x).dtype:
            raise CheckpointError(f"checkpoint {path}: array {i} is missing or has shape/dtype "
                                  f"{None if got is None else (np.shape(got), np.asarray(got).dtype)}, expected "
                                  f"{(np.shape(x), np.asarray(x).dtype)}")
        out.append(jnp.asarray(got))
    return jax.tree.unflatten(treedef, out), meta


# -- policy export ---------------------------------------------------------------------------------
def export_policy(run_dir: str, params, cfg: config_lib.TrainConfig, action_dim: int) -> str:
    """Write policy/params.msgpack (encoder + actor of every seed) and policy/policy.json."""
    from envs.maqc.camera import IMAGE_SHAPE
    from envs.maqc.tasks import state_dim
    from trvae_jax.model import export_params, make_model

    out = os.path.join(run_dir, "policy")
    os.makedirs(out, exist_ok=True)
    keep = export_params(jax.device_get(params), make_model(cfg, action_dim))
    dim = state_dim(cfg.env.state_obs)
    with open(os.path.join(out, "params.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(keep))
    contract = {
        "variant": cfg.variant, "task": cfg.task_name, "agents": cfg.agents, "action": cfg.action.upper(),
        "num_seeds": cfg.num_seeds, "action_dim": action_dim,
        "observation": ({"pixels": {"shape": [cfg.agents, *IMAGE_SHAPE], "dtype": "uint8"}} if cfg.pixels
                        else {"state": {"shape": [cfg.agents, dim], "dtype": "float32"},
                              "global_state": {"shape": [cfg.agents, dim * cfg.agents], "dtype": "float32"}}),
        "action_space": {"shape": [cfg.agents, action_dim], "low": -1.0, "high": 1.0, "clipped": False},
        "config": config_lib.to_dict(cfg),
    }
    with open(os.path.join(out, "policy.json"), "w") as f:
        json.dump(contract, f, indent=1)
    return out


def read_policy(path: str) -> tuple[dict, dict, str]:
    """(the exported params with a leading seed axis, as NumPy; the contract of policy.json; the
    export's folder) of a policy export or of the run directory holding one."""
    from trvae_jax.model import export_params, make_model

    if os.path.isdir(os.path.join(path, "policy")):
        path = os.path.join(path, "policy")
    try:
        with open(os.path.join(path, "policy.json")) as f:
            contract = json.load(f)
        cfg = config_lib.from_dict(contract["config"])
        model = make_model(cfg, contract["action_dim"])
        template = jax.eval_shape(lambda k: model.init(k, cfg.agents), jax.random.PRNGKey(0))
        template = jax.tree.map(lambda s: np.zeros((cfg.num_seeds,) + s.shape, s.dtype), export_params(template, model))
        with open(os.path.join(path, "params.msgpack"), "rb") as f:
            params = serialization.from_bytes(template, f.read())
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"policy export {path} is missing or corrupt: {type(e).__name__}: {e}") from None
    return params, contract, path


def policy_starts(cfg: config_lib.TrainConfig, members: int) -> dict:
    """``cfg.init_policy``'s exported groups for each of ``members`` program members (member ``i``
    trains seed ``cfg.seed + i % cfg.num_seeds``; a sweep repeats the seeds per point), stacked
    [members, ...]: an export of one seed starts them all, one of several seeds starts each seed
    from the export's same seed. Refused, naming the difference, where the export's variant,
    action layer or parameter shapes are not this run's."""
    from envs.maqc.control import ACTION_SIZE
    from trvae_jax.model import export_params, make_model

    params, contract, path = read_policy(cfg.init_policy)
    src = config_lib.from_dict(contract["config"])
    where = f"init_policy {cfg.init_policy}"
    if src.variant != cfg.variant:
        raise CheckpointError(f"{where} is a {src.variant!r} policy; this run trains {cfg.variant!r}")
    layer = str(cfg.action).upper()
    if contract["action"] != layer:  # DYN and RPM take 4 values each, but not the same ones
        raise CheckpointError(f"{where} acts on the {contract['action']} layer; this run's layer is {layer}")
    action_dim = ACTION_SIZE[layer]
    model = make_model(cfg, action_dim)
    want = export_params(jax.eval_shape(lambda k: model.init(k, cfg.agents), jax.random.PRNGKey(0)), model)
    got_paths = {jax.tree_util.keystr(k): np.shape(v)[1:] for k, v in jax.tree_util.tree_leaves_with_path(params)}
    for k, v in jax.tree_util.tree_leaves_with_path(want):
        name = jax.tree_util.keystr(k)
        if got_paths.get(name) != tuple(v.shape):
            raise CheckpointError(f"{where}: parameter {name} has shape {got_paths.get(name)} there and {tuple(v.shape)} "
                                  "in this run's networks (another observation, network size or layer?)")
    seeds = cfg.seed + np.arange(members) % cfg.num_seeds
    if src.num_seeds == 1:
        idx = np.zeros(members, int)
    else:
        idx = seeds - src.seed
        if idx.min() < 0 or idx.max() >= src.num_seeds:
            raise CheckpointError(f"{where} holds seeds {src.seed}-{src.seed + src.num_seeds - 1}; this run trains seeds "
                                  f"{seeds.min()}-{seeds.max()} (an export of one seed starts any)")
    return jax.tree.map(lambda x: jnp.asarray(x[idx]), params)


def load_policy(path: str, seed_index: int = 0) -> Callable[..., jax.Array]:
    """``act(obs, key=None) -> actions [..., N, A]`` from a policy export (or a run directory).

    ``obs`` is an ``envs`` Observation, or the pixels array [..., N, 48, 64, 4] (the state
    [..., N, S] for ``truestate``: 12 KIN values, 20 with ``env.state_obs="full"``). Without a key
    the policy is deterministic (latent mean, mean action); with a key it samples as in training.
    """
    from envs.core import Observation
    from trvae_jax.model import make_model

    params, contract, path = read_policy(path)
    cfg = config_lib.from_dict(contract["config"])
    model = make_model(cfg, contract["action_dim"])
    if not 0 <= seed_index < cfg.num_seeds:
        raise CheckpointError(f"policy export {path} has {cfg.num_seeds} seeds; seed_index={seed_index} is out of range")
    params = jax.tree.map(lambda x: jnp.asarray(x[seed_index]), params)

    @functools.partial(jax.jit, static_argnums=3)
    def _act(params, obs, key, deterministic):
        action, _, _ = _act_full(params, obs, key, deterministic)
        return action

    def _act_full(params, obs, key, deterministic):
        full = dict(params)
        shapes = jax.eval_shape(lambda k: model.init(k, cfg.agents), jax.random.PRNGKey(0))
        for g in set(shapes) - set(full):  # act() also evaluates the critic: zeros of the right shape
            full[g] = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[g])
        lead = obs.pixels.shape[:-4] if obs.pixels is not None else obs.state.shape[:-2]
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[len(lead):]), obs)
        a, lp, v = model.act(full, flat, key, deterministic)
        return a.reshape(lead + a.shape[1:]), lp, v

    def _check_obs(obs) -> None:
        """The observation against the export's contract: a clear error, not one from inside Flax."""
        name, x = ("pixels", obs.pixels) if cfg.pixels else ("state", obs.state)
        want = contract["observation"][name]
        if x is None or tuple(x.shape[-len(want["shape"]):]) != tuple(want["shape"]) or x.ndim not in (
                len(want["shape"]), len(want["shape"]) + 1):
            got = None if x is None else tuple(x.shape)
            raise ValueError(f"this {cfg.variant} policy acts on {name} of shape {tuple(want['shape'])} (agents first) "
                             f"or [envs, ...] of them; got {got}")
        if cfg.pixels and jnp.dtype(x.dtype) != jnp.dtype(want["dtype"]):
            raise ValueError(f"this {cfg.variant} policy takes {name} as {want['dtype']} (the camera's frames as "
                             f"the env returns them), got {x.dtype}")

    def act(obs: Any, key: jax.Array | None = None) -> jax.Array:
        if not isinstance(obs, Observation):
            x = jnp.asarray(obs)
            if cfg.pixels:
                obs = Observation(state=None, global_state=None, pixels=x)
            else:
                flat = x.reshape(x.shape[:-2] + (-1,))
                g = jnp.broadcast_to(flat[..., None, :], x.shape[:-1] + (flat.shape[-1],))
                obs = Observation(state=x, global_state=g)
        elif not cfg.pixels:
            obs = Observation(state=obs.state, global_state=obs.global_state)
        else:
            obs = Observation(state=None, global_state=None, pixels=obs.pixels)
        _check_obs(obs)
        if obs.pixels is not None and obs.pixels.ndim == 4:
            obs = Observation(state=None, global_state=None, pixels=obs.pixels[None])
            return _act(params, obs, key if key is not None else jax.random.PRNGKey(0), key is None)[0]
        if obs.pixels is None and obs.state.ndim == 2:
            obs = jax.tree.map(lambda v: v[None], obs)
            return _act(params, obs, key if key is not None else jax.random.PRNGKey(0), key is None)[0]
        return _act(params, obs, key if key is not None else jax.random.PRNGKey(0), key is None)

    act.config = cfg
    act.contract = contract
    return act
