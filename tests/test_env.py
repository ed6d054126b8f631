"""MAQC env: API, bad input, jit/vmap over every task x layer x size, contacts, closed forms."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.maqc.constants import DRONE

KEY = jax.random.PRNGKey(0)


# -- bad input -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(task="hover"), ["task='hover'", "flock", "leader_follower"]),
        (dict(task="flock", action="VEL"), ["action='VEL'", "PID", "DYN", "RPM"]),
        (dict(task="flock", num_agents=0), ["num_agents", ">= 1"]),
        (dict(task="flock", num_agents=2.5), ["num_agents", "integer"]),
        (dict(task="flock", physics="PYB_GND"), ["physics='PYB_GND'", "PYB_GND_DRAG_DW"]),
        (dict(task="flock", backend="warp"), ["backend='warp'", "mjx"]),
        (dict(task="flock", obs="rgb"), ["obs='rgb'", "kin"]),
        (dict(task="flock", state_obs="kin20"), ["state_obs='kin20'", "full"]),
        (dict(task="flock", colour="red"), ["unknown option", "colour", "drone_collision"]),
    ],
)
def test_bad_construction_names_the_problem(kwargs, words):
    with pytest.raises(ValueError) as e:
        envs.make(**kwargs)
    for w in words:
        assert w in str(e.value)


def test_wrong_action_shape_is_caught_at_trace_time():
    env = envs.make("flock", 3, "PID", backend="jax", obs="kin")
    s = env.reset(KEY)
    with pytest.raises(ValueError, match=r"action has shape \(3, 4\).*expects \(3, 3\)"):
        jax.jit(env.step)(s, jnp.zeros((3, 4)))


# -- every task x action layer x size compiles, vmaps and stays finite --------------------------------
def _rollout(env, num_envs, steps, scale, key):
    reset = jax.vmap(env.reset)
    step = jax.vmap(env.step)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        s = reset(jax.random.split(k0, num_envs))

        def body(s, k):
            a = scale * jax.random.uniform(k, (num_envs, env.num_agents, env.action_size), minval=-1, maxval=1)
            s = step(s, a)
            return s, (s.drones.pos, s.reward, s.done, s.nonfinite, s.contact)

        return jax.lax.scan(body, s, jax.random.split(k1, steps))

    return run(key)


# Fast: flock at N = 1 and both tasks at N = 4; the rest slow. The tasks differ in rewards and KIN
# scaling only (their own tests and the fixtures check those); each combination compiles for 15 to
# 30 s on the 2-core CPU.
def _slow_combination(task, action, n):  # each combination compiles its own env (20-25 s cold)
    """Fast: every layer on Flock at N = 4, PID on both tasks at N = 4 and on Flock at N = 1 (the
    task changes only the reward and the targets); the rest are slow."""
    return n > 4 or (n == 1 and (task != "flock" or action != "PID")) or (task != "flock" and action != "PID")


_COMBINATIONS = [
    pytest.param(task, action, n, id=f"{n}-{action}-{task}",
                 marks=[pytest.mark.slow] if _slow_combination(task, action, n) else [])
    for n in (1, 4, 7, 16) for action in ("PID", "DYN", "RPM") for task in ("flock", "leader_follower")
]


@pytest.mark.parametrize("task, action, n", _COMBINATIONS)
def test_jit_vmap_all_combinations(task, action, n):
    env = envs.make(task, n, action, obs="kin")
    s0 = jax.jit(env.reset)(KEY)
    assert s0.obs.state.shape == (n, 12) and s0.obs.global_state.shape == (n, 12 * n)
    assert s0.drones.pos.dtype == jnp.float32
    np.testing.assert_allclose(s0.drones.pos, DRONE.init_positions(n), atol=1e-7)
    final, (pos, rew, done, nonfinite, contact) = _rollout(envs.AutoReset(env), 2, 40, 1.0, KEY)
    assert pos.shape == (40, 2, n, 3)
    assert np.isfinite(np.asarray(pos)).all() and np.isfinite(np.asarray(rew)).all()
    assert not np.asarray(nonfinite).any() and not np.asarray(done).any()
    # the team reward is given to every agent
    np.testing.assert_array_equal(np.asarray(rew).min(-1), np.asarray(rew).max(-1))


def test_full_state_observation_is_the_papers_twenty_values():
    """env.state_obs='full': after RPM steps its motor speeds are the RPM layer's closed form
    hover (1 + 0.05 a), read as 0.05 a hover / (max - hover); the KIN quantities are the KIN
    observation of the same flight; the quaternion is the state's (unit norm); the angular
    velocity keeps the magnitude that KIN's unit vector drops. 'kin_rate' is KIN with that
    angular velocity in place of the unit vector."""
    a = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (3, 4)), jnp.float32)
    obs = {}
    for kind in ("kin", "full", "kin_rate"):
        env = envs.make("flock", 3, "RPM", backend="jax", obs="kin", state_obs=kind)
        s = env.reset(KEY)
        for _ in range(3):
            s = env.step(s, a)
        obs[kind] = (np.asarray(s.obs.state), np.asarray(s.obs.global_state))
    kin, (full, glob) = obs["kin"][0], obs["full"]
    assert full.shape == (3, 20) and glob.shape == (3, 60)
    np.testing.assert_array_equal(glob, np.broadcast_to(full.reshape(-1), (3, 60)))
    np.testing.assert_allclose(full[:, [0, 1, 2, 7, 8, 9, 10, 11, 12]], kin[:, :9], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(full[:, 3:7], axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(full[:, 3:7], np.asarray(s.drones.quat), atol=1e-6)
    omega = full[:, 13:16] * 2 * np.pi
    np.testing.assert_allclose(omega, np.asarray(s.drones.ang_vel), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(omega / np.linalg.norm(omega, axis=-1, keepdims=True), kin[:, 9:12], atol=1e-5)
    want = 0.05 * np.asarray(a) * DRONE.hover_rpm / (DRONE.max_rpm - DRONE.hover_rpm)
    np.testing.assert_allclose(full[:, 16:20], want, atol=1e-5)
    rate, rate_glob = obs["kin_rate"]
    assert rate.shape == (3, 12) and rate_glob.shape == (3, 36)
    np.testing.assert_allclose(rate[:, :9], kin[:, :9], atol=1e-6)
    np.testing.assert_allclose(rate[:, 9:] * 2 * np.pi, np.asarray(s.drones.ang_vel), rtol=1e-5, atol=1e-6)


def test_random_actions_hit_the_ground_and_rest_on_it():
    """Contacts are resolved: with random RPM actions drones reach the ground within a fraction of
    a second (the original: 7-55 control steps) and then do not sink through it."""
    env = envs.make("flock", 4, "RPM", obs="kin")
    _, (pos, _, _, _, contact) = _rollout(env, 4, 144, 1.0, KEY)  # 3 s
    contact = np.asarray(contact)
    first = contact.any(-1).argmax(0)  # per env, first control step with a contact
    assert (contact.any(axis=(0, 2))).all(), "every env has a contact"
    assert (first < 60).all(), first
    # The drone's cylinder is 0.025 m tall: its centre never goes far below 0.0125 m.
    assert np.asarray(pos)[..., 2].min() > 0.0125 - 0.01


def test_drone_at_rest_on_the_ground_stays_there():
    env = envs.make("flock", 2, "RPM", obs="kin")
    a = jnp.full((2, 4), -20.0)  # rpm = 0: motors off
    s = env.reset(KEY)
    step = jax.jit(env.step)
    for _ in range(96):  # 2 s
        s = step(s, a)
    # an eager reset's state is committed as the step's own output is: one compile, not two
    assert step._cache_size() == 1
    z = np.asarray(s.drones.pos[:, 2])
    np.testing.assert_allclose(z, DRONE.collision_h / 2, atol=2e-3)
    assert np.abs(np.asarray(s.drones.vel)).max() < 1e-2
    assert np.asarray(s.contact).all()


def test_free_fall_dyn_closed_form():
    """DYN physics, motors off: semi-implicit Euler gives z_n = z0 - g dt^2 n (n + 1) / 2."""
    env = envs.make("flock", 3, "RPM", physics="DYN", obs="kin")
    s = env.reset(KEY)
    a = jnp.full((3, 4), -20.0)
    step = jax.jit(env.step)
    for t in range(1, 4):
        s = step(s, a)
        n = 5 * t
        z = DRONE.init_z - DRONE.g * DRONE.dt**2 * n * (n + 1) / 2
        np.testing.assert_allclose(s.drones.pos[:, 2], z, rtol=1e-6)
        np.testing.assert_allclose(s.drones.ang_vel, -1.0)  # DYN's dummy angular velocity


def test_hover_rpm_holds_altitude_in_free_flight():
    """PYB physics at exactly HOVER_RPM: thrust equals weight, damping is zero at rest."""
    env = envs.make("leader_follower", 2, "RPM", backend="jax", obs="kin")
    s = env.reset(KEY)
    step = jax.jit(env.step)
    for _ in range(48):
        s = step(s, jnp.zeros((2, 4)))
    np.testing.assert_allclose(s.drones.pos, DRONE.init_positions(2), atol=2e-5)


@pytest.mark.parametrize("action", [pytest.param("ONE_D_RPM", marks=pytest.mark.slow), "ONE_D_PID"])
def test_one_d_flight_is_exactly_vertical_so_kin_has_two_nonzero_entries(action):
    """Equal rotor speeds give zero net torque, so a drone flown by a ONE_D_* layer climbs without
    any rotation: angular velocity exactly 0 (PyBullet's PYB step gives the same: its moment arms
    are symmetric), x, y unchanged. Its KIN vector then holds only z / 5 and v_z: what the actor's
    input LayerNorm reduces to their ratio (``networks.MLPBase``)."""
    env = envs.make("flock", 2, action, reset_controller=True, obs="kin")  # no camera: KIN is what it checks
    s = env.reset(KEY)
    step = jax.jit(env.step)
    for _ in range(30):
        s = step(s, jnp.full((2, 1), 0.5))
    np.testing.assert_array_equal(s.drones.ang_vel, 0.0)
    np.testing.assert_array_equal(s.drones.pos[:, :2], np.asarray(DRONE.init_positions(2), np.float32)[:, :2])
    assert float(s.drones.pos[0, 2]) > DRONE.init_z + 0.05  # it climbed
    kin = np.asarray(s.obs.state[0])  # the leader, at x = y = 0
    assert set(np.flatnonzero(kin)) == {2, 8}  # z / 5 and v_z


@pytest.mark.slow  # an option (backend="jax": no contacts); the closed-form contacts' tests are fast
def test_mjx_and_jax_backends_agree_in_free_flight():
    # Open-loop RPMs (the closed PID loop is chaotic and would amplify float32 rounding).
    a = jnp.asarray(np.random.default_rng(0).uniform(-0.3, 0.3, (30, 4, 4)), jnp.float32)
    out = {}
    for backend in ("mjx", "jax"):
        env = envs.make("flock", 4, "RPM", backend=backend, obs="kin")
        s = env.reset(KEY)
        step = jax.jit(env.step)
        for t in range(30):
            s = step(s, a[t])
        assert not np.asarray(s.contact).any()
        out[backend] = np.asarray(s.drones.pos)
    np.testing.assert_allclose(out["mjx"], out["jax"], atol=1e-5)


def test_autoreset_episode_of_242_steps_and_controller_carry_over():
    for reset_controller in (False, True):
        env = envs.make("flock", 2, "PID", backend="jax", auto_reset=True, reset_controller=reset_controller, obs="kin")
        s = env.reset(KEY)
        step = jax.jit(env.step)
        total = 0.0
        a = jnp.full((2, 3), 0.5)
        for t in range(1, 243):
            s = step(s, a)
            total += float(s.reward[0])
            assert bool(s.done) == (t == 242), t
        assert int(s.step) == 0 and int(s.episode.finished) == 1 and int(s.episode.last_length) == 242
        np.testing.assert_allclose(float(s.episode.last_ret), total, rtol=1e-5)
        np.testing.assert_allclose(s.drones.pos, DRONE.init_positions(2), atol=1e-7)
        ctrl_zero = not np.asarray(s.ctrl.integral_pos_e).any()
        assert ctrl_zero == reset_controller


def test_states_hold_no_nan_sentinel():
    """A user's "no NaN in the state" guard must hold on a healthy state: reset and a step."""
    env = envs.make("flock", 2, "PID", backend="jax", auto_reset=True, obs="kin")
    s = env.reset(KEY)
    for state in (s, jax.jit(env.step)(s, jnp.zeros((2, 3)))):
        floats = [x for x in jax.tree.leaves(state) if jnp.issubdtype(x.dtype, jnp.floating)]
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in floats)


