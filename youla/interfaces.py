"""Plug-in contracts of the Youla / Q-augmentation toolkit (template: shapes, units, batching).

Every plug-in works on batches of torch tensors, batch first, and must be differentiable in
torch when used for training. Units are the plant's own (SI where it is physical); ``dt`` is in
seconds. Nothing here knows what a quadrotor is.

Plant (``youla.Plant``)
    ``state_dim`` n, ``input_dim`` m, ``dt`` [s];
    ``step(x (B, n), u (B, m), d (B, n) or None) -> x_next (B, n)``: x⁺ = G(x, u) + d, d an
    additive state disturbance (the "surprise" a perfect nominal model would see).

Nominal model Ĝ
    Same ``step`` contract without disturbance (often the plant itself, or one with other parameters).

Base controller k (``youla.BaseController``)
    ``__call__(x (B, n), r (B, n_r) or None, a (B, p) or None) -> u (B, m)``. ``a`` is the Q
    output when the controller takes it *inside* (e.g. an added acceleration in a position loop);
    controllers that do not take it set ``accepts_augmentation = False`` and the wrapper adds
    Q's output to u (then p = m). Assumption the guarantee rests on: the closed loop of the plant
    with k is contracting from (d, a) to x (and to k's own state, where it has one).

    A base controller with a state of its own (integral action, a filter, a dynamic compensator) instead
    provides ``initial_state(batch, dtype, device) -> state`` and ``step(state, x, r, a) -> (state_next, u)``
    (e.g. :class:`youla.plants.LinearDynamicFeedback`); :class:`youla.YoulaController` carries that state
    (``ControllerState.base_state``) beside Q's. Its deployment is the plain one (no staged, compiled command).

Observer (output feedback, :class:`youla.OutputFeedback`)
    ``measure(x (B, n)) -> y (B, p)``, the sensor, and ``correct(x_pred (B, n), y (B, p)) -> x_hat (B, n)``, the
    estimate from the nominal model's prediction (e.g. :class:`youla.LinearObserver`: x̂ = x̂_pred + L (y − C x̂_pred)),
    on numpy rows and torch rows alike. The controller then flies on x̂, and Q sees x̂'s surprise, the innovation
    through the observer.

Operator Q (``youla.Operator``)
    ``input_dim``, ``output_dim``; ``initial_state(batch, dtype, device)``; ``stepper(dtype)``
    returns ``f(state, v (B, input_dim)) -> (state_next, y (B, output_dim))`` — built once per
    rollout (for a REN: the explicit model). Must map zero state and zero input to zero output
    for the "Q ≡ base controller when nothing is surprising" property. Optional: ``numpy_stepper()`` (the
    same on numpy float64, for deployment) and ``linear_core()`` -> ``(S_in, core, S_out)``, Q as
    S_out · core(S_in · v) with the compiled core on numpy — an object with ``step_batch(state (k, n), u (k, m))
    -> (state, y (k, p))``, its sizes ``n`` and ``p``, and optionally ``bound(k)`` (:class:`ren.BoundStep`) — for
    a staged deployment (:meth:`youla.YoulaController.deploy`).

Features
    ``features(surprise (B, n), r (B, n_r) or None) -> v (B, input_dim)``; the default is the
    surprise itself, concatenated with r when Q is told to see the reference.
"""
from __future__ import annotations

from typing import Callable, Optional, Protocol, runtime_checkable

import torch

__all__ = ["Plant", "BaseController", "Operator", "StepFn"]

StepFn = Callable[[object, torch.Tensor], tuple]


@runtime_checkable
class Plant(Protocol):
    state_dim: int
    input_dim: int
    dt: float

    def step(self, x: torch.Tensor, u: torch.Tensor, d: Optional[torch.Tensor] = None) -> torch.Tensor: ...


@runtime_checkable
class BaseController(Protocol):
    accepts_augmentation: bool

    def __call__(self, x: torch.Tensor, r: Optional[torch.Tensor], a: Optional[torch.Tensor] = None) -> torch.Tensor: ...


@runtime_checkable
class Operator(Protocol):
    input_dim: int
    output_dim: int

    def initial_state(self, batch: int, dtype: torch.dtype, device=None): ...

    def stepper(self, dtype: torch.dtype) -> StepFn: ...
