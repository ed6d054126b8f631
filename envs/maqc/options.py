"""The MAQC env's construction options and their validation: plain data, the one place that
names every option, its default and its allowed values."""

from __future__ import annotations

import dataclasses

import numpy as np

from envs.maqc import control, tasks
from envs.maqc.constants import DRONE
from envs.maqc.contact_solver import NEWTON_LOOPS

PHYSICS_MODES = ("PYB", "DYN", "PYB_GND_DRAG_DW")
DRONE_COLLISIONS = ("sphere", "cylinder", "none")
BACKENDS = ("mjx", "jax", "jax_contacts")
OBS_TYPES = ("rgbd", "kin")
CONTACT_SOLVES = ("mjx", "blocks")
DEPTH_MODES = ("code", "metric")
NOISE_MODES = ("none", "shared", "agent")


@dataclasses.dataclass(frozen=True)
class EnvOptions:
    """The env's options besides what it is (task, agents, action layer, observation): all static.

    The trainer's config holds one of these (``TrainConfig.env``, ``--set env.NAME=VALUE``).
    """

    physics: str = "PYB"
    """'PYB' (what MA2CL runs), 'DYN' (explicit model) or 'PYB_GND_DRAG_DW'."""
    render_every: int = 2
    """A new camera frame every k env steps (on steps 1, 1+k, ...), the last one repeated in
    between: 2 is the original's 24 Hz render hold at 48 Hz control, 1 renders every step."""
    depth: str = "code"
    """Alpha channel: 'code' (uint8 floor(255 z_b), MA2CL) or 'metric' (float32 frames, metres)."""
    shadows: bool = True
    """Cast hard shadows from the light (spec §7.1)."""
    camera_far: float = 3.0
    """The cameras' far plane in metres (along the view axis): 3.0 is MA2CL's local env copy, which
    the spec and the fixtures follow; 1000.0 is the upstream aviaries' (spec maqc.md §10, which
    MA2CL's ``train.py`` imports). The nearer plane cuts the ground off in the distance, and a
    level camera high enough sees none (docs/results.md measures what each shows of the height)."""
    obs_noise: str = "none"
    """Noisy-observation experiment (algorithm.md §13): 'none', 'shared' (one N(0, sigma^2) image
    per env and step for all agents) or 'agent' (independent per agent)."""
    obs_noise_std: tuple[float, ...] = (10.0,)
    """sigma in 0-255 units: one value for 'shared'; one per agent for 'agent' (paper, N=4:
    (10, 5, 2, 5))."""
    backend: str = "mjx"
    """'mjx' (contacts resolved by MuJoCo MJX), 'jax' (free flight only, the spec's integrator) or
    'jax_contacts' (the spec's integrator with the scene's contacts in closed form and MuJoCo's
    soft-contact model solved body by body, no MJX: ``contacts.py``; opt-in, docs/physics.md
    measures it against MJX)."""
    drone_collision: str = "sphere"
    """Drone-drone / drone-landmark proxy: 'sphere', 'cylinder' or 'none' (see scene.py)."""
    landmarks: bool | None = None
    """Load the four landmarks; default: only with image observations, as the original."""
    reset_controller: bool = False
    """Reset the PID controllers on every reset (the original never does)."""
    state_obs: str = "kin"
    """The state vector (``obs.state``, what the state-based variants see): 'kin' (MA2CL's 12-dim
    KIN: angular velocity as a unit vector, no motor speeds), 'full' (the paper's 20 values:
    adds the quaternion, the angular velocity's magnitude and the motor speeds; ``tasks.full_obs``)
    or 'kin_rate' (KIN with the angular velocity's magnitude kept; ``tasks.kin_rate_obs``)."""
    reward_form: str = "code"
    """'code' (followers compare heights, the default) or 'paper' (eq. 9-12)."""
    jacobian: str = "auto"
    """MJX jacobian: 'sparse', 'dense' or 'auto' (sparse on CPU, whose dense path deadlocks)."""
    solver_iterations: int = 2
    """Newton iterations for contacts, MJX's or ``contacts.py``'s (2: as close to a converged solve as 4 are, where
    docs/physics.md measured it; each iteration is a sequence of small kernels, which sets the
    latency of small batches on a GPU)."""
    ls_iterations: int = 4
    """MJX line-search iterations per Newton iteration."""
    contact_solve: str = "blocks"
    """'blocks': MJX's forward pass solved by body blocks (mass matrix and Newton Hessian with the
    landmarks eliminated first, contact rows from statically known bodies: ``contact_solver.py``;
    the same solution up to float32 rounding); 'mjx': ``mjx.forward`` as is. 'blocks' is the
    default because it measured faster with landmarks (docs/physics.md, docs/benchmarks.md).
    Without landmarks both are ``mjx.forward``."""
    solver_loop: str = "while"
    """The block solve's Newton loop: 'while' (MJX's: it stops once every env of the batch has
    converged, which on a GPU reads the loop's predicate back to the host after every iteration)
    or 'fixed' (always ``solver_iterations`` iterations, each env keeping its values once
    converged: the same iterates, with no device-to-host read in the step). Needs
    ``contact_solve='blocks'``; a scene of drones alone, which 'while' leaves to ``mjx.forward``,
    then takes the block path too (the same solution up to float32 rounding)."""
    compact_contacts: bool = True
    """Under ``step_batch``, the costly scene only for the envs that need it, gathered into a
    sub-batch (``contacts.touching_batches``) instead of for every env once one needs it: with
    backend='jax_contacts' in the drones-only scene, the contact solve for the envs that touch
    something (``contacts.drone_steps``); with ``sleeping_landmarks``, the full scene for the envs
    whose landmarks are awake (``MAQC._physics_batch``). The same results as ``vmap(step)``; False
    is the whole-batch path, kept to measure what the gather saves (docs/benchmarks.md)."""
    sub_batch_ratio: int = 4
    """The ratio between ``compact_contacts``' sub-batch sizes (E/r, E/r**2, ... down to 64; the
    whole batch, no smaller than that, at the paper preset's E = 20): 2 fits the touching envs
    more tightly than 4, for more copies of the solve to compile. docs/benchmarks.md has the
    GPU's A/B at E = 8,192 and 32,768."""
    sleeping_landmarks: bool = False
    """Speed option (the original never lets a landmark sleep): landmarks at rest with no drone
    near leave the solve, frozen, and the drones step with the drones-only model until a drone
    comes near (``sleep.py`` gives the rule; docs/physics.md what it changes)."""
    replay_landmark_fall: bool = False
    """Speed option of ``sleeping_landmarks`` with backend='jax_contacts': the landmarks' fall from
    their spawn poses to rest, the same in every episode while no drone comes near, is solved once
    when the env is built and replayed from that table, so that the drones step in the
    drones-only scene from the reset on (``sleep.py``; docs/physics.md)."""


