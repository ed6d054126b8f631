"""Sleeping landmarks (``sleeping_landmarks``, envs/maqc/sleep.py), against the always-awake solve:
drones in free flight follow the same trajectories to the bit while the landmarks sleep, the
landmarks fall asleep on the step the rule names and stay frozen, a drone flying into a landmark
wakes it before the first contact and pushes it as in the always-awake solve, and the batched
step gives ``vmap(step)`` in free flight, whichever branch its envs make it take. Each with MJX's
contacts and with the closed-form ones (``backend="jax_contacts"``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.maqc import contacts, dynamics, sleep

A = 4
T = 40  # steps of every rollout (one compiled rollout per env); RPM layer: action 0 is hover


def _landmark_q(data):
    """(pose [L, 7], velocity [L, 6]) of the landmarks: MJX's free joints (qpos, qvel), or the
    closed-form backend's centres of mass (pos, quat; vel, body-frame spin)."""
    if isinstance(data, contacts.Landmarks):
        return (jnp.concatenate([data.pos, data.quat], -1), jnp.concatenate([data.vel, data.ang_vel_b], -1))
    return data.qpos[7 * A :].reshape(-1, 7), data.qvel[6 * A :].reshape(-1, 6)


def _with_drones(state, drones):
    """``state`` with ``drones``, written into MJX's data too (the closed form keeps no copy)."""
    if isinstance(state.data, contacts.Landmarks):
        return state.replace(drones=drones)
    qpos, qvel = dynamics.drones_to_qpos_qvel(drones, state.data.qpos, state.data.qvel)
    return state.replace(drones=drones, data=state.data.replace(qpos=qpos, qvel=qvel))


class _Env:
    """An env and its one compiled rollout: (final state, (drone pos, landmark pose, landmark
    velocity, contact flags, asleep before each step))."""

    def __init__(self, sleeping, backend):
        self.env = envs.make("flock", A, "RPM", obs="kin", landmarks=True, sleeping_landmarks=sleeping,
                             backend=backend)

        def body(s, a):
            before = self.env._asleep(s) if s.sleep is not None else jnp.zeros((), bool)
            s = self.env.step(s, a)
            return s, (s.drones.pos, *_landmark_q(s.data), s.contact, before)

        self.rollout = jax.jit(lambda s, acts: jax.lax.scan(body, s, acts))


# MJX's contacts with sleeping landmarks are slow (50-90 s cold for the module's three tests); the
# training default, the closed form with them, is fast
@pytest.fixture(scope="module", params=[pytest.param("mjx", marks=pytest.mark.slow), "jax_contacts"])
def pair(request):
    return _Env(False, request.param), _Env(True, request.param)


def _rollout(e, state, actions):
    return e.rollout(state, actions)


def _settled(e):
    """The sleeping env after T hovering steps: its landmarks asleep."""
    return _rollout(e, e.env.reset(jax.random.PRNGKey(0)), jnp.zeros((T, A, 4)))[0]


def test_landmarks_sleep_on_the_step_the_rule_names_and_drones_keep_their_trajectories(pair):
    awake, sleepy = pair
    climb = jnp.full((T, A, 4), 0.3)  # every drone climbs, far from the landmarks (1 m away)
    _, (pos0, lq0, lv0, _, _) = _rollout(awake, awake.env.reset(jax.random.PRNGKey(0)), climb)
    _, (pos1, lq1, _, _, asleep) = _rollout(sleepy, sleepy.env.reset(jax.random.PRNGKey(0)), climb)
    np.testing.assert_array_equal(np.asarray(pos1), np.asarray(pos0))  # to the bit: no drone contact rows
    # the rule, read off the always-awake run: REST_STEPS steps in a row below both thresholds
    lv0 = np.asarray(lv0)
    rest = (np.abs(lv0[..., :3]).max((1, 2)) < sleep.REST_SPEED) & (np.abs(lv0[..., 3:]).max((1, 2)) < sleep.REST_SPIN)
    first = next(t for t in range(sleep.REST_STEPS - 1, T) if rest[t - sleep.REST_STEPS + 1 : t + 1].all())
    asleep = np.asarray(asleep)
    assert not asleep[: first + 1].any() and asleep[first + 1 :].all()  # from the step after the 12th at rest
    lq1 = np.asarray(lq1)
    assert (lq1[first + 1 :] == lq1[first]).all()  # frozen
    assert np.abs(lq1[first] - np.asarray(lq0)[first]).max() == 0  # asleep from where the awake solve had them
    assert 10 < first < T - 5  # they spawn in the air, fall and settle


