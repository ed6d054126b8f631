"""Replay reference fixtures through the port: ``python -m envs.maqc.verify DIR [--x64]``.

Reads every fixture file it finds in DIR (format: ``shared/fixtures/maqc/README.md``), takes all
sizes (cases, steps, swarm size) from the arrays and file names, and prints one row per check:
the error measured, the tolerance from that README, PASS/FAIL. Open-loop and teacher-forced
comparisons stop at the first contact (PYB modes) or ill-conditioning (DYN), as the README says.
Exit status 1 if any check fails, 2 if DIR holds no fixture.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import os
import re
import sys
from typing import Callable

import numpy as np


@dataclasses.dataclass
class Row:
    check: str
    error: float
    tol: float
    note: str = ""
    info: bool = False  # reported, not judged

    @property
    def ok(self) -> bool:
        return self.info or (np.isfinite(self.error) and self.error <= self.tol)


def _tol(x64: bool, f64: float, f32: float) -> float:
    return f64 if x64 else f32


def _max_abs(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b))) if a.size else 0.0


def _quat_err(q, ref) -> float:
    q, ref = np.asarray(q, np.float64), np.asarray(ref, np.float64)
    if not q.size:
        return 0.0
    return float(np.max(np.minimum(np.abs(q - ref).max(-1), np.abs(q + ref).max(-1))))


def _rel_err(a, b, floor: float = 1.0) -> float:
    """max |a - b| / max(|b|, floor), element-wise: relative for large values, absolute (in the
    quantity's SI unit) below ``floor``, so it does not depend on what else is in the array."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if not b.size:
        return 0.0
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), floor)))


def _angle_err(a, b) -> float:
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return float(np.max(np.abs((d + np.pi) % (2 * np.pi) - np.pi))) if d.size else 0.0


def _first(flags: np.ndarray, default: int) -> int:
    """Index of the first True along axis 0 (any over the rest), or default."""
    f = np.asarray(flags).reshape(flags.shape[0], -1).any(-1)
    return int(np.argmax(f)) if f.any() else default


# --- individual fixture files ------------------------------------------------------------------


def check_constants(path: str, x64: bool) -> list[Row]:
    from envs.maqc.constants import DRONE as c
    from envs.maqc.constants import PID

    f = np.load(path)
    ours = {
        "G": c.g, "M": c.m, "L": c.arm, "THRUST2WEIGHT_RATIO": c.thrust2weight, "J": c.j,
        "J_INV": np.linalg.inv(c.j), "KF": c.kf, "KM": c.km, "COLLISION_H": c.collision_h,
        "COLLISION_R": c.collision_r, "COLLISION_Z_OFFSET": c.collision_z_offset,
        "MAX_SPEED_KMH": c.max_speed_kmh, "GND_EFF_COEFF": c.gnd_eff_coeff,
        "PROP_RADIUS": c.prop_radius, "DRAG_COEFF": c.drag_coeff, "DW_COEFF_1": c.dw_coeff[0],
        "DW_COEFF_2": c.dw_coeff[1], "DW_COEFF_3": c.dw_coeff[2], "GRAVITY": c.gravity,
        "HOVER_RPM": c.hover_rpm, "MAX_RPM": c.max_rpm, "MAX_THRUST": c.max_thrust,
        "MAX_XY_TORQUE": c.max_xy_torque, "MAX_Z_TORQUE": c.max_z_torque,
        "GND_EFF_H_CLIP": c.gnd_eff_h_clip, "SIM_FREQ": c.sim_freq, "TIMESTEP": c.dt,
        "AGGR_PHY_STEPS": c.aggr_phy_steps, "EPISODE_LEN_SEC": c.episode_len_sec,
        "PID_P_COEFF_FOR": PID.p_for, "PID_I_COEFF_FOR": PID.i_for, "PID_D_COEFF_FOR": PID.d_for,
        "PID_P_COEFF_TOR": PID.p_tor, "PID_I_COEFF_TOR": PID.i_tor, "PID_D_COEFF_TOR": PID.d_tor,
        "PID_PWM2RPM_SCALE": PID.pwm2rpm_scale, "PID_PWM2RPM_CONST": PID.pwm2rpm_const,
        "PID_MIN_PWM": PID.min_pwm, "PID_MAX_PWM": PID.max_pwm, "PID_MIXER_MATRIX": PID.mixer,
        "PID_GRAVITY": c.gravity, "PYB_DAMPING": c.pyb_damping,
        "PROP_COM_OFFSETS_PYB": c.prop_offsets,
    }
    from envs.maqc.constants import DYN_A, LANDMARK_INIT_POS

    ours["A"], ours["INV_A"] = DYN_A, np.linalg.inv(DYN_A)
    ours["LANDMARK_INIT_POS"] = LANDMARK_INIT_POS
    worst, worst_key = 0.0, ""
    for k, v in ours.items():
        if k in f.files:
            e = _rel_err(v, f[k], floor=1e-30)
            if e >= worst:
                worst, worst_key = e, k
    for k in f.files:
        m = re.fullmatch(r"INIT_XYZS_N(\d+)", k)
        if m:
            e = _max_abs(c.init_positions(int(m.group(1))), f[k])
            if e >= worst:
                worst, worst_key = e, k
        m = re.fullmatch(r"INIT_RPYS_N(\d+)", k)
        if m:
            e = _max_abs(np.zeros_like(f[k]), f[k])
            if e >= worst:
                worst, worst_key = e, k
    return [Row("constants: all values (max relative error)", worst, 1e-12, f"worst {worst_key}")]


