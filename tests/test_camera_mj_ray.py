"""Per-pixel depth of the ray caster against ``mujoco.mj_ray`` on a MuJoCo model of the same shapes.

The model is written from the caster's own primitive tables (drone proxy, landmarks), so the test
checks the intersection arithmetic (slabs, rotations, quadrics, zero-thickness blades, near/far
clipping) independently of how well the shapes fit the original meshes.
"""

import jax
import mujoco
import numpy as np
import pytest

from envs.maqc import camera

BLADE_HALF_THICKNESS = 1e-7


def _quat_wxyz_z(deg):
    a = np.deg2rad(deg) / 2
    return f"{float(np.cos(a))!r} 0 0 {float(np.sin(a))!r}"


def _drone_geoms(shape: camera.DroneShape) -> list[str]:
    g = [f'<geom type="box" pos="0 0 {shape.body_z}" size="{" ".join(map(str, shape.body_half))}"/>']
    for deg in (45.0, -45.0):
        g.append(f'<geom type="box" pos="0 0 {shape.arm_z}" quat="{_quat_wxyz_z(deg)}" '
                 f'size="{shape.arm_half_length} {shape.arm_half_width} {shape.arm_half_height}"/>')
    for sx in (1, -1):
        for sy in (1, -1):
            g.append(f'<geom type="box" pos="{sx * shape.motor_xy} {sy * shape.motor_xy} {shape.motor_z}" '
                     f'size="{" ".join(map(str, shape.motor_half))}"/>')
    for cx, cy, cz, hl, hw, ang in shape.blades:
        g.append(f'<geom type="box" pos="{cx} {cy} {cz}" quat="{_quat_wxyz_z(ang)}" '
                 f'size="{hl} {hw} {BLADE_HALF_THICKNESS}"/>')
    return g


def _landmark_geoms(k: int) -> list[str]:
    if k == 0:
        return [f'<geom type="sphere" size="{camera.SPHERE_R}"/>']
    if k == 1:
        return [f'<geom type="box" size="{camera.CUBE_HALF} {camera.CUBE_HALF} {camera.CUBE_HALF}"/>']
    if k == 2:
        c, r = camera.DUCK_CENTRE, camera.DUCK_RADII
        return [f'<geom type="ellipsoid" pos="{c[0]} {c[1]} {c[2]}" size="{r[0]} {r[1]} {r[2]}"/>']
    return [f'<geom type="sphere" pos="{c[0]} {c[1]} {c[2]}" size="{r}"/>' for c, r in camera.TEDDY_SPHERES]


def _xyzw_to_wxyz(q):
    return f"{q[3]!r} {q[0]!r} {q[1]!r} {q[2]!r}"


def _model(pos, quat, lm_pos, lm_quat):
    pos, quat, lm_pos, lm_quat = (np.asarray(x, float).tolist() for x in (pos, quat, lm_pos, lm_quat))
    body = ['<mujoco><worldbody><geom name="ground" type="plane" size="0 0 1"/>']
    for i in range(len(pos)):
        body.append(f'<body pos="{pos[i][0]!r} {pos[i][1]!r} {pos[i][2]!r}" quat="{_xyzw_to_wxyz(quat[i])}">')
        body += _drone_geoms(camera.DRONE_SHAPE) + ["</body>"]
    for k in range(len(lm_pos)):
        body.append(f'<body pos="{lm_pos[k][0]!r} {lm_pos[k][1]!r} {lm_pos[k][2]!r}" quat="{_xyzw_to_wxyz(lm_quat[k])}">')
        body += _landmark_geoms(k) + ["</body>"]
    body.append("</worldbody></mujoco>")
    return mujoco.MjModel.from_xml_string("\n".join(body))


def _scene(seed):
    rng = np.random.default_rng(seed)
    n = 4
    pos = np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.05, 0.4, n)]
    pos[1] = pos[0] + [0.15, 0.02, 0.01]  # one drone close in front of drone 0
    rpy = rng.uniform(-0.5, 0.5, (n, 3))
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_euler("xyz", rpy).as_quat()
    quat[0] = [0, 0, 0, 1]
    lm_pos = np.array([[0.5, 0.1, 0.03], [0.3, -0.2, 0.025], [0.6, 0.3, 0.02], [0.4, -0.4, 0.0]])
    lm_quat = Rotation.from_euler("xyz", rng.uniform(-1, 1, (4, 3))).as_quat()
    return pos, quat, lm_pos, lm_quat


@pytest.mark.parametrize("seed", [0, 1])
def test_depth_matches_mj_ray_per_pixel(seed):
    jax.config.update("jax_enable_x64", True)
    try:
        pos, quat, lm_pos, lm_quat = _scene(seed)
        frames = camera.render(*(np.asarray(x, np.float64) for x in (pos, quat, lm_pos, lm_quat)),
                               cfg=camera.CameraConfig(shadows=False))
        eye, fwd, right, up = (np.asarray(x) for x in camera.camera_basis(pos, quat))
        dirs = np.asarray(camera.ray_directions(fwd, right, up))
    finally:
        jax.config.update("jax_enable_x64", False)
    m = _model(pos, quat, lm_pos, lm_quat)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cfg = camera.CameraConfig()
    geomid = np.zeros(1, np.int32)
    ours = np.asarray(frames.depth)
    hits = objects = 0
    for a in range(len(pos)):
        for r in range(cfg.height):
            for c in range(cfg.width):
                vec = dirs[a, r, c]
                # mj_ray has no near plane: start the ray at the near plane (depth along f = near)
                start = eye[a] + cfg.near * vec
                t = mujoco.mj_ray(m, d, start, vec, None, 1, -1, geomid)
                ref = np.inf if t < 0 else cfg.near + t
                if ref > cfg.far:
                    ref = np.inf
                if np.isfinite(ref):
                    hits += 1
                    objects += geomid[0] != 0
                    assert ours[a, r, c] == pytest.approx(ref, rel=1e-5, abs=1e-6)  # depth is returned as float32, (a, r, c, geomid[0])
                else:
                    assert not np.isfinite(ours[a, r, c]), (a, r, c)
    assert objects > 100, "the scene must put objects in view for the test to mean anything"
    assert hits > 1000