def test_episode_steps_is_the_recorded_episode_length(fixtures_dir):
    """The episode length every eval loop uses equals where the original's done flag first rises."""
    done = np.load(fixtures_dir / "closed_loop_pid.npz")["done"]  # [C, S]
    first = {int(np.argmax(row)) + 1 for row in done}
    assert first == {envs.make("flock", 2, "PID", obs="kin", backend="jax").episode_steps}


def test_non_finite_state_is_rolled_back_and_ends_the_episode():
    env = envs.make("flock", 2, "RPM", obs="kin")
    s = env.reset(KEY)
    s1 = jax.jit(env.step)(s, jnp.full((2, 4), jnp.nan))
    assert bool(s1.nonfinite) and bool(s1.done)
    np.testing.assert_array_equal(s1.drones.pos, s.drones.pos)
    assert np.isfinite(np.asarray(s1.obs.state)).all() and np.isfinite(np.asarray(s1.reward)).all()


def test_float64_when_x64_is_enabled():
    jax.config.update("jax_enable_x64", True)
    try:
        env = envs.make("flock", 2, "DYN", backend="jax", obs="kin")
        s = jax.jit(env.step)(env.reset(KEY), jnp.zeros((2, 4)))
        assert s.drones.pos.dtype == jnp.float64 and s.reward.dtype == jnp.float64
    finally:
        jax.config.update("jax_enable_x64", False)