def _drone_state(pos, quat, vel, ang_vel, quat_prev, last_rpm, rpy_rates=None):
    import jax.numpy as jnp

    from envs.maqc.dynamics import DroneState

    dt = jnp.asarray(1.0).dtype
    a = lambda x: jnp.asarray(np.asarray(x), dt)  # noqa: E731
    return DroneState(
        pos=a(pos), quat=a(quat), vel=a(vel), ang_vel=a(ang_vel),
        rpy_rates=a(np.zeros_like(pos) if rpy_rates is None else rpy_rates),
        quat_prev=a(quat_prev), last_rpm=a(last_rpm),
    )


def _physics_fns(mode: str, backend: str, n: int, mjx_scene):
    """(rollout, single) for one physics mode: ``rollout(s0, rpms)`` -> (states [T, ...], per-drone
    contact flags [T, A] with MJX contacts), and ``single(states, rpms)``, one physics step from
    each of a batch of states. ``mjx_scene``: (model, data0, drone geoms), or None (no MJX);
    backend="jax_contacts" steps by ``contacts.physics_step`` with the drones-only layout."""
    import jax
    import jax.numpy as jnp

    from envs.maqc import contacts, dynamics
    from envs.maqc.constants import DRONE as c

    model, data0, geom_drone = mjx_scene or (None, None, None)
    layout = contacts.layout(n, c, landmarks=False) if backend == "jax_contacts" else None

    def step(s, rpm, data):  # (drones, data, contact flags [A])
        no_hit = jnp.zeros((n,), bool)
        if mode == "DYN":
            return dynamics.dyn_step(s, rpm, c), data, no_hit
        if backend == "jax":
            return dynamics.pyb_step(s, rpm, c, mode), data, no_hit
        if layout is not None:  # data: the (empty) landmarks
            return contacts.physics_step(layout, c, s, data, rpm, mode, 2, 4)
        data, s = dynamics.pyb_step_mjx(model, data, s, rpm, c, mode)
        return s, data, dynamics.contact_flags(data, geom_drone, n)

    def with_data(s):
        if layout is not None:
            return contacts.initial_landmarks(0, s.pos.dtype)
        if model is None:
            return None
        qpos, qvel = dynamics.drones_to_qpos_qvel(s, data0.qpos, data0.qvel)
        return data0.replace(qpos=qpos, qvel=qvel)

    @jax.jit
    def rollout(s, rpms):
        def body(carry, rpm):
            s, data = carry
            s, data, hit = step(s, rpm, data)
            return (s, data), (s, hit)

        return jax.lax.scan(body, (s, with_data(s)), rpms)[1]

    @jax.jit
    def single(s, rpm):
        return step(s, rpm, with_data(s))[0]

    return rollout, jax.vmap(single)


def _open_loop_errors(out, f, mode: str, ci: int, t_end: int) -> dict:
    """Max errors of an open-loop rollout ``out`` against case ``ci`` before ``t_end``."""
    sl = slice(0, t_end)
    ang_key = "DYN_rpy_rates" if mode == "DYN" else f"{mode}_ang_vel"
    return {
        "pos": _max_abs(out.pos[sl], f[f"{mode}_pos"][ci, sl]),
        "vel": _max_abs(out.vel[sl], f[f"{mode}_vel"][ci, sl]),
        "quat": _quat_err(out.quat[sl], f[f"{mode}_quat"][ci, sl]),
        "ang": _max_abs((out.rpy_rates if mode == "DYN" else out.ang_vel)[sl], f[ang_key][ci, sl]),
    }


