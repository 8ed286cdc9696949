"""A damped pendulum (nonlinear) with a feedback-linearising PD base controller.

State x = [θ (rad), ω (rad/s)], input u = torque (N·m). Continuous dynamics
m l² ω̇ = u − m g l sin θ − b ω, integrated by fixed-step RK4 at ``dt`` with ``substeps``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import torch

__all__ = ["Pendulum", "PendulumController", "PendulumParams"]


@dataclass(frozen=True)
class PendulumParams:
    mass: float = 1.0      # kg
    length: float = 1.0    # m
    damping: float = 0.1   # N·m·s/rad
    gravity: float = 9.81  # m/s²
    dt: float = 0.02       # s
    substeps: int = 2


class Pendulum:
    """The plant (and, with other parameters, a nominal model Ĝ)."""

    state_dim, input_dim = 2, 1

    def __init__(self, params: PendulumParams = PendulumParams(), **overrides):
        self.params = replace(params, **overrides) if overrides else params
        self.dt = self.params.dt

    def vector_field(self, x, u):
        p = self.params
        th, om = x[:, 0:1], x[:, 1:2]
        inertia = p.mass * p.length ** 2
        dom = (u - p.mass * p.gravity * p.length * torch.sin(th) - p.damping * om) / inertia
        return torch.cat([om, dom], dim=1)

    def step(self, x, u, d=None):
        h = self.params.dt / self.params.substeps
        for _ in range(self.params.substeps):
            k1 = self.vector_field(x, u)
            k2 = self.vector_field(x + 0.5 * h * k1, u)
            k3 = self.vector_field(x + 0.5 * h * k2, u)
            k4 = self.vector_field(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x if d is None else x + d

    def base_controller(self, kp: float = 16.0, kd: float = 8.0) -> "PendulumController":
        return PendulumController(self.params, kp, kd)


class PendulumController:
    """u = m l² (−kp (θ − θ_r) − kd ω) + m g l sin θ + b ω, θ_r = r[:, 0] (0 without reference).

    With the model exact, the continuous error dynamics are θ̈ = −kp e − kd ė (poles −4, −4 with
    the defaults): exponentially stable, hence contracting. Q's output is added to the torque.
    """

    accepts_augmentation = False

    def __init__(self, params: PendulumParams, kp: float, kd: float):
        self.params, self.kp, self.kd = params, kp, kd

    def __call__(self, x, r=None, a=None):
        p = self.params
        th, om = x[:, 0:1], x[:, 1:2]
        e = th if r is None else th - r[:, 0:1]
        inertia = p.mass * p.length ** 2
        return inertia * (-self.kp * e - self.kd * om) + p.mass * p.gravity * p.length * torch.sin(th) + p.damping * om
