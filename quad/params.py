"""The vehicle as plain data: every parameter of the paper's table is an explicit field.

Units: SI (kg, m, s, N, N·m). Frames: world z up; body x forward, y left, z along collective thrust.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

__all__ = ["QuadParams", "MISMATCHES", "apply_mismatch"]


@dataclass(frozen=True)
class QuadParams:
    mass: float = 0.72                 # kg (Sun et al. use 0.75: keep it a parameter)
    arm_length: float = 0.14           # m
    arm_angle_deg: float = 56.0        # deg, arm angle from body x
    inertia: tuple = (2.5e-3, 2.1e-3, 4.3e-3)  # kg·m², diag(Jxx, Jyy, Jzz)
    u_max: float = 8.5                 # N per rotor (u_min = 0)
    tau_mot: float = 0.030             # s, first-order motor lag
    kappa: float = 2.37e-8 / 1.51e-6   # m, rotor torque-to-thrust ratio c_q / c_t
    drag: tuple = (0.26, 0.28, 0.42)   # kg/s, (k_dx, k_dy, k_dz), body frame (Sun et al. eq. 9)
    drag_h: float = 0.01               # kg/m, k_h
    gravity: float = 9.81              # m/s²
    dt: float = 0.01                   # s, control and integration step (100 Hz RK4)
    external_force: tuple = (0.0, 0.0, 0.0)   # N, world frame
    external_torque: tuple = (0.0, 0.0, 0.0)  # N·m, body frame
    external_force_window: tuple = ()         # (t_start, t_end) s: force acts only then (empty: always)

    @property
    def J(self) -> np.ndarray:
        return np.diag(self.inertia)

    @property
    def rotor_xy(self) -> np.ndarray:
        """(4, 2) rotor positions: front-left, front-right, rear-right, rear-left (X layout)."""
        b = math.radians(self.arm_angle_deg)
        cx, cy = self.arm_length * math.cos(b), self.arm_length * math.sin(b)
        return np.array([[cx, cy], [cx, -cy], [-cx, -cy], [-cx, cy]])

    @property
    def spin(self) -> np.ndarray:
        """Sign of each rotor's yaw reaction torque (diagonal pairs share a direction)."""
        return np.array([1.0, -1.0, 1.0, -1.0])

    @property
    def allocation(self) -> np.ndarray:
        """G with [T; τx; τy; τz] = G u (rows: T = Σu, τx = Σ y u, τy = −Σ x u, τz = Σ s κ u)."""
        xy = self.rotor_xy
        return np.vstack([np.ones(4), xy[:, 1], -xy[:, 0], self.spin * self.kappa])

    def as_dict(self) -> dict:
        return asdict(self)


def _scaled(p: QuadParams, **kw) -> QuadParams:
    return replace(p, **kw)


MISMATCHES = {
    "none": lambda p: p,
    "drag_x1.5": lambda p: _scaled(p, drag=tuple(1.5 * k for k in p.drag), drag_h=1.5 * p.drag_h),
    # beyond the paper's rows: less drag than the controller's training saw (a learnt Q may carry a drag model)
    "drag_x0.5": lambda p: _scaled(p, drag=tuple(0.5 * k for k in p.drag), drag_h=0.5 * p.drag_h),
    "drag_x0": lambda p: _scaled(p, drag=(0.0, 0.0, 0.0), drag_h=0.0),
    "tau_x1.3": lambda p: _scaled(p, tau_mot=1.3 * p.tau_mot),
    "mass_x0.7": lambda p: _scaled(p, mass=0.7 * p.mass),
    "mass_x1.3": lambda p: _scaled(p, mass=1.3 * p.mass),
    "force_10N": lambda p: _scaled(p, external_force=(10.0, 0.0, 0.0)),
    "force_15N": lambda p: _scaled(p, external_force=(15.0, 0.0, 0.0)),
    # Fig. 3: a 15 N lateral force for 1.5 s on the 15 m/s circle
    "force_15N_window": lambda p: _scaled(p, external_force=(0.0, 15.0, 0.0), external_force_window=(3.0, 4.5)),
}


def apply_mismatch(params: QuadParams, name: str) -> QuadParams:
    """The plant's parameters under a named mismatch (controllers keep the nominal ones)."""
    try:
        return MISMATCHES[name](params)
    except KeyError:
        raise ValueError(f"unknown mismatch {name!r}; expected one of {', '.join(MISMATCHES)}") from None