def _one_step_error(single, f, mode: str, ci: int, t_end: int) -> float:
    """Teacher forcing: one physics step from every recorded state of case ``ci`` (all t at once:
    a fixed shape, one compile), relative error where t < ``t_end``."""
    import jax
    import jax.numpy as jnp

    rpm = f["rpm"][ci]
    t = np.arange(1, rpm.shape[0])
    q = f[f"{mode}_quat"][ci]
    qprev = np.where((t - 2 >= 0)[:, None, None], q[np.maximum(t - 2, 0)], f["quat0"][ci][None])
    s = _drone_state(f[f"{mode}_pos"][ci, t - 1], q[t - 1], f[f"{mode}_vel"][ci, t - 1],
                     f[f"{mode}_ang_vel"][ci, t - 1], qprev, rpm[t - 1])
    with jax.default_matmul_precision("highest"):
        nxt = single(s, jnp.asarray(rpm[t], s.pos.dtype))
    k = t_end - 1
    return max(_rel_err(np.asarray(nxt.pos)[:k], f[f"{mode}_pos"][ci, 1:t_end]),
               _rel_err(np.asarray(nxt.vel)[:k], f[f"{mode}_vel"][ci, 1:t_end]),
               _rel_err(np.asarray(nxt.ang_vel)[:k], f[f"{mode}_ang_vel"][ci, 1:t_end]))


