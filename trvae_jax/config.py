"""Training configuration: nested frozen dataclasses, named presets, ``--set`` and ``validate``.

Defaults are the paper preset (``shared/spec/algorithm.md`` §11-§12). A preset is a set of named
overrides applied on top; any field can then be overridden again (``train.py`` flags, or
``--set ppo.actor_lr=1e-3`` for any field by its dotted name). The env's options are the env's
own dataclass (``TrainConfig.env``, validated by the env). Derived sizes are properties, never
written back. A config holds Python values, with one exception: inside a sweep's compiled chunk,
``with_values`` puts each member's traced values of the fields in ``trvae_jax.sweep.SWEEPABLE``
in place (fields the code only ever uses in arithmetic, never in Python control flow).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import types
import typing
from typing import Any

from envs.maqc.control import ACTION_LAYERS
from envs.maqc.options import EnvOptions, MAQCConfig
from envs.maqc.options import validate as validate_env

TASK_STEPS = {"flock": 2_000_000, "leader_follower": 1_000_000}  # paper Sec. 5.1
PRECISIONS = ("fp32", "bf16")  # TrainConfig.precision
ENCODER_UPDATES = ("joint", "separate")  # ReprConfig.encoder_update
SEEDS_LEARNERS = ("auto", "vmap", "loop")  # TrainConfig.seeds_learner
STD_PARAMS = ("sigmoid", "exp")  # PPOConfig.std_param: networks.GaussianStd


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_envs: int = 20
    """Parallel environments per seed (E)."""
    num_steps: int = 200
    """Rollout length per iteration (T)."""
    ppo_epoch: int = 5
    num_mini_batch: int = 4
    """Minibatches per epoch; each holds (E*T)/num_mini_batch (env, time) pairs with all agents."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    """PPO ratio clip, also the value clip."""
    ent_coef: float = 0.01
    value_coef: float = 1.0
    huber_delta: float = 10.0
    value_norm_beta: float = 0.99999
    max_grad_norm: float = 0.5
    """Global-norm clip, per parameter group."""
    adam_eps: float = 1e-6
    actor_lr: float = 5e-4
    critic_lr: float = 5e-3
    critic_warmup_iters: int = 0
    """Iterations at the start in which the policy's parameter groups (the export's: ``actor``,
    and the image encoder where the variant exports one) learn at rate 0 while the critic and
    decoder learn as usual; Adam's moments still gather their gradients. For runs started from a
    policy export (``init_policy``): a fresh critic's advantages are noise, and Adam's first
    steps move every weight by the full rate whatever the gradient's size (PIRLNav's
    critic-learning phase, Ramrakhya et al. 2023). 0 (the paper) = none."""
    policy_lr_warmup_iters: int = 0
    """Then the policy groups' rates rise linearly from rate / (this x updates per iteration) to
    their values over this many iterations (PIRLNav's actor warm-up). 0 = at once."""
    std_param: str = "sigmoid"
    """How the state-independent action std is parameterised (spec §3.4): "sigmoid" is MA2CL's
    ``DiagGaussian``, std = 0.5 sigmoid(rho) with rho0 = 1 (std0 = 0.3655, in (0, 0.5) for ever), the
    drone configs' and the paper preset's; "exp" is on-policy's, std = exp(rho) with rho0 = 0
    (std0 = 1, unbounded)."""
    action_std_init: float = 0.0
    """Initial std of the Gaussian policy: 0 keeps the parameterisation's own start (see
    ``std_param``), else the std starts here (in (0, 0.5) for "sigmoid"). An exploration ablation,
    not a preset. With ``init_policy`` 0 keeps the export's std and a value > 0 replaces it."""
    feature_norm: bool = True
    """LayerNorm on the inputs of the actor's and critic's MLPs (on-policy's
    ``use_feature_normalization``, True in MAPPO and MA2CL). It is scale-invariant, so a state with
    few non-zero entries loses its magnitude: on the ONE_D_* layers the leader sees only the ratio
    of its height to its vertical speed (docs/results.md). False is an ablation, not a preset."""

    @property
    def batch_pairs(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def minibatch_pairs(self) -> int:
        return self.batch_pairs // self.num_mini_batch


@dataclasses.dataclass(frozen=True)
class ReprConfig:
    latent_dim: int = 64
    log_sigma_min: float = -10.0
    log_sigma_max: float = 2.0
    beta1: float = 1e-7
    """KL to the prior (VAE, TRVAE)."""
    beta2: float = 1e-6
    """KL to the previous encoder (TRVAE only)."""
    ae_lambda: float = 1e-6
    encoder_lr: float = 5e-4
    decoder_lr: float = 5e-4
    decoder_weight_decay: float = 1e-7
    rl_latent: str = "sample"
    """'sample' (z = mu + sigma eps, the paper) or 'mean'."""
    recon_target: str = "sac_ae_5bit"
    """'sac_ae_5bit' (SAC+AE's dequantised 5-bit target) or 'unit' (o / 255)."""
    encoder_update: str = "joint"
    """'joint': one clip + Adam chain steps the encoder on the sum of the RL and representation
    gradients (spec §8, one ``jax.grad``); 'separate': the RL losses' gradient (policy, entropy,
    value) and the representation loss's each step it through their own clip + Adam chain, at
    ``encoder_lr``, and the two updates add (Alg. 1's "Update phi, psi with L_TRVAE" as its own
    optimiser; docs/results.md says why it is an option)."""


@dataclasses.dataclass(frozen=True)
class MA2CLConfig:
    """MA2CL's auxiliary task (``--variant ma2cl``; spec §10.1, MA2CL's drone configs)."""

    batch_pairs: int = 512
    """(t, t+1) pairs per auxiliary step (``maska_bsz``); at most the rollout's (T - 1) E."""
    hidden: int = 512
    """Projector width (``maska_latent_dim``)."""
    lr: float = 5e-4
    """Its own Adam, decayed linearly to 0 over the run."""
    adam_eps: float = 1e-8
    max_grad_norm: float = 0.5
    tau: float = 0.01
    """EMA rate of the target CNN and projector (``maska_momentum_tau``)."""


@dataclasses.dataclass(frozen=True)
class LogConfig:
    iters_per_chunk: int = 5
    """Training iterations per compiled chunk (one console line each)."""
    eval_every: int = 5
    """Deterministic evaluation every k iterations (rounded up to whole chunks); 0 = never."""
    eval_episodes: int = 10
    checkpoint_every: int = 10
    """Save a resume checkpoint every k chunks (and always at the end); 0 = only at the end."""
    keep_checkpoints: int = 2
    """Resume checkpoints kept in ``run_dir/checkpoints`` (the newest ones; older are deleted after a
    newer one is complete, as orbax's ``max_to_keep``); 0 = keep all."""
    time_limit_s: float = 0.0
    """Stop cleanly before this many seconds of this process (compile included): the last chunk
    that fits is followed by a checkpoint, and ``--resume`` continues the run. 0 = no limit. For
    machines lent by the call (a 10-minute GPU session), so that no work past a checkpoint is lost."""
    tensorboard: bool = False
    """Also write TensorBoard event files (``run_dir/tb``, through tensorboardX) with every metric."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    task: str = "flock"
    agents: int = 4
    action: str = "PID"
    variant: str = "trvae"
    preset: str = "paper"
    seed: int = 0
    num_seeds: int = 1
    total_steps: int = 0
    """Env steps per seed; 0 = the task's paper budget (flock 2M, leader-follower 1M)."""
    env: EnvOptions = EnvOptions(backend="jax_contacts")
    """The env's options (physics, render hold, observation noise, PID reset, MJX solver, ...):
    ``envs.maqc.options.EnvOptions``; the task, agents and action layer above, and the variant's
    observation, complete them (``env_config``). Training's contacts are the closed form's
    (``backend="jax_contacts"``): they pass the fixtures, agree with MJX's within the tolerances of
    docs/physics.md, train the rows of docs/results.md to the same returns, and run faster;
    ``--set env.backend=mjx`` gives MuJoCo MJX's, the env's own default (``EnvOptions``), which a
    config read without a backend (``from_dict``: runs from before the switch) also keeps."""
    ppo: PPOConfig = PPOConfig()
    repr: ReprConfig = ReprConfig()
    ma2cl: MA2CLConfig = MA2CLConfig()
    log: LogConfig = LogConfig()
    devices: int = 1
    """Local devices the one program spreads over (``trvae_jax.parallel``)."""
    device_mode: str = "data"
    """'data' (each seed's envs split over the devices) or 'members' (the seeds split)."""
    memory_budget_gb: float = 0.0
    """Refuse rollout buffers larger than this (0 = 60 % of the device's memory)."""
    init_policy: str = ""
    """A policy export (``policy/`` of a run directory, or the directory) whose exported groups
    (the actor; encoder + actor for the image variants) start training instead of the fresh
    init: fine-tuning, or a warm start such as ``bench/script_clone.py``'s behaviour clone.
    Everything else (critic, decoder, optimiser, value normaliser) starts fresh. An export of one
    seed starts every seed; one of several starts seed ``s`` from its own seed ``s``. "" = fresh.
    ``ppo.action_std_init`` > 0 restarts the exported actor's std at that value."""
    precision: str = "fp32"
    """'fp32', or 'bf16': the image networks' convolutions and large matmuls compute in bfloat16
    (``networks``: parameters, optimiser state, outputs and losses stay float32). The default stays
    fp32 until the reproduction runs show bf16's curves within seed noise (issue 15)."""
    seeds_learner: str = "auto"
    """How a program of several seeds (or sweep members) runs their learner steps: 'vmap' batches
    them (each convolution becomes a grouped one over the seeds), 'loop' runs one seed's update
    after another inside the same compiled step (``jax.custom_batching.sequential_vmap``); the
    rollouts stay batched either way. The same numbers up to rounding (with 'loop' a seed's update
    is the one it has alone). 'auto' is 'loop', faster on the H100, the H200 and this CPU
    (docs/benchmarks.md, "Members in one program"), except where the seeds are spread over
    devices (``device_mode='members'``), whose loop would run one device at a time: 'vmap' there.
    ``learner_loop`` says which ran. A program of one seed has no seed axis: nothing changes."""
    flat_optimizer: bool = True
    """Each parameter group's clip and Adam update its parameters as one concatenated vector
    (``optax.flatten``) instead of leaf by leaf: one norm reduction and one update a group, where a
    GPU otherwise launches a few small kernels per leaf. The same update up to the rounding of the
    norm's sum, so a run's method name ignores it (``report``). The default since the learner's A/B
    on an H100 and this CPU (docs/benchmarks.md: a faster step and a faster compile on both);
    ``false`` is the leafwise chain that every run before 6770cec used. A checkpoint resumes
    only under the setting it was saved with: an older run continues with ``--set
    flat_optimizer=false``."""

    @property
    def task_name(self) -> str:
        return self.task.replace("-", "_")

    @property
    def steps_per_iteration(self) -> int:
        return self.ppo.batch_pairs

    @property
    def budget(self) -> int:
        return self.total_steps or TASK_STEPS.get(self.task_name, 2_000_000)

    @property
    def num_iterations(self) -> int:
        return max(1, self.budget // self.steps_per_iteration)

    @property
    def num_chunks(self) -> int:
        return -(-self.num_iterations // self.log.iters_per_chunk)

    @property
    def learner_loop(self) -> bool:
        """Whether the seeds' updates run one after another (``seeds_learner``, 'auto' resolved)."""
        if self.seeds_learner == "auto":
            return not (self.devices > 1 and self.device_mode == "members")
        return self.seeds_learner == "loop"

    @property
    def compute_dtype(self):
        """The image networks' compute dtype for ``precision`` (None: float32, as the parameters)."""
        import jax.numpy as jnp

        return jnp.bfloat16 if self.precision == "bf16" else None

    @property
    def pixels(self) -> bool:
        """The variant learns from camera frames (else from the KIN state): the registry says."""
        from trvae_jax import variants

        return variants.get(self.variant).observation == "rgbd"


def env_config(cfg: TrainConfig) -> MAQCConfig:
    """The env ``cfg`` trains on: its options plus task, agents, action layer and observation."""
    return MAQCConfig(task=cfg.task_name, num_agents=cfg.agents, action=str(cfg.action).upper(),
                      obs="rgbd" if cfg.pixels else "kin", **dataclasses.asdict(cfg.env))


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # tiny: two envs, short rollouts, one epoch; a few minutes on 2 CPU cores, mostly the compile
    "cpu-smoke": {
        "total_steps": 512,
        "ppo": {"num_envs": 2, "num_steps": 64, "ppo_epoch": 1, "num_mini_batch": 2},
        "log": {"iters_per_chunk": 2, "eval_every": 4, "eval_episodes": 2, "checkpoint_every": 1},
    },
    # MAT's own PPO settings in MA2CL's drone config (configs/mat/drone/*.yaml); docs/baselines.md
    "mat-ref": {"ppo": {"ppo_epoch": 10, "num_mini_batch": 1, "clip_eps": 0.05, "adam_eps": 1e-5}},
    # many envs and short rollouts for GPUs (spec §12 "suggested start")
    "throughput": {
        "total_steps": 20_000_000,
        "ppo": {"num_envs": 512, "num_steps": 64, "ppo_epoch": 5, "num_mini_batch": 8},
        "log": {"iters_per_chunk": 5, "eval_every": 25, "eval_episodes": 16, "checkpoint_every": 10},
    },
}


def _replace(obj, overrides: dict[str, Any], where: str = ""):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    kw = {}
    for name, value in overrides.items():
        if name not in fields:
            raise ConfigError(f"unknown config field {where}{name!r}; known: {', '.join(fields)}")
        current = getattr(obj, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = _replace(current, value, f"{where}{name}.")
        kw[name] = value
    return dataclasses.replace(obj, **kw)


def make_config(preset: str = "paper", **overrides) -> TrainConfig:
    """The preset's config with ``overrides`` (nested dicts for ``ppo``, ``repr``, ``log``)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    cfg = _replace(TrainConfig(preset=preset), PRESETS[preset])
    return _replace(cfg, overrides)


def with_values(cfg: TrainConfig, values: dict[str, Any]) -> TrainConfig:
    """``cfg`` with fields replaced by dotted name (``{"repr.beta2": 1e-5}``); ``cfg`` itself if empty.

    The values may be traced scalars: a sweep member's, inside the compiled chunk (``trvae_jax.sweep``).
    """
    if not values:
        return cfg
    nested: dict[str, Any] = {}
    for name, value in values.items():
        *path, leaf = name.split(".")
        node = nested
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = value
    return _replace(cfg, nested)


def to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


_ENV_FIELDS = tuple(f.name for f in dataclasses.fields(EnvOptions))


def from_dict(d: dict) -> TrainConfig:
    """Inverse of ``to_dict`` (for config.json and checkpoints).

    Configs written before the env options were nested (top-level ``render_every``,
    ``obs_noise``, ...) are read with those fields moved into ``env``.
    """
    d = dict(d)
    env = dict(d.pop("env", {}))
    env.update({k: d.pop(k) for k in _ENV_FIELDS if k in d})
    if "obs_noise_std" in env:
        env["obs_noise_std"] = tuple(env["obs_noise_std"])
    d["env"] = EnvOptions(**env)
    for name, cls in (("ppo", PPOConfig), ("repr", ReprConfig), ("ma2cl", MA2CLConfig), ("log", LogConfig)):
        if name in d:
            d[name] = cls(**d[name])
    return TrainConfig(**d)


# -- --set NAME=VALUE --------------------------------------------------------------------------------
def field_names(cls=TrainConfig, prefix: str = "") -> dict[str, Any]:
    """Every settable field by dotted name (``ppo.actor_lr``, ``env.reset_controller``) -> its type."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.default):
            out.update(field_names(type(f.default), f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = hints[f.name]
    return out


_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


def _parse_value(name: str, text: str, typ) -> Any:
    """``text`` as a value of the field's type (bool, int, float, str, tuple of floats, or None)."""
    args = typing.get_args(typ)
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        if text.strip().lower() == "none" and type(None) in args:
            return None
        (typ,) = [a for a in args if a is not type(None)]
    t = text.strip()
    try:
        if typ is bool:
            if t.lower() not in _TRUE + _FALSE:
                raise ValueError
            return t.lower() in _TRUE
        if typ is int:
            return int(t)
        if typ is float:
            return float(t)
        if typing.get_origin(typ) is tuple:
            return tuple(float(x) for x in t.split(",") if x.strip())
        return t
    except ValueError:
        kind = {bool: "true or false", int: "an integer", float: "a number"}.get(typ, "comma-separated numbers")
        raise ConfigError(f"--set {name}={text}: expected {kind}") from None


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``["ppo.actor_lr=1e-3", "env.reset_controller=true"]`` -> nested overrides for ``make_config``.

    Values are typed by the field; an unknown name is an error that lists the close ones.
    """
    fields = field_names()
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ConfigError(f"--set takes NAME=VALUE, got {item!r}")
        if name not in fields:
            close = difflib.get_close_matches(name, list(fields), n=4, cutoff=0.6)
            hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(fields)}"
            raise ConfigError(f"--set {name}: no such config field{hint}")
        *path, leaf = name.split(".")
        node = out
        for p in path:
            node = node.setdefault(p, {})
        node[leaf] = _parse_value(name, text, fields[name])
    return out


def parse_env_options(items: list[str]) -> dict[str, Any]:
    """``["backend=jax_contacts", "sleeping_landmarks=true"]`` -> ``envs.make`` keyword arguments.

    The benches' env options, typed and checked as ``--set env.NAME=VALUE`` is.
    """
    items = [item.strip() for item in items if item.strip()]
    for item in items:
        name, sep, _ = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"env option {item!r} is not NAME=VALUE")
    return parse_sets([f"env.{item}" for item in items]).get("env", {})


def merge(base: dict, over: dict) -> dict:
    """Nested dict ``base`` updated by ``over`` (``over`` wins)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def rollout_bytes(cfg: TrainConfig) -> int:
    """Bytes of the uint8 image buffer of one iteration, all seeds (spec §4 layout)."""
    from envs.maqc.camera import IMAGE_SHAPE
    from envs.maqc.tasks import state_dim

    per_obs = math.prod(IMAGE_SHAPE) if cfg.pixels else 4 * state_dim(cfg.env.state_obs) * (cfg.agents + 1)
    return (cfg.ppo.num_steps + 1) * cfg.ppo.num_envs * cfg.agents * per_obs * cfg.num_seeds


def _device_memory_bytes() -> int:
    import jax

    dev = jax.local_devices()[0]  # this process's own (several processes: jax.devices()[0] may be another's)
    try:
        stats = dev.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"])
    except Exception:  # CPU backends have no memory stats
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        return 16 << 30


def _positive_int(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")


def _in_range(name: str, value, low: float, high: float, low_open: bool = False, high_open: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        span = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ConfigError(f"{name} must be a finite number in {span}, got {value!r}")


def validate(cfg: TrainConfig) -> None:
    """Raise ``ConfigError`` naming the first bad field (before anything is traced)."""
    from envs.maqc.tasks import TASKS

    if cfg.task_name not in TASKS:
        raise ConfigError(f"unknown task {cfg.task!r}; known: flock, leader-follower")
    from trvae_jax import variants

    try:
        variants.get(cfg.variant)
    except KeyError as e:
        raise ConfigError(e.args[0]) from None
    if cfg.preset not in PRESETS:
        raise ConfigError(f"unknown preset {cfg.preset!r}; known: {', '.join(PRESETS)}")
    _positive_int("agents", cfg.agents)
    _positive_int("num_seeds", cfg.num_seeds)
    if str(cfg.action).upper() not in ACTION_LAYERS:
        raise ConfigError(f"unknown action layer {cfg.action!r}; known: {', '.join(ACTION_LAYERS)}")
    if cfg.env.obs_noise == "none" and tuple(cfg.env.obs_noise_std) != EnvOptions.obs_noise_std:
        raise ConfigError(f"env.obs_noise_std={tuple(cfg.env.obs_noise_std)} is set but env.obs_noise is 'none': "
                          "choose env.obs_noise 'shared' or 'agent', or drop the sigmas")
    if cfg.env.state_obs != EnvOptions.state_obs and cfg.pixels:
        raise ConfigError(f"env.state_obs={cfg.env.state_obs!r} changes the state vector, which the image variant "
                          f"{cfg.variant!r} does not see: use it with a state-based variant (truestate)")
    try:
        validate_env(env_config(cfg))
    except ValueError as e:
        raise ConfigError(f"env: {e}") from None
    for name in ("num_envs", "num_steps", "ppo_epoch", "num_mini_batch"):
        _positive_int(f"ppo.{name}", getattr(cfg.ppo, name))
    for name in ("critic_warmup_iters", "policy_lr_warmup_iters"):
        v = getattr(cfg.ppo, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"ppo.{name} must be an integer >= 0 (iterations; 0 = none), got {v!r}")
    if cfg.variant == "mat" and cfg.ppo.critic_warmup_iters:
        raise ConfigError("ppo.critic_warmup_iters: MAT's critic is part of its one transformer, which would "
                          "stop learning too; use ppo.policy_lr_warmup_iters alone")
    for name in ("iters_per_chunk", "eval_episodes"):
        _positive_int(f"log.{name}", getattr(cfg.log, name))
    for name in ("eval_every", "checkpoint_every", "keep_checkpoints"):
        v = getattr(cfg.log, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"log.{name} must be an integer >= 0 (0 = never / only at the end), got {v!r}")
    _in_range("log.time_limit_s", cfg.log.time_limit_s, 0.0, math.inf)
    _positive_int("ma2cl.batch_pairs", cfg.ma2cl.batch_pairs)
    _positive_int("ma2cl.hidden", cfg.ma2cl.hidden)
    for name in ("lr", "adam_eps", "max_grad_norm"):
        _in_range(f"ma2cl.{name}", getattr(cfg.ma2cl, name), 0.0, math.inf, low_open=True)
    _in_range("ma2cl.tau", cfg.ma2cl.tau, 0.0, 1.0)
    _in_range("ppo.gamma", cfg.ppo.gamma, 0.0, 1.0)
    _in_range("ppo.gae_lambda", cfg.ppo.gae_lambda, 0.0, 1.0)
    _in_range("ppo.value_norm_beta", cfg.ppo.value_norm_beta, 0.0, 1.0)
    for name in ("actor_lr", "critic_lr", "clip_eps", "huber_delta", "max_grad_norm", "adam_eps"):
        _in_range(f"ppo.{name}", getattr(cfg.ppo, name), 0.0, math.inf, low_open=True)
    for name in ("ent_coef", "value_coef"):
        _in_range(f"ppo.{name}", getattr(cfg.ppo, name), 0.0, math.inf)
    if cfg.ppo.std_param not in STD_PARAMS:
        raise ConfigError(f"ppo.std_param must be {' or '.join(map(repr, STD_PARAMS))}, got {cfg.ppo.std_param!r}")
    if cfg.ppo.std_param == "sigmoid":
        _in_range("ppo.action_std_init (0 = the preset's start, else the initial std; std = 0.5 sigmoid(rho))",
                  cfg.ppo.action_std_init, 0.0, 0.5, high_open=True)
    else:
        _in_range("ppo.action_std_init (0 = the preset's start, else the initial std; std = exp(rho))",
                  cfg.ppo.action_std_init, 0.0, math.inf)
    for name in ("encoder_lr", "decoder_lr"):
        _in_range(f"repr.{name}", getattr(cfg.repr, name), 0.0, math.inf, low_open=True)
    for name in ("beta1", "beta2", "ae_lambda", "decoder_weight_decay"):
        _in_range(f"repr.{name}", getattr(cfg.repr, name), 0.0, math.inf)
    _positive_int("repr.latent_dim", cfg.repr.latent_dim)
    if not cfg.repr.log_sigma_min < cfg.repr.log_sigma_max:
        raise ConfigError(f"repr.log_sigma_min ({cfg.repr.log_sigma_min}) must be below repr.log_sigma_max "
                          f"({cfg.repr.log_sigma_max})")
    if isinstance(cfg.total_steps, bool) or not isinstance(cfg.total_steps, int) or cfg.total_steps < 0:
        raise ConfigError(f"total_steps must be an integer >= 0, got {cfg.total_steps!r}")
    if cfg.ppo.batch_pairs % cfg.ppo.num_mini_batch:
        raise ConfigError(
            f"ppo.num_envs * ppo.num_steps = {cfg.ppo.batch_pairs} (env, time) pairs do not divide into "
            f"ppo.num_mini_batch = {cfg.ppo.num_mini_batch} minibatches"
        )
    if not isinstance(cfg.init_policy, str):
        raise ConfigError(f"init_policy must be the path of a policy export (or \"\"), got {cfg.init_policy!r}")
    if cfg.precision not in PRECISIONS:
        raise ConfigError(f"precision must be {' or '.join(map(repr, PRECISIONS))}, got {cfg.precision!r}")
    if cfg.env.backend != "mjx" and cfg.env.contact_solve != EnvOptions.contact_solve:
        raise ConfigError(f"env.contact_solve={cfg.env.contact_solve!r} picks how MJX solves contacts, and "
                          f"env.backend={cfg.env.backend!r} does not use MJX: add --set env.backend=mjx")
    if not isinstance(cfg.flat_optimizer, bool):
        raise ConfigError(f"flat_optimizer must be true or false, got {cfg.flat_optimizer!r}")
    if cfg.seeds_learner not in SEEDS_LEARNERS:
        raise ConfigError(f"seeds_learner must be {' or '.join(map(repr, SEEDS_LEARNERS))}, got {cfg.seeds_learner!r}")
    if cfg.seeds_learner == "loop" and cfg.devices > 1 and cfg.device_mode == "members":
        raise ConfigError("seeds_learner='loop' runs the seeds' updates one after another, and device_mode='members' "
                          "spreads the seeds over the devices: the loop would run them one device at a time; "
                          "use --set seeds_learner=vmap (or auto, the default) with --device-mode members")
    if cfg.repr.rl_latent not in ("sample", "mean"):
        raise ConfigError(f"repr.rl_latent must be 'sample' or 'mean', got {cfg.repr.rl_latent!r}")
    if cfg.repr.encoder_update not in ENCODER_UPDATES:
        raise ConfigError(f"repr.encoder_update must be {' or '.join(map(repr, ENCODER_UPDATES))}, "
                          f"got {cfg.repr.encoder_update!r}")
    if cfg.repr.recon_target not in ("sac_ae_5bit", "unit"):
        raise ConfigError(f"repr.recon_target must be 'sac_ae_5bit' or 'unit', got {cfg.repr.recon_target!r}")
    need = rollout_bytes(cfg)
    budget = cfg.memory_budget_gb * 1e9 if cfg.memory_budget_gb > 0 else 0.6 * _device_memory_bytes()
    if need > budget:
        raise ConfigError(
            f"the rollout buffer needs {need / 1e9:.1f} GB (num_steps+1={cfg.ppo.num_steps + 1} x "
            f"num_envs={cfg.ppo.num_envs} x agents={cfg.agents} x 48x64x4 bytes x num_seeds={cfg.num_seeds}), "
            f"more than the {budget / 1e9:.1f} GB budget: lower ppo.num_envs or ppo.num_steps"
        )
    if not cfg.ppo.feature_norm and not _has_input_layernorm(cfg):
        raise ConfigError(f"ppo.feature_norm=False drops the input LayerNorm of the state/latent MLPs, which variant "
                          f"{cfg.variant!r} does not have (its actor and critic are not networks.Actor / networks.Critic)")


def _has_input_layernorm(cfg: TrainConfig) -> bool:
    """Does ``cfg.variant``'s model hold an MLP input LayerNorm (``networks.MLPBase``) that
    ``ppo.feature_norm`` switches? Read from its parameter shapes, not from the variant's name."""
    import jax

    from envs.maqc.control import ACTION_SIZE
    from trvae_jax.model import make_model

    model = make_model(dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, feature_norm=True)),
                       ACTION_SIZE[str(cfg.action).upper()])
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0))
    return any("feature_norm" in jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_leaves_with_path(shapes))
