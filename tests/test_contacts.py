"""backend='jax_contacts' (envs/maqc/contacts.py) against MJX on the same states: the closed-form
collisions against MJX's collision functions, the contact forces against MJX's converged Newton
solve, free flight against backend='jax', landing against backend='mjx'."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_env import _highest, _touching_states

import envs
from envs.maqc import contacts, scene
from envs.maqc import rotation as rot
from envs.maqc.constants import DRONE

KEY = jax.random.PRNGKey(0)
A = 4


def _bodies(env, data):
    """MJX data [E] -> (x [E, B, 3], mat [E, B, 3, 3], qvel [E, B, 6]) in contacts.py's
    coordinates: centre of mass and its velocity, body-frame angular velocity; row 0 the world."""
    e = data.qpos.shape[0]
    q = np.asarray(data.qpos).reshape(e, -1, 7)
    v = np.asarray(data.qvel).reshape(e, -1, 6)
    mat = np.asarray(rot.quat_to_mat(jnp.asarray(q[..., [4, 5, 6, 3]])))
    off = np.zeros(q.shape[1:2] + (3,))
    off[A:] = scene.LANDMARK_COM_OFFSET
    arm = np.einsum("ebij,bj->ebi", mat, off)
    x = q[..., :3] + arm
    lin = v[..., :3] + np.cross(np.einsum("ebij,ebj->ebi", mat, v[..., 3:]), arm)
    pad = lambda y: np.concatenate([np.zeros_like(y[:, :1]), y], 1)  # noqa: E731
    eye = np.broadcast_to(np.eye(3), (e, 1, 3, 3))
    return pad(x), np.concatenate([eye, mat], 1), pad(np.concatenate([lin, v[..., 3:]], -1))


def _still_landmarks(data):
    """The same states with the landmarks not spinning: there MJX's free joint (origin dofs) and
    contacts.py's centre-of-mass dofs give the same contact-point accelerations exactly (with
    spin they differ by the omega x (omega x r) term MuJoCo's J qacc leaves out)."""
    e = data.qvel.shape[0]
    qvel = data.qvel.reshape(e, -1, 6).at[:, A:, 3:].set(0.0).reshape(e, -1)
    return data.replace(qvel=qvel)


def test_closed_form_collisions_equal_mjx():
    """Every touching contact (dist < 0) of MJX's collision functions is found, per body pair, at
    the same distance, point and normal, on states where every kind of pair touches."""
    from mujoco.mjx._src import collision_driver, smooth

    env = envs.make("flock", A, "PID", obs="kin", landmarks=True)
    m = env.mjx_model
    lay = contacts.layout(A, DRONE, landmarks=True)
    data = _touching_states(env)
    ref = jax.jit(jax.vmap(_highest(lambda d: collision_driver.collision(
        m, smooth.crb(m, smooth.com_pos(m, smooth.kinematics(m, d))))._impl.contact)))(data)
    x, mat, _ = _bodies(env, data)
    dist, point, frame = jax.jit(jax.vmap(_highest(lambda x, r: contacts.collide(lay, DRONE, x, r))))(x, mat)
    body = np.asarray(env.mj_model.geom_bodyid)
    kinds = set()
    for e in range(data.qpos.shape[0]):
        mine = {}
        for c in np.flatnonzero(np.asarray(dist[e]) < 0):
            mine.setdefault((lay.b1[c], lay.b2[c]), []).append(c)
        theirs = {}
        for c in np.flatnonzero(np.asarray(ref.dist[e]) < 0):
            theirs.setdefault((body[ref.geom1[e, c]], body[ref.geom2[e, c]]), []).append(c)
        assert mine.keys() == theirs.keys()
        for pair, idx in theirs.items():
            kinds.add(tuple(sorted("ground" if b == 0 else "drone" if b <= A else "landmark" for b in pair)))
            assert len(mine[pair]) == len(idx), pair
            for c in idx:  # the nearest of ours to each of theirs
                k = min(mine[pair], key=lambda k: np.abs(np.asarray(point[e, k]) - np.asarray(ref.pos[e, c])).sum())
                np.testing.assert_allclose(dist[e, k], ref.dist[e, c], atol=2e-6, err_msg=str(pair))
                np.testing.assert_allclose(point[e, k], ref.pos[e, c], atol=2e-6, err_msg=str(pair))
                np.testing.assert_allclose(frame[e, k, 0], ref.frame[e, c, 0], atol=2e-6, err_msg=str(pair))
                np.testing.assert_allclose(np.abs(frame[e, k, 1:] @ ref.frame[e, c, 1:].T), np.eye(2), atol=2e-6)
    assert kinds == {("drone", "ground"), ("drone", "drone"), ("drone", "landmark"), ("ground", "landmark")}


