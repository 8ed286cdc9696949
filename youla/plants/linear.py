"""A linear plant, discretised with python-control, and its LQR base controller."""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["LinearPlant", "LinearStateFeedback"]


class LinearPlant:
    """x⁺ = A x + B u + d (discrete time).

    Parameters
    ----------
    A, B : arrays
        Continuous-time matrices if ``dt`` is given and ``discrete=False`` (zero-order hold by
        ``control.c2d``), otherwise the discrete-time matrices.
    dt : float
        Sample time [s].

    Examples
    --------
    >>> plant = LinearPlant([[0, 1], [0, 0]], [[0], [1]], dt=0.1)   # double integrator
    >>> K = plant.lqr(np.eye(2), np.eye(1)).K
    >>> bool(np.all(np.abs(np.linalg.eigvals(plant.A - plant.B @ K)) < 1))
    True
    """

    def __init__(self, A, B, dt: float = 1.0, discrete: bool = False):
        import control
        A, B = np.atleast_2d(np.asarray(A, dtype=float)), np.atleast_2d(np.asarray(B, dtype=float))
        if not discrete:
            sysd = control.c2d(control.ss(A, B, np.eye(A.shape[0]), np.zeros((A.shape[0], B.shape[1]))), dt)
            A, B = np.asarray(sysd.A), np.asarray(sysd.B)
        self.A, self.B, self.dt = A, B, float(dt)
        self.state_dim, self.input_dim = A.shape[0], B.shape[1]
        self._At = torch.as_tensor(A.T)
        self._Bt = torch.as_tensor(B.T)

    def step(self, x, u, d=None):
        x_next = x @ self._At.to(x.dtype) + u @ self._Bt.to(x.dtype)
        return x_next if d is None else x_next + d

    def lqr(self, Q, R) -> "LinearStateFeedback":
        """Discrete LQR gain (``control.dlqr``) as a base controller u = −K (x − r)."""
        import control
        K, _, _ = control.dlqr(self.A, self.B, np.asarray(Q, dtype=float), np.asarray(R, dtype=float))
        return LinearStateFeedback(np.asarray(K))

    def statespace(self):
        """The plant as a python-control discrete system with full-state output and inputs [u, d]."""
        import control
        n = self.state_dim
        return control.ss(self.A, np.hstack([self.B, np.eye(n)]), np.eye(n), np.zeros((n, self.input_dim + n)), self.dt)


class LinearStateFeedback:
    """u = −K (x − r) (r = 0 when no reference is given); Q's output is added to u."""

    accepts_augmentation = False

    def __init__(self, K):
        self.K = np.asarray(K, dtype=float)
        self._Kt = torch.as_tensor(self.K.T)

    def __call__(self, x, r=None, a=None):
        e = x if r is None else x - r
        return -(e @ self._Kt.to(x.dtype))
