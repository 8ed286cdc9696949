"""A tiny array shim so one implementation serves numpy (single instance) and torch (batched)."""
from __future__ import annotations

import numpy as np
import torch


def is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def stack(xs, axis=-1):
    return torch.stack(xs, dim=axis) if is_torch(xs[0]) else np.stack(xs, axis=axis)


def sqrt(x):
    return torch.sqrt(x) if is_torch(x) else np.sqrt(x)


def where(c, a, b):
    return torch.where(c, a, b) if is_torch(c) else np.where(c, a, b)


def dot(a, b):
    """Row-wise dot product of (B, k) arrays → (B,)."""
    return (a * b).sum(-1)


def norm(a):
    return sqrt(dot(a, a))


def cross(a, b):
    return stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                  a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                  a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]])


def const(M, like):
    """A numpy constant as the backend of ``like``."""
    return torch.as_tensor(np.asarray(M), dtype=like.dtype, device=like.device) if is_torch(like) else np.asarray(M)


def sign_neg_at_zero(x):
    """sgn(x) with sgn(0) = −1 (the tilt-prioritised law's convention)."""
    one = x * 0 + 1
    return where(x > 0, one, -one)


def cat(xs, axis=-1):
    return torch.cat(xs, dim=axis) if is_torch(xs[0]) else np.concatenate(xs, axis=axis)