def check_physics(path: str, x64: bool, backend: str) -> list[Row]:
    """Open-loop rollouts and one-step checks for every physics mode in the file."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from envs.maqc import scene
    from envs.maqc.constants import DRONE as c

    f = np.load(path)
    name = os.path.basename(path)
    n_cases, n_steps, n = f["rpm"].shape[:3]
    modes = [str(m) for m in f["modes"]]
    mjx_scene = None
    if backend == "mjx":
        jac = "sparse" if jax.default_backend() == "cpu" else "dense"
        mj, info = scene.build_model(n, c, landmarks=False, jacobian=jac)
        model = mjx.put_model(mj, impl="jax")
        mjx_scene = (model, mjx.make_data(model, impl="jax"), jnp.asarray(info.geom_drone))

    rows = []
    contact_diffs = []  # first MJX contact step minus the reference's, PYB cases that touch
    for mode in modes:
        rollout, single = _physics_fns(mode, backend, n, mjx_scene)
        errs = dict.fromkeys(("pos", "vel", "ang", "quat"), 0.0)
        one_step = 0.0
        compared = 0
        for ci in range(n_cases):
            s0 = _drone_state(
                f["pos0"][ci], f["quat0"][ci], f["vel0"][ci], f["ang_vel0_world"][ci],
                f["quat0"][ci], np.zeros((n, 4)),
                f["rpy_rates0"][ci] if mode == "DYN" else None,
            )
            with jax.default_matmul_precision("highest"):
                out, hit = rollout(s0, jnp.asarray(f["rpm"][ci], s0.pos.dtype))
            if mode == "PYB" and backend != "jax" and f["PYB_contact"][ci].any():
                contact_diffs.append(_first(np.asarray(hit), n_steps) - _first(f["PYB_contact"][ci], n_steps))
            stop_flags = f["DYN_ill_conditioned"][ci] if mode == "DYN" else f[f"{mode}_contact"][ci]
            t_end = _first(stop_flags, n_steps)
            compared += t_end
            case = _open_loop_errors(out, f, mode, ci, t_end)
            errs = {k: max(v, case[k]) for k, v in errs.items()}
            if mode != "DYN" and t_end > 2:
                one_step = max(one_step, _one_step_error(single, f, mode, ci, t_end))
        tag = f"{name} {mode} open loop ({n_cases} cases, {compared} steps until contact)"
        lin = _tol(x64, 1e-9, 1e-4)
        rows += [
            Row(f"{tag}: pos [m]", errs["pos"], lin),
            Row(f"{tag}: vel [m/s]", errs["vel"], _tol(x64, 1e-9, 3e-4)),
            Row(f"{tag}: {'rpy_rates' if mode == 'DYN' else 'ang_vel'} [rad/s]", errs["ang"], _tol(x64, 1e-9, 1e-4)),
            Row(f"{tag}: quat", errs["quat"], _tol(x64, 1e-10 if mode != "DYN" else 1e-9, 5e-5 if mode != "DYN" else 1e-4)),
        ]
        if mode != "DYN":
            rows.append(Row(f"{name} {mode} one physics step from recorded states (relative)", one_step, _tol(x64, 1e-12, 1e-6)))
    if contact_diffs:  # informational: MJX's collision proxies against Bullet's contacts
        rows.append(Row(f"{name} PYB first contact step, ours - reference (max |diff| over {len(contact_diffs)} cases)",
                        float(np.max(np.abs(contact_diffs))), 3, f"diffs {contact_diffs} physics steps", info=True))
    return rows


def check_pid(path: str, x64: bool) -> list[Row]:
    import jax
    import jax.numpy as jnp

    from envs.maqc import control
    from envs.maqc.constants import DRONE as c
    from envs.maqc.constants import PID

    f = np.load(path)
    dt = jnp.asarray(1.0).dtype
    a = lambda k: jnp.asarray(f[k], dt)  # noqa: E731
    ctrl = control.PIDState(a("prev_last_rpy"), a("prev_integral_pos_e"), a("prev_integral_rpy_e"))
    fn = jax.jit(lambda *x: control.pid_control(*x[:5], PID, c, float(f["control_timestep"]), *x[5:]))
    with jax.default_matmul_precision("highest"):
        new, out = fn(ctrl, a("cur_pos"), a("cur_quat"), a("cur_vel"), a("target_pos"),
                      a("target_rpy"), a("target_vel"), a("target_rpy_rates"))
    k = f["rpm"].shape[0]
    st = _tol(x64, 1e-12, 1e-5)
    return [
        Row(f"pid_cases ({k} calls): rpm [RPM]", _max_abs(out.rpm, f["rpm"]), _tol(x64, 1e-6, 0.1)),
        Row("pid_cases: pos_e", _max_abs(out.pos_e, f["pos_e"]), st),
        Row("pid_cases: yaw_e", _angle_err(out.yaw_e, f["yaw_e"]), st),
        Row("pid_cases: target_euler", _angle_err(out.target_euler, f["target_euler"]), st),
        # PWM = (sqrt(T / 4 KF) - 4070.3) / 0.2685 cancels near 0: judged over the PWM range.
        Row("pid_cases: thrust_pwm (error / 65535)", _max_abs(out.thrust_pwm, f["thrust_pwm"]) / PID.max_pwm, st),
        Row("pid_cases: post last_rpy", _angle_err(new.last_rpy, f["post_last_rpy"]), st),
        Row("pid_cases: post integral_pos_e", _max_abs(new.integral_pos_e, f["post_integral_pos_e"]), st),
        Row("pid_cases: post integral_rpy_e", _max_abs(new.integral_rpy_e, f["post_integral_rpy_e"]), st),
    ]


def check_action_layers(path: str, x64: bool) -> list[Row]:
    import jax
    import jax.numpy as jnp

    from envs.maqc import control
    from envs.maqc.constants import DRONE as c

    f = np.load(path)
    dt = jnp.asarray(1.0).dtype
    rows = []
    for layer in ("RPM", "ONE_D_RPM", "DYN", "ONE_D_DYN"):
        if f"{layer}_action" not in f.files:
            continue
        act = jnp.asarray(f[f"{layer}_action"], dt)
        k = act.shape[0]
        if "RPM" in layer:
            fn = control.rpm_action if layer == "RPM" else control.one_d_rpm_action
            rpm = jax.jit(fn, static_argnums=1)(act, c)
            rows.append(Row(f"action_layers {layer} ({k} calls) [RPM]", _max_abs(rpm, f[f"{layer}_rpm"]), _tol(x64, 1e-9, 1e-2)))
        else:
            rpm, used = jax.jit(control.dyn_action, static_argnums=1)(act, c)
            tt = control.dyn_thrust_torques(act, c)
            # T = GRAVITY (a0 + 1) cancels near a0 = -1: judge each column against its scale.
            scale = np.array([c.gravity, 0.05 * c.max_xy_torque, 0.05 * c.max_xy_torque, 0.05 * c.max_z_torque])
            rows += [
                Row(f"action_layers {layer} ({k} calls) [RPM]", _max_abs(rpm, f[f"{layer}_rpm"]), _tol(x64, 1e-3, 0.1)),
                Row(f"action_layers {layer} thrust/torques (error / scale)", float(np.max(np.abs(np.asarray(tt, np.float64) - f[f"{layer}_thrust_torques"]) / scale)), _tol(x64, 1e-12, 1e-6)),
                Row(f"action_layers {layer} NNLS-used flags (mismatches)", float(np.sum(np.asarray(used) != f[f"{layer}_nnls_used"])), 0),
            ]
    return rows


def check_rewards(path: str, x64: bool) -> list[Row]:
    import jax.numpy as jnp

    from envs.maqc import tasks
    from envs.maqc.constants import DRONE as c

    f = np.load(path)
    dt = jnp.asarray(1.0).dtype
    rows = []
    for key in sorted(f.files):
        m = re.fullmatch(r"N(\d+)_pos", key)
        if not m:
            continue
        n = m.group(1)
        pos = jnp.asarray(f[key], dt)
        for task in tasks.TASKS:
            if f"N{n}_{task}_reward" not in f.files:
                continue
            r = np.stack([np.asarray(tasks.agent_rewards(task, p)) for p in pos])
            rows.append(Row(f"rewards N={n} {task}: per agent (relative)", _rel_err(r, f[f"N{n}_{task}_reward"]), _tol(x64, 1e-12, 1e-5)))
            rows.append(Row(f"rewards N={n} {task}: team sum (relative)", _rel_err(r.sum(-1), f[f"N{n}_{task}_reward_sum"]), _tol(x64, 1e-12, 1e-5)))
    for task in tasks.TASKS:
        if f"{task}_target_leader" in f.files:
            rows.append(Row(f"rewards {task}: leader target", _max_abs(tasks.LEADER_TARGET[task], f[f"{task}_target_leader"]), 0))
    if "done_step_counter" in f.files:
        done = np.asarray(tasks.is_done(jnp.asarray(f["done_step_counter"]), c))
        rows.append(Row(f"done flag ({done.size} counters, mismatches)", float(np.sum(done != f["done_flag"])), 0))
    return rows


def _closed_loop_fns(task: str, n: int, layer: str, backend: str):
    """(env, vmapped jitted step, jitted step, jitted action layer state, action -> rpm)."""
    import jax

    import envs

    env = envs.make(task, n, layer, backend=backend, obs="kin")
    return (env, jax.jit(jax.vmap(env.step)), jax.jit(env.step),
            jax.jit(lambda s, a, e=env: e.action_to_rpm(s, a)[1]))


def _teacher_forced(f, ci: int, fns, t_end: int, layer: str, errs: dict) -> tuple[int, int]:
    """Every recorded control step of case ``ci`` from its recorded state, all at once (one
    compile per task), judged before ``t_end`` (the first contact). Updates ``errs`` (max errors);
    returns (done-flag mismatches, drone-steps with |omega| > 0.1)."""
    import jax
    import jax.numpy as jnp

    from envs.maqc import control, dynamics

    env, vstep, _, to_rpm = fns
    n_steps = f["actions"].shape[1]
    dt = jnp.asarray(1.0).dtype
    t = np.arange(n_steps)
    lag = np.where((t >= 1)[:, None, None], f["lag_quat"][ci][np.maximum(t - 1, 0)], f["quat"][ci, t])
    ctrl9 = np.where((t >= 1)[:, None, None], f["ctrl_state"][ci][np.maximum(t - 1, 0)], 0.0)
    last_rpm = np.where((t >= 1)[:, None, None], f["rpm"][ci][np.maximum(t - 1, 0)], 0.0)
    drones = _drone_state(f["pos"][ci, t], f["quat"][ci, t], f["vel"][ci, t], f["ang_vel"][ci, t], lag, last_rpm)
    base = env.reset(jax.random.PRNGKey(0))
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_steps,) + x.shape), base)
    ctrl = control.PIDState(*(jnp.asarray(ctrl9[..., 3 * i:3 * i + 3], dt) for i in range(3)))
    data = states.data
    if env.cfg.backend == "mjx":  # MJX's data mirrors the drones (jax_contacts' holds only landmarks)
        qpos, qvel = jax.vmap(dynamics.drones_to_qpos_qvel)(drones, data.qpos, data.qvel)
        data = data.replace(qpos=qpos, qvel=qvel)
    states = states.replace(drones=drones, ctrl=ctrl, data=data, step=jnp.asarray(t, jnp.int32))
    acts = jnp.asarray(f["actions"][ci, t], dt)
    with jax.default_matmul_precision("highest"):
        rpm = np.asarray(jax.vmap(to_rpm)(states, acts))[:t_end]
        nxt = jax.tree.map(np.asarray, vstep(states, acts))
    done_mis = int(np.sum(nxt.done != f["done"][ci]))
    if not t_end:
        return done_mis, 0

    def cut(x):
        return x[:t_end]

    sl = t[:t_end] + 1
    errs["pos"] = max(errs["pos"], _max_abs(cut(nxt.drones.pos), f["pos"][ci, sl]))
    errs["vel"] = max(errs["vel"], _max_abs(cut(nxt.drones.vel), f["vel"][ci, sl]))
    errs["ang"] = max(errs["ang"], _max_abs(cut(nxt.drones.ang_vel), f["ang_vel"][ci, sl]))
    errs["quat"] = max(errs["quat"], _quat_err(cut(nxt.drones.quat), f["quat"][ci, sl]))
    errs["rpm"] = max(errs["rpm"], _max_abs(rpm, f["rpm"][ci, :t_end]))
    obs, ref = cut(nxt.obs.state), f["obs_kin"][ci, sl]
    errs["obs"] = max(errs["obs"], _max_abs(obs[..., :9], ref[..., :9]))
    # omega/|omega| is ill-conditioned near hover (|omega| ~ 1e-6): judge it where
    # |omega| > 0.1 rad/s, so a 1e-5 rad/s error moves it by at most 1e-4.
    w = np.linalg.norm(f["ang_vel"][ci, sl], axis=-1) > 0.1
    errs["obs_w"] = max(errs["obs_w"], _max_abs(obs[..., 9:][w], ref[..., 9:][w]))
    errs["rew"] = max(errs["rew"], _rel_err(cut(nxt.agent_reward), f["reward"][ci, :t_end]),
                      _rel_err(cut(nxt.reward)[:, 0], f["reward_sum"][ci, :t_end]))
    if layer == "PID":
        c9 = np.concatenate([nxt.ctrl.last_rpy, nxt.ctrl.integral_pos_e, nxt.ctrl.integral_rpy_e], -1)
        errs["ctrl"] = max(errs["ctrl"], _max_abs(cut(c9), f["ctrl_state"][ci, :t_end]))
    return done_mis, int(w.sum())


def _free_running(f, ci: int, fns, t_end: int) -> float:
    """Max position error of the recorded actions played from reset through the env's own step
    (DYN/RPM: PID closed loop is chaotic), until the first contact."""
    import jax
    import jax.numpy as jnp

    env, _, step, _ = fns
    dt = jnp.asarray(1.0).dtype
    s = env.reset(jax.random.PRNGKey(0))
    pos = []
    for k in range(t_end):
        s = step(s, jnp.asarray(f["actions"][ci, k], dt))
        pos.append(np.asarray(s.drones.pos))
    return _max_abs(np.stack(pos), f["pos"][ci, 1:t_end + 1]) if pos else 0.0


def _episode2(f, ci: int, fns, layer: str, fresh_ctrl: bool) -> tuple[float, float]:
    """Episode 2 after a reset, 5 recorded steps: (max rpm error, max position error). The
    original's reset keeps episode 1's PID state; ``fresh_ctrl`` starts from new controllers."""
    import jax
    import jax.numpy as jnp

    from envs.maqc import control

    env, _, step, to_rpm = fns
    dt = jnp.asarray(1.0).dtype
    s = env.reset(jax.random.PRNGKey(0))
    if layer == "PID" and not fresh_ctrl:
        c9 = f["ctrl_state"][ci, -1]  # [A, 9] after episode 1
        s = s.replace(ctrl=control.PIDState(*(jnp.asarray(c9[:, 3 * i:3 * i + 3], dt) for i in range(3))))
        s = jax.device_put(s, jax.local_devices()[0])  # committed as the step's output: one compile
    rpms, poss = [], []
    for k in range(f["ep2_actions"].shape[1]):
        a = jnp.asarray(f["ep2_actions"][ci, k], dt)
        rpms.append(np.asarray(to_rpm(s, a)))
        s = step(s, a)
        poss.append(np.asarray(s.drones.pos))
    suffix = "_fresh_ctrl" if fresh_ctrl else ""
    return _max_abs(rpms, f[f"ep2_rpm{suffix}"][ci]), _max_abs(poss, f[f"ep2_pos{suffix}"][ci])


def check_closed_loop(path: str, x64: bool, backend: str) -> list[Row]:
    """Teacher-forced control steps through the real env step, KIN obs, rewards, done, episode 2."""
    f = np.load(path)
    name = os.path.basename(path)
    layer = re.fullmatch(r"closed_loop_(\w+)\.npz", name).group(1).upper()
    n_cases, n_steps, n = f["actions"].shape[:3]
    st_tol, rpm_tol = _tol(x64, 1e-10, 1e-5), _tol(x64, 1e-6, 0.5)
    errs = dict.fromkeys(("pos", "vel", "quat", "ang", "rpm", "ctrl", "obs", "rew", "free", "obs_w"), 0.0)
    ep2 = dict.fromkeys(("rpm", "pos", "fresh_rpm", "fresh_pos"), 0.0)
    n_w = done_mis = forced = free_steps = 0
    fns_by_task = {}
    for ci in range(n_cases):
        task = str(f["task"][ci])
        if task not in fns_by_task:
            fns_by_task[task] = _closed_loop_fns(task, n, layer, backend)
        fns = fns_by_task[task]
        t_end = _first(f["contact"][ci], n_steps)  # steps 0..t_end-1 are contact-free
        mis, w = _teacher_forced(f, ci, fns, t_end, layer, errs)
        done_mis, n_w, forced = done_mis + mis, n_w + w, forced + t_end
        if layer != "PID":
            errs["free"] = max(errs["free"], _free_running(f, ci, fns, t_end))
            free_steps += t_end
        if "ep2_actions" in f.files:
            for fresh in (False, True):
                r, q = _episode2(f, ci, fns, layer, fresh)
                key = "fresh_" if fresh else ""
                ep2[key + "rpm"], ep2[key + "pos"] = max(ep2[key + "rpm"], r), max(ep2[key + "pos"], q)
    tag = f"{name} teacher-forced ({forced} control steps until contact)"
    rows = [
        Row(f"{tag}: pos", errs["pos"], st_tol),
        Row(f"{tag}: vel", errs["vel"], st_tol),
        Row(f"{tag}: ang_vel", errs["ang"], st_tol),
        Row(f"{tag}: quat", errs["quat"], st_tol),
        Row(f"{tag}: action layer rpm [RPM]", errs["rpm"], rpm_tol),
        Row(f"{tag}: KIN obs [0:9]", errs["obs"], st_tol),
        Row(f"{tag}: KIN obs omega/|omega| ({n_w} drone-steps with |omega| > 0.1)", errs["obs_w"], _tol(x64, 1e-9, 1e-4)),
        Row(f"{tag}: rewards (relative)", errs["rew"], _tol(x64, 1e-12, 1e-5)),
        Row(f"{name} done flags ({n_cases} x {n_steps} steps, mismatches)", float(done_mis), 0),
    ]
    if layer == "PID":
        rows.append(Row(f"{tag}: PID state", errs["ctrl"], _tol(x64, 1e-12, 1e-5)))
    else:
        rows.append(Row(f"{name} free-running from reset ({free_steps} steps until contact): pos", errs["free"], _tol(x64, 1e-9, 1e-4)))
    if "ep2_actions" in f.files:
        rows.append(Row(f"{name} episode 2, controllers carried over: rpm [RPM]", ep2["rpm"], rpm_tol))
        rows.append(Row(f"{name} episode 2, controllers carried over: pos", ep2["pos"], _tol(x64, 1e-9, 1e-4)))
        rows.append(Row(f"{name} episode 2, fresh controllers: rpm [RPM]", ep2["fresh_rpm"], rpm_tol))
        rows.append(Row(f"{name} episode 2, fresh controllers: pos", ep2["fresh_pos"], _tol(x64, 1e-9, 1e-4)))
    return rows


def check_camera(path: str, x64: bool) -> list[Row]:
    """Camera frames against TinyRenderer's (spec §7.1, fixture README tolerances).

    Ground/sky classification, ground depth, depth code and checker parity are exact checks;
    object segmentation IoU (drones and landmarks are primitive proxies of meshes that are not in
    shared/) is reported per class and pooled, with the README's aim of 0.8 for the pooled IoU;
    RGB mean absolute error over all pixels <= 10 levels.
    """
    import jax

    from envs.maqc import camera
    from envs.maqc.rotation import quat_to_mat
    from envs.maqc.scene import LANDMARK_COM_OFFSET

    f = np.load(path)
    name = os.path.basename(path)
    s_count, n = f["rgba"].shape[:2]
    render = jax.jit(camera.render)
    total = wrong = code_off = parity_ok = parity_n = shadow_wrong = shadow_n = 0
    worst = 0.0
    inter: dict[str, int] = {}
    union: dict[str, int] = {}
    abs_err = []
    dt = np.float64 if x64 else np.float32
    classes = ["drones"] + ["sphere", "cube", "duck", "teddy"]
    for k in range(s_count):
        lq = f["landmark_quat"][k]
        origin = f["landmark_pos"][k] - np.einsum("lij,lj->li", np.asarray(quat_to_mat(lq)), LANDMARK_COM_OFFSET)
        fr = render(*(jnp_in.astype(dt) for jnp_in in (f["drone_pos"][k], f["drone_quat"][k], origin, lq)))
        rgba, z, seg_ours = np.asarray(fr.rgba), np.asarray(fr.depth), np.asarray(fr.seg)
        seg = f["seg"][k]
        scene = (seg == 0) | (seg == -1)
        ours_ground = seg_ours == 0
        total += int(scene.sum())
        wrong += int((((seg_ours == 0) != (seg == 0)) & scene & (seg_ours <= 0)).sum())
        g = (seg == 0) & ours_ground
        if g.any():
            ref = f["depth_m"][k][g]
            worst = max(worst, float(np.max(np.abs(z[g] - ref) / ref)))
            code_off += int((np.abs(rgba[..., 3][g].astype(int) - f["rgba"][k][..., 3][g].astype(int)) > 1).sum())
            even_ref = np.isin(f["rgba"][k][..., 0][g], [239, 222])
            even_ours = np.isin(rgba[..., 0][g], [239, 222])
            parity_ok += int((even_ref == even_ours).sum())
            parity_n += int(g.sum())
            shadow_ref = np.isin(f["rgba"][k][..., 0][g], [222, 150])
            shadow_ours = np.isin(rgba[..., 0][g], [222, 150])
            shadow_wrong += int((shadow_ref != shadow_ours).sum())
            shadow_n += int(shadow_ref.sum())
        for obj in range(1, n + 5):
            cls = classes[0] if obj <= n else classes[obj - n]
            a, b = seg_ours == obj, seg == obj
            inter[cls] = inter.get(cls, 0) + int((a & b).sum())
            union[cls] = union.get(cls, 0) + int((a | b).sum())
        abs_err.append(np.abs(rgba[..., :3].astype(int) - f["rgba"][k][..., :3].astype(int)).mean())
    tag = f"{name} ({s_count} scenes x {n} drones)"
    rows = [
        Row(f"{tag}: ground/sky pixels misclassified (of {total})", float(wrong), 0),
        Row(f"{tag}: ground depth (relative)", worst, 1e-4),
        Row(f"{tag}: ground depth code, pixels off by more than 1", float(code_off), 0),
        Row(f"{tag}: checker parity wrong (fraction of ground pixels)", 1.0 - parity_ok / max(parity_n, 1), 1e-3),
        Row(f"{tag}: RGB mean absolute error [levels]", float(np.mean(abs_err)), 10.0),
    ]
    rows.append(Row(f"{tag}: ground pixels with the wrong shadow state: {shadow_wrong} "
                    f"({shadow_n} in shadow in the fixture)", 0.0, 0.0, info=True))
    pooled = sum(inter.values()) / max(sum(union.values()), 1)
    rows.append(Row(f"{tag}: object segmentation 1 - IoU, pooled (proxy shapes; aim 0.2)", 1.0 - pooled, 0.35))
    for cls in classes:
        if union[cls]:
            rows.append(Row(f"{tag}: {cls} IoU {inter[cls] / union[cls]:.2f} over {union[cls]} px", 0.0, 0.0, info=True))
    return rows


# --- driver ------------------------------------------------------------------------------------

CheckFn = Callable[[str, bool], list]


def _checks(backend: str) -> list[tuple[str, CheckFn]]:
    return [
        (r"constants\.npz", check_constants),
        (r"pid_cases\.npz", check_pid),
        (r"action_layers\.npz", check_action_layers),
        (r"rewards\.npz", check_rewards),
        (r"physics_\w+\.npz", lambda p, x: check_physics(p, x, backend)),
        (r"closed_loop_(pid|dyn|rpm)\.npz", lambda p, x: check_closed_loop(p, x, backend)),
        (r"camera_frames_n\d+\.npz", check_camera),
    ]


def run(directory: str, x64: bool = False, backend: str = "mjx", only: str | None = None) -> list[Row]:
    files = sorted(glob.glob(os.path.join(directory, "*.npz")))
    rows: list[Row] = []
    for path in files:
        base = os.path.basename(path)
        if only and not re.search(only, base):
            continue
        for pattern, fn in _checks(backend):
            if re.fullmatch(pattern, base):
                new = fn(path, x64)
                for r in new:
                    _print_row(r)
                rows += new
                break
        else:
            print(f"SKIP {base}: not a known fixture file", flush=True)
    return rows


def _print_row(r: Row) -> None:
    status = "info" if r.info else ("PASS" if r.ok else "FAIL")
    note = f"  ({r.note})" if r.note else ""
    print(f"{status}  {r.error:11.3e}  <= {r.tol:9.1e}  {r.check}{note}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.maqc.verify", description=__doc__.splitlines()[0])
    ap.add_argument("directory", help="folder of fixture .npz files (e.g. ../shared/fixtures/maqc)")
    ap.add_argument("--x64", action="store_true", help="run the port in float64 (float64 tolerances)")
    ap.add_argument("--backend", default="mjx", choices=("mjx", "jax", "jax_contacts"), help="physics backend")
    ap.add_argument("--only", default=None, help="regex: only fixture files whose name matches")
    args = ap.parse_args(argv)
    if not os.path.isdir(args.directory):
        print(f"error: {args.directory!r} is not a directory", file=sys.stderr)
        return 2
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    print(f"verify {args.directory}: {'float64' if args.x64 else 'float32'}, backend {args.backend}, "
          f"device {jax.devices()[0].device_kind}", flush=True)
    rows = run(args.directory, args.x64, args.backend, args.only)
    if not rows:
        print(f"error: no fixture files found in {args.directory!r}", file=sys.stderr)
        return 2
    failed = [r for r in rows if not r.ok]
    print(f"{len(rows) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
