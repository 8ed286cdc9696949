"""Batched closed-loop rollouts and disturbance sequences, for any plant and controller."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Union

import torch

__all__ = ["Rollout", "closed_loop_rollout", "constant_plus_noise", "gaussian_disturbance"]


@dataclass
class Rollout:
    """States (B, T+1, n), commands (B, T, m), surprises seen by Q (B, T, n)."""

    x: torch.Tensor
    u: torch.Tensor
    surprise: torch.Tensor


def _ref_at(refs, t):
    if refs is None:
        return None
    if callable(refs):
        return refs(t)
    return refs[:, t]


def closed_loop_rollout(plant, controller, x0: torch.Tensor, T: int,
                        refs: Union[None, torch.Tensor, Callable] = None,
                        disturbances: Optional[torch.Tensor] = None, dtype=torch.float64) -> Rollout:
    """Simulate ``plant`` under ``controller`` (a :class:`youla.YoulaController`, or a
    :class:`youla.OutputFeedback`, which is given its ``measure`` of the state) for T steps.

    ``x0`` (B, n); ``refs`` (B, T, n_r) or ``t -> (B, n_r)``; ``disturbances`` (B, T, n) added to the
    state: x_{t+1} = G(x_t, u_t) + d_t. Differentiable end to end. The surprises are those Q saw: of the state, or
    of the observer's estimate under output feedback.
    """
    B = x0.shape[0]
    state = controller.initial_state(B, dtype, x0.device)
    step = controller.step_fn(dtype)
    measure = getattr(controller, "measure", None)
    x = x0.to(dtype)
    xs, us, ss = [x], [], []
    seen_prev = None
    for t in range(T):
        state, u = step(state, x if measure is None else measure(x), _ref_at(refs, t))
        seen = state.x_prev   # what the controller flew on: the state, or its estimate
        d = None if disturbances is None else disturbances[:, t]
        x_next = plant.step(x, u, d)
        if t > 0:
            ss.append(seen - controller.nominal.step(seen_prev, us[-1]))
        else:
            ss.append(torch.zeros_like(seen))
        us.append(u)
        xs.append(x_next)
        x, seen_prev = x_next, seen
    return Rollout(torch.stack(xs, 1), torch.stack(us, 1), torch.stack(ss, 1))


def gaussian_disturbance(batch, T, n, scale, generator=None, dtype=torch.float64):
    """i.i.d. N(0, scale²) per step and state component; ``scale`` scalar or (n,)."""
    s = torch.as_tensor(scale, dtype=dtype)
    return torch.randn(batch, T, n, generator=generator, dtype=dtype) * s


def constant_plus_noise(batch, T, n, bias_scale, noise_scale, generator=None, dtype=torch.float64):
    """A constant per-episode offset U(−1, 1)·bias_scale plus i.i.d. noise: a predictable disturbance."""
    b = torch.as_tensor(bias_scale, dtype=dtype)
    s = torch.as_tensor(noise_scale, dtype=dtype)
    bias = (2 * torch.rand(batch, 1, n, generator=generator, dtype=dtype) - 1) * b
    return bias + torch.randn(batch, T, n, generator=generator, dtype=dtype) * s
