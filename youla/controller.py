"""The Q-augmented controller: u_t = k(x_t, r_t [, a_t]) with a_t = Q(x_t − x̂_t, r_t).

x̂_t = Ĝ(x_{t−1}, u_{t−1}) is the nominal prediction; at t = 0 it is matched to x_0, so the first
surprise is zero. The controller carries its own memory (previous state and command, Q's state)
and nothing else reaches into it: data flows plant and references in, commands out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

__all__ = ["YoulaController", "ControllerState", "DeployedController"]


@dataclass
class ControllerState:
    x_prev: Optional[torch.Tensor]
    u_prev: Optional[torch.Tensor]
    q_state: object


class YoulaController:
    """Base controller ``base`` augmented by operator ``operator`` through nominal model ``nominal``.

    Parameters
    ----------
    base : BaseController
    nominal : object with ``step(x, u, d=None)`` (the model Ĝ inside the controller)
    operator : Operator (e.g. :class:`youla.RENOperator`, :class:`youla.ZeroOperator`)
    features : callable, optional
        ``(surprise, r) -> v``. Default: the surprise, with r appended when ``reference_to_q``.
    reference_to_q : bool
        Let Q see the reference (bounded and state-independent, so the argument is unchanged).

    Examples
    --------
    >>> import torch, ren, youla
    >>> plant = youla.plants.Pendulum()
    >>> q = youla.RENOperator(ren.LipschitzREN(2, 4, 8, 1, gamma=1.0, bias=False))
    >>> ctrl = youla.YoulaController(plant.base_controller(), plant, q)
    >>> st = ctrl.initial_state(3, torch.float64)
    >>> st, u = ctrl.step_fn(torch.float64)(st, torch.zeros(3, 2, dtype=torch.float64), None)
    >>> u.shape
    torch.Size([3, 1])
    """

    def __init__(self, base, nominal, operator, features: Optional[Callable] = None, reference_to_q: bool = False):
        self.base, self.nominal, self.operator = base, nominal, operator
        self.reference_to_q = reference_to_q
        self.features = features if features is not None else self._default_features
        self.inside = bool(getattr(base, "accepts_augmentation", False))

    def _default_features(self, surprise, r):
        if self.reference_to_q and r is not None:
            return torch.cat([surprise, r], dim=-1)
        return surprise

    def initial_state(self, batch: int, dtype=torch.float64, device=None) -> ControllerState:
        return ControllerState(None, None, self.operator.initial_state(batch, dtype, device))

    def step_fn(self, dtype=torch.float64, backend: str = "torch", with_io: bool = False):
        """A function ``(state, x, r) -> (state, u)``; Q's explicit model is built once, here.

        ``backend="numpy"``: arrays in and out (batch first), Q stepped by its compiled float64
        stepper (``operator.numpy_stepper()``); base controller, nominal model and features must
        accept numpy arrays.

        ``with_io``: the function returns ``(state, u, (v, a))`` with Q's input features ``v`` and
        output ``a`` of this step — what a distillation records along a closed loop.
        """
        q_step = self.operator.numpy_stepper() if backend == "numpy" else self.operator.stepper(dtype)

        def step(state: ControllerState, x, r):
            if state.x_prev is None:
                surprise = x * 0
            else:
                surprise = x - self.nominal.step(state.x_prev, state.u_prev)
            v = self.features(surprise, r)
            q_state, a = q_step(state.q_state, v)
            if self.inside:
                u = self.base(x, r, a)
            else:
                u = self.base(x, r, None) + a
            if with_io:
                return ControllerState(x, u, q_state), u, (v, a)
            return ControllerState(x, u, q_state), u

        return step

    def deploy(self) -> "DeployedController":
        """Single-instance float64 controller for deployment (numpy in, numpy out). Runs in numpy
        when every plug-in supports it (``operator.numpy_stepper`` and ``supports_numpy`` on the base
        controller and nominal model), else through torch with a batch of one."""
        return DeployedController(self)


class DeployedController:
    """One instance, numpy arrays in and out: ``u = ctrl(x, r)``; ``ctrl.reset()`` between runs."""

    def __init__(self, controller: YoulaController):
        self.controller = controller
        c = controller
        self.numpy = (hasattr(c.operator, "numpy_stepper") and getattr(c.base, "supports_numpy", False)
                      and getattr(c.nominal, "supports_numpy", False))
        with torch.no_grad():
            self._step = controller.step_fn(torch.float64, "numpy" if self.numpy else "torch")
        self.reset()

    def reset(self):
        st = self.controller.initial_state(1, torch.float64)
        if self.numpy:   # tensors to arrays; a combination of operators keeps a list of states
            st.q_state = _to_numpy(st.q_state)
        self._state = st

    def __call__(self, x: np.ndarray, r: Optional[np.ndarray] = None) -> np.ndarray:
        if self.numpy:
            xa = np.asarray(x, dtype=np.float64).reshape(1, -1)
            ra = None if r is None else np.asarray(r, dtype=np.float64).reshape(1, -1)
            self._state, u = self._step(self._state, xa, ra)
            return np.asarray(u[0], dtype=np.float64).copy()
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64)).reshape(1, -1)
        rt = None if r is None else torch.as_tensor(np.asarray(r, dtype=np.float64)).reshape(1, -1)
        with torch.no_grad():
            self._state, u = self._step(self._state, xt, rt)
        return u[0].numpy().copy()


def _to_numpy(state):
    if state is None:
        return None
    if isinstance(state, (list, tuple)):
        return [_to_numpy(s) for s in state]
    return state.numpy()