def test_paper_reward_form_option():
    from envs.maqc import tasks

    pos = jnp.asarray([[0.0, 0.0, 1.0], [0.1, 0.3, 0.5], [0.2, 0.1, 0.9]])
    r = np.asarray(tasks.agent_rewards("flock", pos, "paper"))
    np.testing.assert_allclose(r, [0.0, -(0.3 - 0.0) ** 2, -(0.1 - 0.3) ** 2], atol=1e-7)
    r = np.asarray(tasks.agent_rewards("leader_follower", pos, "paper"))
    np.testing.assert_allclose(r[1], -(1 / 3) * (0.1**2 + 0.3**2 + 0.5**2), atol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("task", ["flock", "leader_follower"])
def test_32_agents(task):
    env = envs.AutoReset(envs.make(task, 32, "PID", obs="kin"))
    final, (pos, rew, done, nonfinite, _) = _rollout(env, 2, 10, 1.0, KEY)
    assert pos.shape == (10, 2, 32, 3) and np.isfinite(np.asarray(pos)).all()
    np.testing.assert_allclose(final.obs.state.shape, (2, 32, 12))


@pytest.mark.slow
@pytest.mark.parametrize("action", ["PID", "DYN", "RPM"])
def test_1e5_random_steps_no_nan(action):
    """The soak: 100k steps per action layer of uniform actions at 3x the action range, through
    resets: no step turns non-finite (none is rolled back and flagged), positions and rewards stay finite."""
    env = envs.AutoReset(envs.make("flock", 4, action, obs="kin"))
    final, (pos, rew, done, nonfinite, _) = _rollout(env, 64, 1563, 3.0, jax.random.PRNGKey(3))
    assert not np.asarray(nonfinite).any()
    assert np.isfinite(np.asarray(pos)).all() and np.isfinite(np.asarray(rew)).all()
    assert int(final.episode.finished.sum()) >= 64 * 6


def test_landmarks_fall_onto_the_ground():
    """With landmarks (loaded for image observations) they drop from z = 0.1 and come to rest."""
    env = envs.make("flock", 2, "PID", landmarks=True, obs="kin")  # the image scene's physics, no camera
    s = env.reset(KEY)
    pos0, quat0 = env.landmark_poses(s)
    np.testing.assert_allclose(pos0, [[1, 0, 0.1], [0, 1, 0.1], [-1, 0, 0.1], [0, -1, 0.1]], atol=1e-6)
    step = jax.jit(env.step)
    for _ in range(24):  # 0.5 s
        s = step(s, jnp.zeros((2, 3)))
    pos, quat = env.landmark_poses(s)
    # sphere r 0.03 and cube half-size 0.025 rest on the plane (the fixtures: 0.02999, 0.02499)
    np.testing.assert_allclose(pos[:2, 2], [0.03, 0.025], atol=2e-3)
    np.testing.assert_allclose(pos[:, :2], pos0[:, :2], atol=1e-3)
    assert np.isfinite(np.asarray(quat)).all()


# -- block Hessian contact solve (contact_solver.py) -----------------------------------------------
@pytest.mark.parametrize("hub_solve", ["library", "blocked"])
def test_block_hessian_solve_equals_a_dense_solve(hub_solve):
    """(M + J^T W J)^-1 g with landmark blocks eliminated first = numpy's dense solve (float64 math
    on a random system of the scene's structure: 4 hub bodies, 4 leaves coupled to the hub only),
    with the hub factorised by the library or block by block."""
    from envs.maqc import contact_solver

    rng = np.random.default_rng(0)
    plan = contact_solver.BlockPlan(hub=24, num_leaves=4, hub_solve=hub_solve)
    mass = np.zeros((48, 48))
    for b in range(8):
        a = rng.normal(size=(6, 6))
        mass[6 * b : 6 * b + 6, 6 * b : 6 * b + 6] = a @ a.T + 0.1 * np.eye(6)
    jac = np.zeros((60, 48))
    for r in range(60):  # each row: a hub body, optionally with one leaf (never two leaves)
        hub = rng.integers(0, 4)
        jac[r, 6 * hub : 6 * hub + 6] = rng.normal(size=6)
        if r % 3:
            leaf = rng.integers(4, 8)
            jac[r, 6 * leaf : 6 * leaf + 6] = rng.normal(size=6)
    weight = rng.uniform(0, 5, size=60) * (rng.uniform(size=60) > 0.3)  # inactive rows weigh 0
    g = rng.normal(size=48)
    want = np.linalg.solve(mass + jac.T @ (weight[:, None] * jac), g)
    got = contact_solver.hessian_solve(*(jnp.asarray(x, jnp.float32) for x in (mass, jac, weight, g)), plan)
    np.testing.assert_allclose(np.asarray(got), want, rtol=2e-3, atol=2e-4 * np.abs(want).max())


def _highest(fn):
    """``fn`` traced at full float32 matmul precision, as ``env.step`` runs: on a GPU the default
    (TF32) would make MJX's own matrix products the less accurate side of a comparison."""
    def wrapped(*args):
        with jax.default_matmul_precision("highest"):
            return fn(*args)
    return wrapped


FORWARD_ENVS = 8  # the batch of both forward-pass comparisons below, which share their programs


@pytest.fixture(scope="module")
def vision_physics():
    """The vision scene's physics (MJX, block plan) and its forward pass both ways, vmapped over
    ``FORWARD_ENVS`` states: (env, mjx.forward, the block solve's forward), compiled once for
    the two tests that compare them."""
    from mujoco import mjx

    from envs.maqc import contact_solver

    env = envs.make("flock", 4, "PID", obs="kin", landmarks=True, contact_solve="blocks")
    ref = jax.jit(jax.vmap(_highest(lambda d: mjx.forward(env.mjx_model, d))))
    new = jax.jit(jax.vmap(_highest(lambda d: contact_solver.forward(env.mjx_model, d, env.block_plan))))
    return env, ref, new


# slow: 251 s cold in the suite on 2026-12-25 (MJX's forward pass and the block solve's, compiled);
# the block solve is MJX's backend, which training left at a079817; the fixtures' physics check
# (test_verify.py) stays fast
@pytest.mark.slow
def test_block_contact_solve_matches_mjx_forward(vision_physics):
    """The env's forward pass with the block solve gives mjx.forward's accelerations and
    constraint forces on states of a vision-scene rollout (drones crash, landmarks rest)."""
    env, ref, new = vision_physics
    assert (env.block_plan.hub, env.block_plan.num_leaves, env.block_plan.hub_solve) == (24, 4, "library")
    s = jax.vmap(env.reset)(jax.random.split(KEY, FORWARD_ENVS))
    step = jax.jit(env.step_batch)
    key = jax.random.PRNGKey(5)
    active = 0
    for t in range(40):
        key, k = jax.random.split(key)
        s = step(s, jax.random.uniform(k, (FORWARD_ENVS, 4, 3), minval=-1.0, maxval=1.0))
        if t % 8 == 7:
            a, b = ref(s.data), new(s.data)
            active += int(np.sum(np.asarray(a._impl.efc_force) != 0))
            for name in ("qacc", "qfrc_constraint"):
                x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
                np.testing.assert_allclose(y, x, atol=2e-5 * np.abs(x).max(), err_msg=name)
    assert active > 0  # contacts were being solved


@pytest.mark.slow  # an option (solver_loop="fixed"; the default is MJX's while_loop): 4 env programs, 170 s cold
@pytest.mark.parametrize("landmarks", [True, False])
def test_fixed_newton_loop_gives_the_while_loops_iterates_with_no_unbounded_loop(landmarks):
    """solver_loop='fixed' runs the block solve's Newton loop as a scan that masks converged envs.
    With the landmarks, a batch of crashing drones steps bit for bit as with MJX's while_loop;
    drones alone (which 'while' leaves to mjx.forward) take the block path and agree to float32
    rounding as they land and rest. Either way the compiled batch step then holds no loop without a
    known trip count (the while_loop's predicate is what a GPU reads back to the host)."""
    import re

    out, loops = {}, {}
    for loop in ("while", "fixed"):
        env = envs.make("flock", 4, "RPM", obs="kin", landmarks=landmarks, solver_loop=loop)
        s = jax.vmap(env.reset)(jax.random.split(KEY, 4))
        if landmarks:  # random motor commands: crashes
            act = jax.random.uniform(jax.random.PRNGKey(3), (40, 4, 4, 4), minval=-1.0, maxval=1.0)
        else:  # motors off: the drones fall and land (a crash would amplify the rounding)
            act = -jnp.ones((48, 4, 4, 4))

        def body(s, a, env=env):
            s = env.step_batch(s, a)
            return s, (s.drones.pos, s.contact)

        run = jax.jit(lambda s, a, body=body: jax.lax.scan(body, s, a)[1]).lower(s, act).compile()
        out[loop] = [np.asarray(x) for x in run(s, act)]
        # The scan over steps has a known trip count; only the Newton loop can lack one.
        whiles = [ln for ln in run.as_text().splitlines() if re.search(r"= .*? while\(", ln)]
        loops[loop] = sum("known_trip_count" not in ln for ln in whiles)
    assert out["while"][1].mean() > 0.05  # drones were on the ground in a good share of the steps
    np.testing.assert_array_equal(out["fixed"][1], out["while"][1])
    if landmarks:
        np.testing.assert_array_equal(out["fixed"][0], out["while"][0])
    else:
        np.testing.assert_allclose(out["fixed"][0], out["while"][0], atol=1e-6)
    assert loops == {"while": 1, "fixed": 0}
    with pytest.raises(ValueError, match="solver_loop='fixed'.*contact_solve='blocks'"):
        envs.make("flock", 4, "RPM", obs="kin", solver_loop="fixed", contact_solve="mjx")


def _touching_states(env, num_envs=8):
    """Vision-scene states where every kind of contact pair touches: the landmarks sink 1.5 cm into
    the ground, drone 0 sits in the sphere landmark, drone 1 on the cube, drone 2 lies tilted on
    the ground and drone 3 overlaps it; each env jitters the poses and draws random velocities."""
    from envs.maqc import rotation as rot

    s = jax.vmap(env.reset)(jax.random.split(KEY, num_envs))
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(11), 3)
    qpos = s.data.qpos.reshape(num_envs, -1, 7)  # 8 free bodies: pos, quat (w x y z)
    qpos = qpos.at[:, 4:, 2].set(0.015)
    lm = qpos[:, 4:, :3]
    drone_pos = jnp.stack([lm[:, 0] + jnp.array([0.03, 0.0, 0.04]), lm[:, 1] + jnp.array([0.0, 0.02, 0.07]),
                           jnp.broadcast_to(jnp.array([0.5, 0.5, 0.01]), (num_envs, 3)),
                           jnp.broadcast_to(jnp.array([0.6, 0.5, 0.04]), (num_envs, 3))], axis=1)
    drone_pos = drone_pos + jax.random.uniform(k1, drone_pos.shape, minval=-0.005, maxval=0.005)
    xyzw = rot.quat_from_euler(0.3 * jax.random.normal(k2, (num_envs, 4, 3)))
    qpos = qpos.at[:, :4, :3].set(drone_pos).at[:, :4, 3:].set(xyzw[..., jnp.array([3, 0, 1, 2])])
    qvel = 0.5 * jax.random.normal(k3, s.data.qvel.shape)
    return s.data.replace(qpos=qpos.reshape(num_envs, -1), qvel=qvel)


