"""Output feedback: a state observer in front of the Q-augmented controller.

A controller that measures y = h(x) rather than x estimates the state, x̂_t = x̂_{t|t−1} + L (y_t − h(x̂_{t|t−1})),
from the prediction x̂_{t|t−1} = Ĝ(x̂_{t−1}, u_{t−1}) of its own nominal model, and flies the Q-augmented controller
on x̂. Q's surprise is then x̂_t − Ĝ(x̂_{t−1}, u_{t−1}) = L (y_t − h(x̂_{t|t−1})), the observer's innovation through
its gain: the classical observer-based Youla parameterisation. For a linear plant modelled exactly the estimation
error obeys ε⁺ = (I − LC) A ε + (I − LC) d whatever the commands, so Q cannot move what it sees (the Youla
property), and the closed loop's modes are the base loop's, the observer's and Q's (the separation principle).

:class:`LinearObserver` is y = C x with a constant gain L (:meth:`youla.plants.LinearPlant.kalman` gives the
steady-state Kalman gain); :class:`OutputFeedback` wraps a :class:`youla.YoulaController` with one, so that the
rollouts (:func:`youla.closed_loop_rollout`), the small-gain check and its linear certificate
(:func:`youla.mismatch_gain_bound`) and the deployment work on the measured output.
"""
from __future__ import annotations

import numpy as np
import torch

from .controller import DeployedController, YoulaController

__all__ = ["LinearObserver", "OutputFeedback", "kalman_gain", "split_observer"]


class LinearObserver:
    """y = C x, and the estimate x̂ = x̂_pred + L (y − C x̂_pred) from a prediction and a measurement.

    Parameters
    ----------
    C : array (p, n)
        The measurement matrix.
    L : array (n, p)
        The observer gain; the estimation error of an exact linear model, ε⁺ = (I − L C) A ε, decays where
        (I − L C) A is Schur (checked where the observer meets its plant, in :func:`youla.mismatch_gain_bound`).

    Both methods take batches (rows) of numpy arrays or torch tensors.

    Examples
    --------
    >>> import numpy as np
    >>> obs = LinearObserver([[1.0, 0.0]], [[0.5], [0.2]])
    >>> obs.correct(np.zeros((1, 2)), obs.measure(np.array([[2.0, 1.0]])))
    array([[1. , 0.4]])
    """

    supports_numpy = True

    def __init__(self, C, L):
        self.C, self.L = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (C, L))
        p, n = self.C.shape
        if self.L.shape != (n, p):
            raise ValueError(f"the observer gain L must be (n, p) = ({n}, {p}) for C of shape {self.C.shape}, "
                             f"got {self.L.shape}")
        if not (np.isfinite(self.C).all() and np.isfinite(self.L).all()):
            raise ValueError("the observer's C and L must be finite")
        self.state_dim, self.output_dim = n, p
        self._Ct, self._Lt = torch.as_tensor(self.C.T.copy()), torch.as_tensor(self.L.T.copy())

    @staticmethod
    def _like(M, rows):
        """The matrix ``M`` (a tensor) as ``rows`` are: a tensor of their dtype, or a numpy array."""
        return M.to(rows.dtype) if isinstance(rows, torch.Tensor) else M.numpy()

    def measure(self, x):
        """y = C x for rows x (B, n) -> (B, p)."""
        return x @ self._like(self._Ct, x)

    def correct(self, x_pred, y):
        """x̂ = x̂_pred + L (y − C x̂_pred) for rows (B, n) and (B, p)."""
        return x_pred + (y - x_pred @ self._like(self._Ct, x_pred)) @ self._like(self._Lt, x_pred)


