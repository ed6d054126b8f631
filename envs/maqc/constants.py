"""Crazyflie 2.x (cf2x.urdf) parameters and the constants derived from them.

Values and derivations follow ``shared/spec/maqc.md`` §2-§6 exactly as gym-pybullet-drones
computes them; ``tests/test_constants.py`` checks every one against ``constants.npz``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class CF2X:
    """Static drone parameters (SI units, rotor speeds in RPM)."""

    g: float = 9.8  # m/s^2
    m: float = 0.027  # kg
    arm: float = 0.0397  # L, m
    j_diag: tuple[float, float, float] = (1.4e-5, 1.4e-5, 2.17e-5)  # kg m^2
    kf: float = 3.16e-10  # N / RPM^2
    km: float = 7.94e-12  # N m / RPM^2
    thrust2weight: float = 2.25
    max_speed_kmh: float = 30.0
    prop_radius: float = 0.0231348  # m
    gnd_eff_coeff: float = 11.36859
    drag_coeff: tuple[float, float, float] = (9.1785e-7, 9.1785e-7, 10.311e-7)
    dw_coeff: tuple[float, float, float] = (2267.18, 0.16, -0.11)
    collision_r: float = 0.06  # m, cylinder radius
    collision_h: float = 0.025  # m, cylinder length
    collision_z_offset: float = 0.0
    # PyBullet force points of the four propeller links, body frame (spec §4.1).
    prop_offsets: tuple[tuple[float, float, float], ...] = (
        (0.028, 0.028, 0.0),
        (-0.028, 0.028, 0.0),
        (-0.028, -0.028, 0.0),
        (0.028, -0.028, 0.0),
    )
    # Yaw reaction torque sign per motor (spec §1).
    yaw_sign: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0)
    # Bullet's default damping, float32(0.04) read back as float64 (spec §4.1).
    pyb_damping: float = float(np.float32(0.04))

    sim_freq: int = 240  # Hz
    aggr_phy_steps: int = 5  # physics steps per env step
    episode_len_sec: int = 5

    @property
    def dt(self) -> float:
        return 1.0 / self.sim_freq

    @property
    def gravity(self) -> float:
        """Weight in newtons (the code's GRAVITY)."""
        return self.g * self.m

    @property
    def hover_rpm(self) -> float:
        return math.sqrt(self.gravity / (4 * self.kf))

    @property
    def max_rpm(self) -> float:
        return math.sqrt((self.thrust2weight * self.gravity) / (4 * self.kf))

    @property
    def max_thrust(self) -> float:
        return 4 * self.kf * self.max_rpm**2

    @property
    def max_xy_torque(self) -> float:
        return (2 * self.arm * self.kf * self.max_rpm**2) / math.sqrt(2)

    @property
    def max_z_torque(self) -> float:
        return 2 * self.km * self.max_rpm**2

    @property
    def gnd_eff_h_clip(self) -> float:
        return (
            0.25
            * self.prop_radius
            * math.sqrt((15 * self.max_rpm**2 * self.kf * self.gnd_eff_coeff) / self.max_thrust)
        )

    @property
    def j(self) -> np.ndarray:
        return np.diag(self.j_diag)

    @property
    def init_z(self) -> float:
        """Starting height: the collision cylinder 0.1 m above the ground (spec §5)."""
        return self.collision_h / 2 - self.collision_z_offset + 0.1

    def init_positions(self, num_agents: int) -> np.ndarray:
        """Default initial positions, a diagonal line (spec §5), float64 [A, 3]."""
        i = np.arange(num_agents, dtype=np.float64)
        step = 4 * self.arm
        return np.stack([i * step, i * step, np.full_like(i, self.init_z)], axis=-1)


# DYN action layer (spec §6.2).
S2 = 1.0 / math.sqrt(2.0)
DYN_A = np.array(
    [[1.0, 1.0, 1.0, 1.0], [S2, S2, -S2, -S2], [-S2, S2, S2, -S2], [-1.0, 1.0, -1.0, 1.0]]
)


@dataclasses.dataclass(frozen=True)
class PIDGains:
    """DSLPIDControl gains and PWM constants (spec §6.3)."""

    p_for: tuple[float, float, float] = (0.4, 0.4, 1.25)
    i_for: tuple[float, float, float] = (0.05, 0.05, 0.05)
    d_for: tuple[float, float, float] = (0.2, 0.2, 0.5)
    p_tor: tuple[float, float, float] = (70000.0, 70000.0, 60000.0)
    i_tor: tuple[float, float, float] = (0.0, 0.0, 500.0)
    d_tor: tuple[float, float, float] = (20000.0, 20000.0, 12000.0)
    pwm2rpm_scale: float = 0.2685
    pwm2rpm_const: float = 4070.3
    min_pwm: float = 20000.0
    max_pwm: float = 65535.0
    mixer: tuple[tuple[float, float, float], ...] = (
        (0.5, -0.5, -1.0),
        (0.5, 0.5, 1.0),
        (-0.5, 0.5, -1.0),
        (-0.5, -0.5, 1.0),
    )


DRONE = CF2X()
PID = PIDGains()

# Landmarks (spec §5): name, spawn position. Loaded only with image observations.
LANDMARK_NAMES = ("sphere_small", "cube_small", "duck_vhacd", "teddy_vhacd")
LANDMARK_INIT_POS = np.array([[1.0, 0.0, 0.1], [0.0, 1.0, 0.1], [-1.0, 0.0, 0.1], [0.0, -1.0, 0.1]])