@pytest.mark.slow  # 50-100 s on the 2-core CPU: the fast suite keeps under 25 minutes
def test_a_drone_flying_at_a_landmark_wakes_it_before_contact(pair):
    awake, sleepy = pair
    s1 = _settled(sleepy)
    assert bool(sleepy.env._asleep(s1))
    # drone 0 sent at landmark 0 (the sphere at x = 1 m resting on the ground), 1.5 m/s, low
    d = s1.drones
    d = d.replace(pos=d.pos.at[0].set(jnp.array([0.6, 0.0, 0.06])), vel=d.vel.at[0].set(jnp.array([1.5, 0.0, 0.0])))
    s1 = _with_drones(s1, d)
    s0 = s1.replace(sleep=None)  # the same state in the always-awake env
    push = jnp.zeros((T, A, 4)).at[:, 0].set(0.5)  # drone 0 a little above hover
    _, (pos0, lq0, _, hit0, _) = _rollout(awake, s0, push)
    _, (pos1, lq1, _, hit1, asleep) = _rollout(sleepy, s1, push)
    hit0, asleep = np.asarray(hit0)[:, 0], np.asarray(asleep)
    assert hit0.any(), "drone 0 never touched the landmark: the test's geometry is off"
    first_hit = int(np.argmax(hit0))
    assert asleep[0] and not asleep[first_hit]  # asleep at first, awake on the step of contact
    woke = int(np.argmin(asleep))
    np.testing.assert_array_equal(np.asarray(pos1)[:woke], np.asarray(pos0)[:woke])  # free flight until it woke
    hit1 = np.asarray(hit1)[:, 0]
    assert hit1[first_hit] and not hit1[:first_hit].any()  # the same first contact
    lq0, lq1 = np.asarray(lq0), np.asarray(lq1)
    assert np.abs(lq0[-1, 0, :3] - lq0[0, 0, :3]).max() > 0.05  # the landmark is pushed ...
    # ... the same way. The frozen landmark starts the push at rest where the awake one still
    # creeps (below REST_SPEED): MJX's converged solve keeps both within 1e-4; the closed form's
    # two Newton iterations at the drone-landmark-ground contact carry that difference into the
    # bounce (measured at 2026-12-21's tree: landmark 2e-4 of 8.4 cm, drone 1.3 cm of 0.8 m,
    # one contact flag of 40 one step early).
    mjx = sleepy.env.cfg.backend == "mjx"
    np.testing.assert_allclose(lq1[-1, 0, :3], lq0[-1, 0, :3], atol=1e-4 if mjx else 1e-3)
    np.testing.assert_allclose(np.asarray(pos1), np.asarray(pos0), atol=1e-4 if mjx else 3e-2)
    assert (hit1 == hit0).mean() >= (1.0 if mjx else 0.95)


@pytest.mark.slow  # 50-100 s on the 2-core CPU: the fast suite keeps under 25 minutes
@pytest.mark.parametrize("sub_batches", [False, True], ids=["whole-batch", "awake-sub-batch"])
def test_step_batch_takes_the_branch_of_its_envs_and_equals_vmap_step_in_free_flight(pair, sub_batches, monkeypatch):
    """``sub_batches``: sub-batches down to one env (``compact_contacts``), so that the mixed batch
    takes the branch that steps its awake env again in the full scene, alone."""
    _, e = pair
    sleepy = e.env
    if sub_batches:
        monkeypatch.setattr(contacts, "MIN_TOUCHING_BATCH", 1)
    s = _settled(e)
    near = _with_drones(s, s.drones.replace(pos=s.drones.pos.at[0].set(jnp.array([0.9, 0.0, 0.1]))))
    batches = {"all asleep": [s] * 4, "mixed": [s, near, s, s], "all awake": [s.replace(sleep=jnp.int32(0))] * 4}
    acts = jax.random.uniform(jax.random.PRNGKey(1), (4, A, 4), minval=-1, maxval=1)
    vmapped = jax.jit(jax.vmap(sleepy.step))
    batched = jax.jit(lambda b, a: sleepy.step_batch(b, a))  # traced here: after the monkeypatch
    for name, states in batches.items():
        b = jax.tree.map(lambda *x: jnp.stack(x), *states)
        assert int(jax.vmap(sleepy._asleep)(b).sum()) == {"all asleep": 4, "mixed": 3, "all awake": 0}[name]
        want, got = vmapped(b, acts), batched(b, acts)
        # the state that carries over, but for MJX's derived fields (forces, contacts, ...), which
        # the drones-only branch leaves stale in the full scene's data and nothing reads, and the
        # sleeping landmarks' Newton warm start (where a solve starts, not what it converges to)
        carried = lambda x: (x.replace(data=None), *_landmark_q(x.data))  # noqa: E731
        # A sub-batch of one rounds unlike a batch of four. MJX's converged solve keeps the awake
        # landmarks within 1e-5; the closed form's two Newton iterations on their resting rows
        # carry the rounding into them (measured: 6.4e-4 m/s of a resting landmark's vertical
        # velocity, 2.7e-6 m of its height), as they do the drones' bounce
        # (tests/test_contacts.py); that the awake env took the full scene is asserted below
        atol = 1e-6 if not (sub_batches and name == "mixed") else 1e-5 if sleepy.cfg.backend == "mjx" else 2e-3
        for w, g in zip(jax.tree.leaves(carried(want)), jax.tree.leaves(carried(got))):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=0, atol=atol, err_msg=name)
        if name == "mixed":  # the awake env's landmarks moved in the full scene, the others held at rest
            lv = np.abs(np.asarray(jax.vmap(_landmark_q)(got.data)[1])).max((1, 2))
            assert lv[1] > 0 and (lv[[0, 2, 3]] == 0).all(), lv


@pytest.mark.parametrize("kwargs", [dict(obs="kin"), dict(landmarks=True, physics="DYN"),
                                    dict(landmarks=True, backend="jax")])
def test_sleeping_landmarks_need_landmarks_in_the_solve(kwargs):
    with pytest.raises(ValueError, match="sleeping_landmarks needs landmarks"):
        envs.make("flock", 2, "PID", sleeping_landmarks=True, **kwargs)
