"""The MAQC scene as a MuJoCo model built in code: ground plane, N drones, optional landmarks.

Collision proxies (see ``docs/physics.md`` for the measured cost of each pair type):

* drone vs ground: a cylinder of radius 0.06 m and length 0.025 m about body z, the original's
  exact collision shape (MJX has a closed-form plane-cylinder routine);
* drone vs drone and drone vs landmark: ``drone_collision="sphere"`` (default) a sphere of radius
  0.06 m, the cheapest pair MJX has; ``"cylinder"`` the exact cylinder, through MJX's iterative
  cylinder-cylinder routine; ``"none"`` switches these pairs off;
* landmarks (only with image observations, spec §5): sphere r 0.03 and box 0.05 as in the URDFs,
  spheres for the duck and the teddy (their meshes are convex decompositions; the camera has its
  own shapes).

Bits: ground contype 1 / conaffinity 5; drone ground cylinder 0 / 1; drone proxy 2 / 2;
landmark 4 / 2. So drone proxies never touch the ground (the cylinder does) and landmarks never
meet the drone's ground cylinder (MJX has no box-cylinder routine).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs.maqc.constants import CF2X, LANDMARK_INIT_POS, LANDMARK_NAMES
from envs.maqc.options import DRONE_COLLISIONS

# Landmark collision proxy: (MJCF geom type, size, CoM offset from the spawn point, rgba).
_LANDMARK_GEOMS = {
    "sphere_small": ("sphere", "0.03", (0.0, 0.0, 0.0)),
    "cube_small": ("box", "0.025 0.025 0.025", (0.0, 0.0, 0.0)),
    "duck_vhacd": ("sphere", "0.0175", (0.0, 0.02, 0.0)),
    "teddy_vhacd": ("sphere", "0.0266", (0.07, 0.05, 0.03)),
}
LANDMARK_MASS = 0.1  # kg (spec §4.4)
# Proxy sizes as MuJoCo reads them: a sphere's radius, a box's half-extents
LANDMARK_SIZE = {name: np.array(size.split(), float) for name, (_, size, _) in _LANDMARK_GEOMS.items()}
LANDMARK_TYPE = {name: gtype for name, (gtype, _, _) in _LANDMARK_GEOMS.items()}  # "sphere" or "box"
LANDMARK_COM_OFFSET = np.array([_LANDMARK_GEOMS[n][2] for n in LANDMARK_NAMES])  # body frame [4, 3]
# Radius of a sphere about each proxy's centre that holds it (sphere: its radius; box: its
# half-diagonal), for the wake test of sleeping landmarks (sleep.py) [4]
LANDMARK_BOUND_RADIUS = np.array([float(np.linalg.norm(np.array(_LANDMARK_GEOMS[n][1].split(), float)))
                                  for n in LANDMARK_NAMES])


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """Static indices into the compiled model."""

    num_agents: int
    num_landmarks: int
    geom_drone: np.ndarray  # [ngeom] drone index of each geom, -1 for others
    landmark_com_offset: np.ndarray  # [num_landmarks, 3]


def scene_xml(
    num_agents: int,
    c: CF2X,
    *,
    landmarks: bool,
    drone_collision: str = "sphere",
    contacts: bool = True,
    jacobian: str = "sparse",
    solver_iterations: int = 2,
    ls_iterations: int = 4,
) -> str:
    """MJCF of the scene. Drones are bodies 1..A with free joints, landmarks follow."""
    if drone_collision not in DRONE_COLLISIONS:
        raise ValueError(f"drone_collision={drone_collision!r}; allowed: {DRONE_COLLISIONS}")
    jx, jy, jz = c.j_diag
    half_h = c.collision_h / 2
    flag = "" if contacts else ' contact="disable"'
    parts = [
        '<mujoco model="maqc">',
        '<compiler angle="radian" autolimits="true"/>',
        f'<option timestep="{c.dt!r}" integrator="Euler" gravity="0 0 {-c.g!r}" '
        f'jacobian="{jacobian}" solver="Newton" iterations="{solver_iterations}" '
        f'ls_iterations="{ls_iterations}" cone="pyramidal">',
        f'<flag eulerdamp="disable"{flag}/>',
        "</option>",
        '<asset><material name="unused"/></asset>',
        "<worldbody>",
        '<geom name="ground" type="plane" size="0 0 1" friction="1 0.005 0.0001" '
        'contype="1" conaffinity="5"/>',
    ]
    pos0 = c.init_positions(num_agents)
    for i in range(num_agents):
        x, y, z = (float(v) for v in pos0[i])
        parts += [
            f'<body name="drone{i}" pos="{x!r} {y!r} {z!r}">',
            "<freejoint/>",
            f'<inertial pos="0 0 0" mass="{c.m!r}" diaginertia="{jx!r} {jy!r} {jz!r}"/>',
            f'<geom name="drone{i}_ground" type="cylinder" size="{c.collision_r!r} {half_h!r}" '
            'friction="0.5 0.005 0.0001" contype="0" conaffinity="1" mass="0"/>',
        ]
        if drone_collision == "sphere":
            parts.append(
                f'<geom name="drone{i}_proxy" type="sphere" size="{c.collision_r!r}" '
                'friction="0.5 0.005 0.0001" contype="2" conaffinity="2" mass="0"/>'
            )
        elif drone_collision == "cylinder":
            parts.append(
                f'<geom name="drone{i}_proxy" type="cylinder" '
                f'size="{c.collision_r!r} {half_h!r}" friction="0.5 0.005 0.0001" '
                'contype="2" conaffinity="2" mass="0"/>'
            )
        parts.append("</body>")
    if landmarks:
        for name, p in zip(LANDMARK_NAMES, LANDMARK_INIT_POS.tolist()):
            gtype, size, com = _LANDMARK_GEOMS[name]
            parts += [
                f'<body name="{name}" pos="{p[0]!r} {p[1]!r} {p[2]!r}">',
                "<freejoint/>",
                f'<inertial pos="{com[0]!r} {com[1]!r} {com[2]!r}" mass="{LANDMARK_MASS}" '
                'diaginertia="1e-4 1e-4 1e-4"/>',
                f'<geom name="{name}" type="{gtype}" size="{size}" '
                f'pos="{com[0]!r} {com[1]!r} {com[2]!r}" contype="4" conaffinity="2" mass="0"/>',
                "</body>",
            ]
    parts += ["</worldbody>", "</mujoco>"]
    return "\n".join(parts)


def build_model(num_agents: int, c: CF2X, *, landmarks: bool, **kw) -> tuple[mujoco.MjModel, SceneInfo]:
    """Compile the scene; returns the MuJoCo model and its static indices."""
    m = mujoco.MjModel.from_xml_string(scene_xml(num_agents, c, landmarks=landmarks, **kw))
    geom_drone = np.full((m.ngeom,), -1, np.int32)
    for g in range(m.ngeom):
        body = int(m.geom_bodyid[g])
        if 1 <= body <= num_agents:
            geom_drone[g] = body - 1
    nl = len(LANDMARK_NAMES) if landmarks else 0
    offsets = np.array([_LANDMARK_GEOMS[n][2] for n in LANDMARK_NAMES[:nl]]).reshape(nl, 3)
    return m, SceneInfo(num_agents, nl, geom_drone, offsets)