# slow: MJX's make_constraint and the plan's rows, two programs of their own (120 s cold)
@pytest.mark.slow
def test_contact_constraint_equals_mjx_make_constraint(vision_physics):
    """The block plan's contact rows (bodies known statically) equal MJX's make_constraint on
    states where drone-ground, drone-drone, drone-landmark and landmark-ground contacts are all
    active; and the block forward pass gives mjx.forward's accelerations there."""
    from mujoco.mjx._src import collision_driver, constraint, smooth

    from envs.maqc import contact_solver

    env, forward_mjx, forward_blocks = vision_physics
    m, plan = env.mjx_model, env.block_plan
    assert plan.contact_bodies is not None and len(plan.contact_bodies) == 41

    def collided(d):
        return collision_driver.collision(m, smooth.crb(m, smooth.com_pos(m, smooth.kinematics(m, d))))

    data = _touching_states(env, FORWARD_ENVS)
    ref = jax.jit(jax.vmap(_highest(lambda d: constraint.make_constraint(m, collided(d))._impl)))(data)
    new = jax.jit(jax.vmap(_highest(lambda d: contact_solver.contact_constraint(m, collided(d), plan)._impl)))(data)
    touching = np.asarray(ref.efc_J).reshape(FORWARD_ENVS, 41, 4, 48).any(axis=(2, 3)).any(0)  # [contacts]
    pairs = {tuple(sorted("ground" if b == 0 else "drone" if b <= 4 else "landmark" for b in pair))
             for pair, t in zip(plan.contact_bodies, touching) if t}
    assert pairs == {("drone", "ground"), ("drone", "drone"), ("drone", "landmark"), ("ground", "landmark")}, pairs
    for name in ("efc_J", "efc_D", "efc_aref", "efc_pos", "efc_margin", "efc_frictionloss"):
        x, y = np.asarray(getattr(ref, name)), np.asarray(getattr(new, name))
        np.testing.assert_allclose(y, x, rtol=1e-6, atol=1e-6 * max(np.abs(x).max(), 1e-30), err_msg=name)

    a, b = forward_mjx(data), forward_blocks(data)
    for name in ("qacc", "qfrc_constraint"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(y, x, atol=2e-5 * np.abs(x).max(), err_msg=name)


def test_block_plan_only_where_it_holds():
    """No plan (mjx.forward is used) with contact_solve='mjx', without landmarks, or if two
    landmarks could touch (their blocks would couple); a plan by default with landmarks."""
    from envs.maqc import contact_solver

    assert envs.make("flock", 4, "PID", obs="kin", contact_solve="blocks").block_plan is None
    assert envs.make("flock", 4, "PID", obs="kin", landmarks=True).block_plan is not None
    assert envs.make("flock", 4, "PID", obs="kin", landmarks=True, contact_solve="mjx").block_plan is None
    env = envs.make("flock", 2, "PID", obs="kin", landmarks=True, contact_solve="blocks")
    assert contact_solver.plan_for(env.mj_model, 2) == env.block_plan != None  # noqa: E711
    # one contact per candidate pair; 3 points per drone cylinder on the floor, 4 for the cube (body 4)
    points = collections.Counter(env.block_plan.contact_bodies)
    assert points == {**{pair: 1 for pair in points}, (0, 1): 3, (0, 2): 3, (0, 4): 4} and len(points) == 15
    env.mj_model.geom_condim[0] = 4  # floor contacts with torsional friction: MJX builds the rows
    plan = contact_solver.plan_for(env.mj_model, 2)
    assert plan is not None and plan.contact_bodies is None
    env.mj_model.geom_condim[0] = 3
    env.mj_model.geom("cube_small").conaffinity = 6  # now the cube meets the other landmarks
    assert contact_solver.plan_for(env.mj_model, 2) is None
    with pytest.raises(ValueError, match="hub_solve='lapack' is not valid.*'blocked'"):
        contact_solver.BlockPlan(hub=12, num_leaves=4, hub_solve="lapack")
    with pytest.raises(ValueError, match="contact_solve='dense'.*'blocks'"):
        envs.make("flock", 2, "PID", contact_solve="dense")