class OutputFeedback:
    """A :class:`youla.YoulaController` flown on the state an observer estimates from the measured output.

    Parameters
    ----------
    controller : YoulaController
        The Q-augmented controller; its nominal model Ĝ is also the observer's predictor.
    observer : LinearObserver, or any object with ``measure(x) -> y`` (the sensor: what the plant gives the
        controller) and ``correct(x_pred, y) -> x̂`` (the same contract for numpy and torch rows)
    initial_estimate : array (n,), optional
        The prior x̂_{0|−1} before the first measurement (default zero); the first estimate is its correction.

    The step function has the controller's contract, ``(state, y, r) -> (state, u)``, on the measured output y;
    ``measure`` is what a rollout applies to the plant's state first (:func:`youla.closed_loop_rollout` does).
    The estimate lives in the controller's state as its ``x_prev``: the observer needs no state of its own.

    Examples
    --------
    >>> import numpy as np, torch, youla
    >>> plant = youla.plants.LinearPlant([[0, 1], [0, -0.2]], [[0], [1]], dt=0.1)
    >>> inner = youla.YoulaController(plant.lqr(np.eye(2), np.eye(1)), plant, youla.ZeroOperator(2, 1))
    >>> ctrl = youla.OutputFeedback(inner, plant.kalman([[1.0, 0.0]], 0.01 * np.eye(2), [[1e-4]]))
    >>> ro = youla.closed_loop_rollout(plant, ctrl, torch.tensor([[1.0, 0.0]], dtype=torch.float64), 200)
    >>> bool(ro.x[0, -1].abs().max() < 1e-3)        # the position alone measured, the loop settles
    True
    """

    def __init__(self, controller, observer, initial_estimate=None):
        if not isinstance(controller, YoulaController):
            raise TypeError(f"OutputFeedback wraps a youla.YoulaController, got {type(controller).__name__}")
        if not (callable(getattr(observer, "measure", None)) and callable(getattr(observer, "correct", None))):
            raise TypeError("the observer needs measure(x) -> y and correct(x_pred, y) -> x_hat")
        n = getattr(controller.nominal, "state_dim", None)
        obs_n = getattr(observer, "state_dim", None)
        if None not in (n, obs_n) and n != obs_n:
            raise ValueError(f"the observer estimates {obs_n} states, the nominal model has {n}")
        self.controller, self.observer = controller, observer
        self.initial_estimate = None if initial_estimate is None else np.asarray(initial_estimate, dtype=float)
        if self.initial_estimate is not None and n is not None and self.initial_estimate.shape != (n,):
            raise ValueError(f"initial_estimate must have shape ({n},), got {self.initial_estimate.shape}")

    # what rollouts, the small-gain check and the deployment read from any controller; the rest of the wrapped
    # controller is reached through split_observer
    @property
    def nominal(self):
        return self.controller.nominal

    @property
    def operator(self):
        return self.controller.operator

    @property
    def base(self):
        return self.controller.base

    def measure(self, x):
        """The sensor: y = h(x) for rows of the plant's state."""
        return self.observer.measure(x)

    def prior(self, like, batch: int):
        """x̂_{0|−1} for ``batch`` rows, as numpy or torch like ``like``."""
        n = self.controller.nominal.state_dim
        x0 = np.zeros(n) if self.initial_estimate is None else self.initial_estimate
        if isinstance(like, torch.Tensor):
            return torch.as_tensor(x0, dtype=like.dtype, device=like.device).expand(batch, n).clone()
        return np.broadcast_to(x0, (batch, n)).copy()

    def estimate(self, x_prev, u_prev, y):
        """x̂_t from the previous estimate and command (None on the first step: the prior) and the measurement."""
        x_pred = self.prior(y, y.shape[0]) if x_prev is None else self.controller.nominal.step(x_prev, u_prev)
        return self.observer.correct(x_pred, y)

    def initial_state(self, batch: int, dtype=torch.float64, device=None):
        return self.controller.initial_state(batch, dtype, device)

    def step_fn(self, dtype=torch.float64, backend: str = "torch", with_io: bool = False):
        """``(state, y, r) -> (state, u)`` (with ``with_io`` also Q's input and output): the estimate from y, then
        the controller's step on it (:meth:`youla.YoulaController.step_fn`)."""
        inner = self.controller.step_fn(dtype, backend, with_io)

        def step(state, y, r):
            return inner(state, self.estimate(state.x_prev, state.u_prev, y), r)

        return step

    def deploy(self):
        """Single-instance float64 controller on the measured output: ``u = ctrl(y, r)``, ``ctrl.reset()``."""
        return DeployedController(self)


def split_observer(controller):
    """``(youla controller, observer)`` of an :class:`OutputFeedback`; ``(controller, None)`` for a controller that
    measures the state."""
    if isinstance(controller, OutputFeedback):
        return controller.controller, controller.observer
    return controller, None


def kalman_gain(A, C, process_noise, measurement_noise) -> np.ndarray:
    """The steady-state Kalman filter gain L = P Cᵀ (C P Cᵀ + R)⁻¹ of x⁺ = A x + w, y = C x + v
    (cov w = ``process_noise`` Q (n, n), cov v = ``measurement_noise`` R (p, p)), P the prediction covariance from
    the filter's Riccati equation. The estimate x̂ = x̂_pred + L (y − C x̂_pred) then has error dynamics (I − LC) A,
    Schur where (A, C) is detectable."""
    from scipy.linalg import solve_discrete_are
    A, C = np.atleast_2d(np.asarray(A, dtype=float)), np.atleast_2d(np.asarray(C, dtype=float))
    Qw = np.atleast_2d(np.asarray(process_noise, dtype=float))
    Rv = np.atleast_2d(np.asarray(measurement_noise, dtype=float))
    n, p = A.shape[0], C.shape[0]
    if C.shape[1] != n or Qw.shape != (n, n) or Rv.shape != (p, p):
        raise ValueError(f"Kalman gain: C must be (p, {n}), the process noise ({n}, {n}) and the measurement noise "
                         f"(p, p); got C {C.shape}, {Qw.shape}, {Rv.shape}")
    P = solve_discrete_are(A.T, C.T, Qw, Rv)
    return P @ C.T @ np.linalg.inv(C @ P @ C.T + Rv)