def test_contact_forces_equal_mjx_converged_solve():
    """The world force and the torque about the centre of mass of every body equal those of
    MJX's Newton solve run to convergence, on the same states (every pair kind touching)."""
    from mujoco import mjx

    env = envs.make("flock", A, "PID", obs="kin", landmarks=True, solver_iterations=60, ls_iterations=30,
                    contact_solve="mjx")
    env.mj_model.opt.tolerance = 1e-12
    m = mjx.put_model(env.mj_model, impl="jax")
    data = _still_landmarks(_touching_states(env))
    ref = jax.jit(jax.vmap(_highest(lambda d: mjx.forward(m, d))))(data)
    lay = contacts.layout(A, DRONE, landmarks=True)
    x, mat, qvel = _bodies(env, data)
    e = x.shape[0]
    acc0 = np.zeros_like(qvel)
    acc0[:, 1 : 1 + A] = np.asarray(ref.qacc_smooth).reshape(e, -1, 6)[:, :A]  # the drones' dofs are MJX's
    acc0[:, 1 + A :, 2] = -DRONE.g

    def forces(x, mat, qvel, acc0):
        dist, point, frame = contacts.collide(lay, DRONE, x, mat)
        rw = contacts.rows(lay, x, mat, qvel, dist, point, frame)
        return contacts.solve(lay, rw, acc0, 8, 8)[1]

    mine = np.asarray(jax.jit(jax.vmap(_highest(forces)))(x, mat, qvel, acc0))[:, 1:]
    qf = np.asarray(ref.qfrc_constraint).reshape(e, -1, 6)
    arm = np.einsum("ebij,bj->ebi", mat[:, 1:], np.concatenate([np.zeros((A, 3)), scene.LANDMARK_COM_OFFSET]))
    ref_force = qf[..., :3]
    ref_torque = np.einsum("ebij,ebj->ebi", mat[:, 1:], qf[..., 3:]) - np.cross(arm, ref_force)  # about the CoM
    my_torque = np.einsum("ebij,ebj->ebi", mat[:, 1:], mine[..., 3:])
    assert np.abs(ref_force).max() > 1.0  # the contacts push
    np.testing.assert_allclose(mine[..., :3], ref_force, atol=2e-4 * np.abs(ref_force).max())
    np.testing.assert_allclose(my_torque, ref_torque, atol=2e-4 * np.abs(ref_torque).max())


