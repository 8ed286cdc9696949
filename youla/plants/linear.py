"""A linear plant, discretised with python-control, and its LQR base controller."""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["LinearPlant", "LinearStateFeedback", "LinearDynamicFeedback"]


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

    def lqi(self, Q, R, C, Q_integral) -> "LinearDynamicFeedback":
        """Discrete LQR with integral action on the outputs y = C x: a base controller with a state of its own.

        The controller integrates the output error, ξ⁺ = ξ + dt · C (x − r) [output units · s], and commands
        u = −K_x (x − r) − K_i ξ, with [K_x, K_i] the LQR gain (``control.dlqr``) of the plant augmented by that
        integrator, weights ``Q`` (n, n) on x, ``Q_integral`` (c, c) on ξ and ``R`` (m, m) on u. A constant
        disturbance then leaves no steady offset in y (where the augmented plant is stabilisable: no zero of
        C (zI − A)⁻¹ B at z = 1).

        Examples
        --------
        >>> import torch
        >>> plant = LinearPlant([[0, 1], [0, -0.5]], [[0], [1]], dt=0.1)
        >>> base = plant.lqi(np.eye(2), np.eye(1), [[1, 0]], [[1.0]])
        >>> xi, x = base.initial_state(1), torch.zeros(1, 2, dtype=torch.float64)
        >>> for _ in range(2000):             # a constant push of 0.05 (state units per step) on the velocity
        ...     xi, u = base.step(xi, x, None)
        ...     x = plant.step(x, u, torch.tensor([[0.0, 0.05]], dtype=torch.float64))
        >>> abs(float(x[0, 0])) < 1e-9        # no offset left in the position
        True
        """
        import control
        C = np.atleast_2d(np.asarray(C, dtype=float))
        n, m, c = self.state_dim, self.input_dim, C.shape[0]
        if C.shape[1] != n:
            raise ValueError(f"C must have {n} columns (the plant's states), got shape {C.shape}")
        A_aug = np.block([[self.A, np.zeros((n, c))], [self.dt * C, np.eye(c)]])
        B_aug = np.vstack([self.B, np.zeros((c, m))])
        Q_aug = np.block([[np.asarray(Q, dtype=float), np.zeros((n, c))],
                          [np.zeros((c, n)), np.atleast_2d(np.asarray(Q_integral, dtype=float))]])
        K, _, _ = control.dlqr(A_aug, B_aug, Q_aug, np.asarray(R, dtype=float))
        K = np.asarray(K)
        return LinearDynamicFeedback(np.eye(c), self.dt * C, -K[:, n:], -K[:, :n])

    def kalman(self, C, process_noise, measurement_noise):
        """A :class:`youla.LinearObserver` of y = C x with the steady-state Kalman gain for process noise of
        covariance ``process_noise`` (n, n) and measurement noise ``measurement_noise`` (p, p)
        (:func:`youla.observer.kalman_gain`), for :class:`youla.OutputFeedback`."""
        from ..observer import LinearObserver, kalman_gain
        return LinearObserver(C, kalman_gain(self.A, C, process_noise, measurement_noise))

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

    def matrices(self) -> tuple:
        """(A_k, B_k, C_k, D_k) as :meth:`LinearDynamicFeedback.matrices` gives them: no state, D_k = −K."""
        m, n = self.K.shape
        return np.zeros((0, 0)), np.zeros((0, n)), np.zeros((m, 0)), -self.K


class LinearDynamicFeedback:
    """A linear base controller with a state of its own: ξ⁺ = A_k ξ + B_k e, u = C_k ξ + D_k e, e = x − r.

    Integral action (:meth:`LinearPlant.lqi`), a filtered or lead-lag state feedback, any dynamic LTI compensator
    of the measured state; ξ starts at zero and Q's output is added to u. ``A_k`` (q, q), ``B_k`` (q, n), ``C_k``
    (m, q), ``D_k`` (m, n). A static gain is the case q = 0, D_k = −K (:class:`LinearStateFeedback`).

    Follows :mod:`youla.interfaces`' contract for a base controller with a state: ``initial_state(batch, dtype,
    device)`` and ``step(state, x, r, a) -> (state, u)``.
    """

    accepts_augmentation = False

    def __init__(self, A_k, B_k, C_k, D_k):
        self.A_k, self.B_k, self.C_k, self.D_k = (np.atleast_2d(np.asarray(M, dtype=float))
                                                  for M in (A_k, B_k, C_k, D_k))
        q, n = self.B_k.shape
        m = self.D_k.shape[0]
        want = {"A_k": (q, q), "B_k": (q, n), "C_k": (m, q), "D_k": (m, n)}
        wrong = [f"{k} {getattr(self, k).shape} (expected {s})" for k, s in want.items() if getattr(self, k).shape != s]
        if wrong:
            raise ValueError("the controller's matrices do not fit B_k's shape: " + "; ".join(wrong))
        self.state_dim = q
        self._T = {k: torch.as_tensor(getattr(self, k).T.copy()) for k in want}

    def matrices(self) -> tuple:
        """(A_k, B_k, C_k, D_k)."""
        return self.A_k, self.B_k, self.C_k, self.D_k

    def initial_state(self, batch: int, dtype=torch.float64, device=None) -> torch.Tensor:
        return torch.zeros(batch, self.state_dim, dtype=dtype, device=device)

    def step(self, xi, x, r=None, a=None):
        e = x if r is None else x - r
        T = {k: M.to(x.dtype) for k, M in self._T.items()}
        return xi @ T["A_k"] + e @ T["B_k"], xi @ T["C_k"] + e @ T["D_k"]