@dataclasses.dataclass(frozen=True)
class MAQCConfig(EnvOptions):
    """Everything that builds a MAQC env: what it is, and its options (``EnvOptions``)."""

    task: str = "flock"
    """'flock' or 'leader_follower'."""
    num_agents: int = 4
    """Number of drones (>= 1); agent 0 is the leader."""
    action: str = "PID"
    """Action layer: 'RPM', 'DYN', 'PID' or their 'ONE_D_*' forms (spec §6)."""
    obs: str = "rgbd"
    """'rgbd' (every drone's 64x48 RGB-D camera frame, the paper's setting; KIN stays in
    ``obs.state``) or 'kin' (the 12-dim KIN vector only, no camera, no landmarks)."""


def _check_choice(name: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"{name}={value!r} is not valid; allowed values: {', '.join(map(repr, allowed))}")


def validate(cfg: MAQCConfig) -> None:
    """Raise ValueError naming the bad option and the allowed values."""
    _check_choice("task", cfg.task, tasks.TASKS)
    _check_choice("action", cfg.action, control.ACTION_LAYERS)
    _check_choice("physics", cfg.physics, PHYSICS_MODES)
    _check_choice("obs", cfg.obs, OBS_TYPES)
    _check_choice("backend", cfg.backend, BACKENDS)
    _check_choice("depth", cfg.depth, DEPTH_MODES)
    _check_choice("obs_noise", cfg.obs_noise, NOISE_MODES)
    if isinstance(cfg.camera_far, bool) or not isinstance(cfg.camera_far, (int, float, np.integer, np.floating)) \
            or not np.isfinite(cfg.camera_far) or cfg.camera_far <= DRONE.arm:
        raise ValueError(f"camera_far must be a finite number of metres above the near plane ({DRONE.arm} m), "
                         f"got {cfg.camera_far!r}")
    if isinstance(cfg.render_every, bool) or not isinstance(cfg.render_every, (int, np.integer)) or cfg.render_every < 1:
        raise ValueError(f"render_every must be an integer >= 1, got {cfg.render_every!r}")
    std = np.atleast_1d(np.asarray(cfg.obs_noise_std, dtype=float))
    if cfg.obs_noise != "none":
        if cfg.obs != "rgbd" or cfg.depth != "code":
            raise ValueError("obs_noise applies to uint8 camera frames: it needs obs='rgbd' and depth='code'")
        if not np.all(np.isfinite(std)) or np.any(std < 0):
            raise ValueError(f"obs_noise_std must be finite and >= 0, got {cfg.obs_noise_std!r}")
        if cfg.obs_noise == "shared" and std.size != 1:
            raise ValueError(f"obs_noise='shared' takes one sigma, got {cfg.obs_noise_std!r}")
        if cfg.obs_noise == "agent" and std.size != int(cfg.num_agents):
            raise ValueError(
                f"obs_noise='agent' needs one sigma per agent ({cfg.num_agents}), got {cfg.obs_noise_std!r}; "
                "the paper's values for 4 agents are (10, 5, 2, 5)"
            )
    _check_choice("drone_collision", cfg.drone_collision, DRONE_COLLISIONS)
    _check_choice("state_obs", cfg.state_obs, tasks.STATE_OBS)
    _check_choice("reward_form", cfg.reward_form, tasks.REWARD_FORMS)
    _check_choice("jacobian", cfg.jacobian, ("auto", "sparse", "dense"))
    _check_choice("contact_solve", cfg.contact_solve, CONTACT_SOLVES)
    _check_choice("solver_loop", cfg.solver_loop, NEWTON_LOOPS)
    if cfg.solver_loop == "fixed" and (cfg.backend != "mjx" or cfg.contact_solve != "blocks"):
        raise ValueError("solver_loop='fixed' is a loop of the block contact solve: it needs backend='mjx' and "
                         f"contact_solve='blocks' (got backend={cfg.backend!r}, contact_solve={cfg.contact_solve!r})")
    if cfg.backend == "jax_contacts" and cfg.drone_collision == "cylinder":
        raise ValueError("backend='jax_contacts' collides drones as spheres or not at all: drone_collision "
                         "'sphere' or 'none' (the cylinder-cylinder pair needs MJX: backend='mjx')")
    if not isinstance(cfg.compact_contacts, (bool, np.bool_)):
        raise ValueError(f"compact_contacts must be true or false, got {cfg.compact_contacts!r}")
    r = cfg.sub_batch_ratio
    if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < 2:
        raise ValueError(f"sub_batch_ratio must be an integer >= 2, got {r!r}")
    if not isinstance(cfg.sleeping_landmarks, (bool, np.bool_)):
        raise ValueError(f"sleeping_landmarks must be true or false, got {cfg.sleeping_landmarks!r}")
    if cfg.sleeping_landmarks:
        has_landmarks = cfg.landmarks if cfg.landmarks is not None else cfg.obs != "kin"
        if not has_landmarks or cfg.backend == "jax" or cfg.physics == "DYN":
            raise ValueError("sleeping_landmarks needs landmarks in the contact solve: landmarks loaded (obs='rgbd' or "
                             "landmarks=True), backend='mjx' or 'jax_contacts' and a PYB physics mode (DYN never "
                             "moves them)")
    if not isinstance(cfg.replay_landmark_fall, (bool, np.bool_)):
        raise ValueError(f"replay_landmark_fall must be true or false, got {cfg.replay_landmark_fall!r}")
    if cfg.replay_landmark_fall and not (cfg.sleeping_landmarks and cfg.backend == "jax_contacts"):
        raise ValueError("replay_landmark_fall replays the fall of sleeping landmarks in the closed-form solve: it needs "
                         f"sleeping_landmarks=True and backend='jax_contacts' (got sleeping_landmarks="
                         f"{cfg.sleeping_landmarks!r}, backend={cfg.backend!r})")
    if isinstance(cfg.num_agents, bool) or not isinstance(cfg.num_agents, (int, np.integer)):
        raise ValueError(f"num_agents must be an integer >= 1, got {cfg.num_agents!r}")
    if cfg.num_agents < 1:
        raise ValueError(f"num_agents must be >= 1, got {cfg.num_agents}")
    for name in ("solver_iterations", "ls_iterations"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