def test_one_step_solves_an_isolated_pair_exactly(monkeypatch):
    """Two drones touching each other and nothing else: the block steps with the partner
    eliminated add up to Newton's step, so one iteration reaches the converged forces (the
    active rows do not change here); the plain diagonal blocks, each body taking the whole
    correction, do not."""
    lay = contacts.layout(2, DRONE, landmarks=False)
    rng = np.random.default_rng(3)
    x = np.array([[0, 0, 0], [0.0, 0.0, 1.0], [0.1, 0.03, 1.02]])
    mat = np.stack([np.eye(3)] + [np.asarray(rot.quat_to_mat(jnp.asarray(rot.quat_from_euler(jnp.asarray(r)))))
                                  for r in rng.normal(0, 0.5, (2, 3))])
    qvel = np.concatenate([np.zeros((1, 6)), rng.normal(0, 0.2, (2, 6))])
    acc0 = np.concatenate([np.zeros((1, 6)), rng.normal(0, 2.0, (2, 6))])
    qvel[1:, 0] += [0.5, -0.5]  # closing in on each other
    acc0[1:, 0] += [5.0, -5.0]

    def forces(its):
        dist, point, frame = contacts.collide(lay, DRONE, jnp.asarray(x), jnp.asarray(mat))
        assert int(jnp.sum(dist < 0)) == 1
        rw = contacts.rows(lay, jnp.asarray(x), jnp.asarray(mat), jnp.asarray(qvel), dist, point, frame)
        return np.asarray(contacts.solve(lay, rw, jnp.asarray(acc0), its, 8)[1])

    with jax.enable_x64(True):
        ref, one = forces(20), forces(1)
        assert np.abs(ref).max() > 0.1
        np.testing.assert_allclose(one, ref, atol=1e-9 * np.abs(ref).max())
        from envs.maqc.contact_solver import _small_cholesky_solve

        def plain(rw, lay, mass, weight, grad):
            return -_small_cholesky_solve(contacts._block_hessian(rw, lay, mass, weight), grad[..., None])[..., 0]

        monkeypatch.setattr(contacts, "_direction", plain)
        assert np.abs(forces(1) - ref).max() > 1e-3 * np.abs(ref).max()


def test_free_flight_equals_the_jax_backend_bit_for_bit():
    """Away from everything no contact row is active, so the step is backend='jax''s."""
    out = {}
    for backend in ("jax", "jax_contacts"):
        env = envs.make("flock", 3, "PID", obs="kin", backend=backend)
        s = env.reset(KEY)
        step = jax.jit(env.step)
        for t in range(30):
            s = step(s, jnp.full((3, 3), 0.5 if t < 20 else -0.2))
        out[backend] = s.drones
    assert float(out["jax"].pos[:, 2].min()) > 0.1  # never near the ground (contact at 0.0125)
    for a, b in zip(jax.tree.leaves(out["jax"]), jax.tree.leaves(out["jax_contacts"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_dyn_physics_ignores_the_contacts_as_with_the_other_backends():
    """DYN never calls stepSimulation: with backend='jax_contacts' its drones move as with
    backend='jax', bit for bit, also where the free flight of ``drone_steps`` would differ."""
    out = {}
    for backend in ("jax", "jax_contacts"):
        env = envs.make("flock", 3, "PID", obs="kin", backend=backend, physics="DYN")
        s = env.reset(KEY)
        step = jax.jit(env.step)
        for t in range(10):
            s = step(s, jnp.full((3, 3), 0.5 if t < 5 else -0.5))
        out[backend] = s.drones
    for a, b in zip(jax.tree.leaves(out["jax"]), jax.tree.leaves(out["jax_contacts"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_contact_free_branch_is_the_solve_of_no_active_row():
    """A batch of two envs: env 0's drones start on the ground (active rows), env 1 is the
    reset, whose drones hover and whose landmarks fall through the air for the first steps.
    The batch solves both; env 1 stepped alone has no active row and takes the contact-free
    branch. Its drones and landmarks are the same bit for bit, so skipping the solve changes
    nothing."""
    env = envs.make("flock", 3, "PID", obs="kin", landmarks=True, backend="jax_contacts")
    s = jax.vmap(env.reset)(jax.random.split(KEY, 2))
    low = s.drones.pos.at[0, :, 2].set(DRONE.collision_h / 2 - 1e-3)
    s = s.replace(drones=s.drones.replace(pos=low))
    alone = jax.tree.map(lambda x: x[1], s)
    batch, single = jax.jit(env.step_batch), jax.jit(env.step)
    for _ in range(3):
        s = batch(s, jnp.zeros((2, 3, 3)))
        alone = single(alone, jnp.zeros((3, 3)))
        assert np.asarray(s.contact[0]).all() and not np.asarray(s.contact[1]).any()
    assert float(alone.data.vel[:, 2].max()) < -0.1  # still falling, no ground contact yet
    for a, b in zip(jax.tree.leaves(jax.tree.map(lambda x: x[1], (s.drones, s.data))), jax.tree.leaves((alone.drones, alone.data))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_contact_free_test_is_taken_over_the_batch_and_an_outer_axis():
    """Under ``step_batch`` inside a named seeds ``vmap`` the contact-free test is reduced over
    both axes, so it stays a ``cond`` (a batched predicate would make it a select that runs the
    solve for every env)."""
    env = envs.make("flock", 2, "PID", obs="kin", backend="jax_contacts")
    s = jax.vmap(jax.vmap(env.reset))(jax.random.split(KEY, 6).reshape(2, 3, 2))

    def conds(fn):  # cond equations anywhere in the traced program (inside scans, branches)
        return sum(e.primitive.name == "cond" for e in _eqns(jax.make_jaxpr(fn)(s, jnp.zeros((2, 3, 2, 3))).jaxpr))

    named = jax.vmap(lambda st, a: env.step_batch(st, a, "seeds"), axis_name="seeds")
    unnamed = jax.vmap(env.step_batch)
    # drone_steps' test of the free flight's rows, and physics_step's in the steps redone one by one
    assert conds(named) == 2 and conds(unnamed) == 0


def _drone_step_cases(env):
    """Four envs of ``env`` (3 drones, no landmarks) for one env step: 0 the swarm in the air
    (no row active), 1 drone 0 falling onto the ground (its rows turn active on the second of
    the 5 physics steps), 2 drones 0 and 1 closing on each other (their spheres touch from the
    third), 3 the swarm resting on the ground."""
    s = jax.vmap(env.reset)(jax.random.split(KEY, 4))
    pos, vel = np.array(s.drones.pos), np.zeros((4, 3, 3), np.float32)
    pos[:, :, 2] += 0.3
    pos[1, 0, 2], vel[1, 0, 2] = DRONE.collision_h / 2 + 0.003, -0.8
    pos[2, 1] = pos[2, 0] + np.array([0.126, 0.0, 0.0])
    vel[2, 0, 0], vel[2, 1, 0] = 0.5, -0.5
    pos[3, :, 2] = DRONE.collision_h / 2 - 1e-4
    return s.drones.replace(pos=jnp.asarray(pos), vel=jnp.asarray(vel)), s.data


def test_drone_steps_are_the_step_by_step_solve():
    """``contacts.drone_steps`` (free flight tested once per env step, else the steps redone with
    the solve) gives what ``aggr_phy_steps`` calls of ``physics_step`` give, exactly: alone on
    each case, and in batches that are all in the air or mix the cases (named vmap axis)."""
    env = envs.make("flock", 3, "RPM", obs="kin", backend="jax_contacts")
    drones, data = _drone_step_cases(env)
    rpm = jnp.broadcast_to(jnp.asarray([1.02, 0.98, 1.01])[:, None] * DRONE.hover_rpm, (3, 4))
    lay, c, n = env._contacts, env.c, env.c.aggr_phy_steps

    def step_by_step(d, x, axes):
        d, _, hit = env._substeps(d, x, rpm, lambda d, x, r: env.physics_step(d, x, r, axes))
        return d, hit

    def once(d, axes):
        return contacts.drone_steps(lay, c, d, rpm, "PYB", env.cfg.solver_iterations, env.cfg.ls_iterations, n, axes)

    want = [jax.jit(lambda d, x: step_by_step(d, x, ()))(*jax.tree.map(lambda y: y[e], (drones, data)))
            for e in range(4)]
    got = [jax.jit(lambda d: once(d, ()))(jax.tree.map(lambda y: y[e], drones)) for e in range(4)]
    assert [bool(np.asarray(w[1]).any()) for w in want] == [False, True, True, True]
    for w, g in zip(want, got):
        for a, b in zip(jax.tree.leaves(w), jax.tree.leaves(g)):
            np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    for envs_ in ([0, 0], [0, 1, 2, 3], [0, 2]):
        i = np.asarray(envs_)
        d, x = jax.tree.map(lambda y: y[i], (drones, data))
        w = jax.jit(jax.vmap(lambda d, x: step_by_step(d, x, ("b",)), axis_name="b"))(d, x)
        g = jax.jit(jax.vmap(lambda d: once(d, ("b",)), axis_name="b"))(d)
        for a, b in zip(jax.tree.leaves(w), jax.tree.leaves(g)):
            np.testing.assert_array_equal(np.asarray(b), np.asarray(a))


def test_drone_steps_solve_only_the_touching_envs_under_batch_axis():
    """With ``batch_axis`` the envs that touch something are solved in a sub-batch and the others
    keep their free flight: the non-touching envs' results are the free flight's, bit for bit,
    and the touching envs' are the whole-batch solve's of the same sub-batch (the padded
    gather's), bit for bit; an outer named axis takes the largest sub-batch of its members; a
    batch with more touching envs than the largest sub-batch solves the whole batch."""
    env = envs.make("flock", 3, "RPM", obs="kin", backend="jax_contacts")
    drones, _ = _drone_step_cases(env)
    rpm = jnp.broadcast_to(jnp.asarray([1.02, 0.98, 1.01])[:, None] * DRONE.hover_rpm, (3, 4))
    lay, c, n = env._contacts, env.c, env.c.aggr_phy_steps
    assert contacts.touching_batches(16, smallest=1) == (1, 4, 16) and contacts.touching_batches(20) == (20,)
    assert contacts.touching_batches(32768) == (128, 512, 2048, 8192, 32768)
    # the env option sub_batch_ratio spaces the sizes
    assert contacts.touching_batches(1000, 2) == (125, 250, 500, 1000)
    assert contacts.touching_batches(1024, 2, 64) == (64, 128, 256, 512, 1024)
    with pytest.raises(ValueError, match="sub_batch_ratio must be an integer >= 2, got 1"):
        contacts.touching_batches(1024, 1)  # would never shrink: refused by name

    def once(d, axes, batch_axis=None):
        return contacts.drone_steps(lay, c, d, rpm, "PYB", env.cfg.solver_iterations, env.cfg.ls_iterations, n,
                                    axes, batch_axis, smallest_batch=1)

    compact = jax.jit(jax.vmap(lambda d: once(d, ("b",), "b"), axis_name="b"))
    whole = jax.jit(jax.vmap(lambda d: once(d, ("b",)), axis_name="b"))
    free = jax.jit(jax.vmap(lambda d: once(d, ())))  # each env alone: no env here touches
    pick = lambda tree, i: jax.tree.map(lambda y: y[np.asarray(i)], tree)  # noqa: E731

    def equal(got, want):
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    cases = np.zeros(16, int)
    cases[[2, 8, 15]] = [1, 2, 3]  # three touching envs: the sub-batch of 4, padded with env 15
    got = compact(pick(drones, cases))
    air = [i for i in range(16) if cases[i] == 0]
    equal(pick(got, air), free(pick(drones, cases[air])))
    equal(pick(got, [2, 8, 15]), pick(whole(pick(drones, cases[[2, 8, 15, 15]])), [0, 1, 2]))
    assert np.asarray(got[1])[[2, 8, 15]].any(axis=1).all() and not np.asarray(got[1])[air].any()

    one = np.zeros(16, int)
    one[5] = 1  # one touching env: the sub-batch of 1
    equal(pick(compact(pick(drones, one)), [5]), whole(pick(drones, one[[5]])))
    many = np.asarray([1, 2, 3, 0, 1] + [0] * 11)  # four touching: the sub-batch of 4
    equal(pick(compact(pick(drones, many)), [0, 1, 2, 4]), whole(pick(drones, many[[0, 1, 2, 4]])))
    most = np.asarray([1, 2, 3, 1, 2] + [0] * 11)  # five touching: the whole batch
    equal(compact(pick(drones, most)), whole(pick(drones, most)))

    # Under an outer named axis the sub-batch is the largest its members need, so the choice stays
    # a branch (a switch of the free flight, the sub-batches of 1 and 4 and the whole batch), not a
    # select that runs them all; each seed then agrees with its own compaction up to the solve's
    # sensitivity to a batch's rounding (a drone bouncing off another: up to 4e-3 m/s).
    seeds = np.stack([one, cases])
    nested = jax.vmap(jax.vmap(lambda d: once(d, ("b", "s"), "b"), axis_name="b"), axis_name="s")
    branches = [len(e.params["branches"]) for e in _eqns(jax.make_jaxpr(nested)(pick(drones, seeds)).jaxpr)
                if e.primitive.name == "cond"]
    assert 4 in branches, branches
    got = jax.jit(nested)(pick(drones, seeds))
    for s_, case in enumerate((one, cases)):
        for a, b in zip(jax.tree.leaves(jax.tree.map(lambda y: y[s_], got)), jax.tree.leaves(compact(pick(drones, case)))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=5e-3)


def _eqns(jaxpr):
    """Every equation of ``jaxpr``, inside scans and branches too."""
    for eqn in jaxpr.eqns:
        yield eqn
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else (p,):
                if hasattr(sub, "jaxpr"):
                    yield from _eqns(sub.jaxpr)


def test_the_env_option_sub_batch_ratio_spaces_step_batch_s_sub_batches():
    """``sub_batch_ratio`` reaches ``step_batch``: at E = 256 the touching envs' switch has a branch
    for none touching and one per size of ``touching_batches(256, r)``: 64 and 256 with r = 4,
    64, 128 and 256 with r = 2 (traced only, nothing compiles)."""
    for r, sizes in ((4, (64, 256)), (2, (64, 128, 256))):
        env = envs.make("flock", 3, "PID", obs="kin", backend="jax_contacts", sub_batch_ratio=r)
        s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 256))
        jaxpr = jax.make_jaxpr(env.step_batch)(s, jnp.zeros((256, 3, env.action_size))).jaxpr
        assert max(len(e.params["branches"]) for e in _eqns(jaxpr) if e.primitive.name == "cond") == 1 + len(sizes)


def test_landing_and_resting_landmarks_agree_with_mjx():
    """Motors off from the reset: drones fall 0.1 m and land, the landmarks drop onto the ground
    and settle; after 1 s the poses agree with a converged MJX solve, the drones rest at their
    half-height and touch the ground, and the contact flags agree with MJX's on more than 95 % of
    the steps. The closed form runs its default iterations; MJX runs 8, because its default 2 are
    at the edge of convergence at this touchdown (1.4 m/s): on some CPUs (XLA's AVX-512 code)
    they bounce the drones and tip them over (``bench/landing_iterations.py``, docs/physics.md)."""
    out = {}
    for backend, extra in (("mjx", dict(solver_iterations=8)), ("jax_contacts", {})):
        env = envs.make("flock", A, "RPM", obs="kin", landmarks=True, backend=backend, **extra)
        s = env.reset(KEY)
        step = jax.jit(env.step)
        flags = []
        for _ in range(48):
            s = step(s, -jnp.ones((A, 4)))
            flags.append(np.asarray(s.contact))
        out[backend] = (np.asarray(s.drones.pos), np.asarray(env.landmark_poses(s)[0]), np.array(flags))
    (p_ref, l_ref, f_ref), (p, lm, f) = out["mjx"], out["jax_contacts"]
    np.testing.assert_allclose(p, p_ref, atol=1e-4)
    np.testing.assert_allclose(p[:, 2], DRONE.collision_h / 2, atol=2e-4)
    np.testing.assert_allclose(lm, l_ref, atol=1e-4)
    assert (f == f_ref).mean() > 0.95 and f[-1].all()


def test_jax_contacts_refuses_the_cylinder_proxy():
    with pytest.raises(ValueError, match="jax_contacts.*drone_collision"):
        envs.make("flock", 2, "PID", obs="kin", backend="jax_contacts", drone_collision="cylinder")
