"""The Q-augmented controller: u_t = k(x_t, r_t [, a_t]) with a_t = Q(x_t − x̂_t, r_t).

x̂_t = Ĝ(x_{t−1}, u_{t−1}) is the nominal prediction; at t = 0 it is matched to x_0, so the first
surprise is zero. The controller carries its own memory (previous state and command, Q's state, and the base
controller's state where it has one: integral action, a filter) and nothing else reaches into it: data flows
plant and references in, commands out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

__all__ = ["YoulaController", "ControllerState", "DeployedController", "StagedDeployedController"]


@dataclass
class ControllerState:
    x_prev: Optional[torch.Tensor]
    u_prev: Optional[torch.Tensor]
    q_state: object
    base_state: object = None   # a dynamic base controller's own state (None for a static one)


class YoulaController:
    """Base controller ``base`` augmented by operator ``operator`` through nominal model ``nominal``.

    Parameters
    ----------
    base : BaseController
        Static (``base(x, r, a) -> u``) or with a state of its own (``base.initial_state(batch, dtype, device)``
        and ``base.step(state, x, r, a) -> (state, u)``, e.g. :class:`youla.plants.LinearDynamicFeedback`).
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
        self.dynamic_base = callable(getattr(base, "initial_state", None)) and callable(getattr(base, "step", None))
        self._check_sizes(features is None)

    def _check_sizes(self, default_features: bool) -> None:
        """What the sizes already tell, checked here rather than met as a product error inside the first step: Q sees
        the surprise (n wide) under the default features without the reference, and Q's output is added to the command
        (m wide) when the base controller does not take it inside."""
        n, m = getattr(self.nominal, "state_dim", None), getattr(self.nominal, "input_dim", None)
        q_in, q_out = getattr(self.operator, "input_dim", None), getattr(self.operator, "output_dim", None)
        if default_features and not self.reference_to_q and None not in (n, q_in) and q_in != n:
            raise ValueError(f"Q's input_dim is {q_in}, but it sees the surprise, {n} wide (the nominal model's "
                             f"state_dim); pass features= or reference_to_q=True for other inputs")
        if not self.inside and None not in (m, q_out) and q_out != m:
            raise ValueError(f"Q's output_dim is {q_out}, but it is added to the command, {m} wide (the nominal "
                             f"model's input_dim), since the base controller does not take it inside")

    def _default_features(self, surprise, r):
        if self.reference_to_q and r is not None:
            return torch.cat([surprise, r], dim=-1)
        return surprise

    def q_input(self, x, x_prev, u_prev, r):
        """Q's input v = features(x − Ĝ(x_prev, u_prev), r); the surprise is zero on the first step
        (``x_prev`` None). Written on array operations only, so it also traces symbolically (:meth:`deploy`)."""
        surprise = x * 0 if x_prev is None else x - self.nominal.step(x_prev, u_prev)
        return self.features(surprise, r)

    def command(self, x, r, a):
        """The command u from a static base controller and Q's output ``a`` (inside it or added to its command);
        a base controller with a state of its own steps through :meth:`base_step` instead."""
        if self.dynamic_base:
            raise TypeError("the base controller has a state of its own: use base_step(state, x, r, a)")
        return self.base(x, r, a) if self.inside else self.base(x, r, None) + a

    def base_step(self, base_state, x, r, a):
        """``(base_state, u)`` after one step of the base controller with Q's output ``a``, for static and dynamic
        base controllers alike (a static one keeps ``base_state`` None)."""
        if not self.dynamic_base:
            return base_state, self.command(x, r, a)
        if self.inside:
            return self.base.step(base_state, x, r, a)
        base_state, u = self.base.step(base_state, x, r, None)
        return base_state, u + a

    def initial_state(self, batch: int, dtype=torch.float64, device=None) -> ControllerState:
        base_state = self.base.initial_state(batch, dtype, device) if self.dynamic_base else None
        return ControllerState(None, None, self.operator.initial_state(batch, dtype, device), base_state)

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
            v = self.q_input(x, state.x_prev, state.u_prev, r)
            q_state, a = q_step(state.q_state, v)
            base_state, u = self.base_step(state.base_state, x, r, a)
            if with_io:
                return ControllerState(x, u, q_state, base_state), u, (v, a)
            return ControllerState(x, u, q_state, base_state), u

        return step

    def deploy(self, stage_compiler: Optional[Callable] = None, sizes: Optional[tuple] = None):
        """Single-instance float64 controller for deployment (numpy in, numpy out). Runs in numpy
        when every plug-in supports it (``operator.numpy_stepper`` and ``supports_numpy`` on the base
        controller and nominal model), else through torch with a batch of one.

        ``stage_compiler``: ``(fn, input_sizes, name) -> callable``, a compiler of array functions of
        single-instance rows (e.g. :func:`quad.codegen.compile_stage`, which traces them to generated C). With
        it, and an operator with ``linear_core()``, a step is three calls: the compiled
        :meth:`q_input` followed by the core's input map, Q's core, the core's output map followed by the
        compiled :meth:`command` (:class:`StagedDeployedController`) — the same code, without a numpy operation
        per line (each costs about a microsecond, dozens per step). ``sizes``: (state, reference, command)
        sizes, to compile here rather than on the first call (which takes the command size from
        ``nominal.input_dim``).
        """
        if stage_compiler is not None and hasattr(self.operator, "linear_core") and not self.dynamic_base:
            try:
                return StagedDeployedController(self, stage_compiler, sizes)
            except NotImplementedError:
                pass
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
            st.q_state, st.base_state = _to_numpy(st.q_state), _to_numpy(st.base_state)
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


class StagedDeployedController:
    """:class:`DeployedController`'s contract (``u = ctrl(x, r)``, ``ctrl.reset()``) in three calls per step.

    The operator is ``S_out · core(S_in · v)`` (``operator.linear_core()``); the stages, compiled by
    ``stage_compiler`` from :meth:`YoulaController.q_input` and :meth:`YoulaController.command`, are
    ``(x, x_prev, u_prev, r) -> S_in · v`` (and its first-step form ``(x, r) -> S_in · v``) and
    ``(x, r, out) -> u`` with a = S_out · y, where ``out`` holds the core's k rows [x_next, y]. Same outputs as
    :class:`DeployedController` to rounding (tested).

    When the compiled stages can read and write arrays in place (``bind_input``, ``bind_output``, ``trigger``:
    :class:`quad.codegen.FastFunction`) and the core can step on arrays of its own (``core.bound(k)``:
    :class:`ren.BoundStep`), the stages and the core are wired through shared arrays: a step copies x and r in,
    the state back and u out, and makes three calls.
    """

    def __init__(self, controller: YoulaController, stage_compiler: Callable, sizes: Optional[tuple] = None):
        self.controller = c = controller
        S_in, self._core, S_out = c.operator.linear_core()
        k, n, p = S_in.shape[0] // c.operator.input_dim, self._core.n, self._core.p
        self._core_shape = (k, c.operator.input_dim)
        # S_out after picking the y part of each of the core's rows [x_next, y]
        pick = np.zeros((k * p, k * (n + p)))
        for b in range(k):
            pick[b * p:(b + 1) * p, b * (n + p) + n:(b + 1) * (n + p)] = np.eye(p)
        self._S_in_T, self._S_out_T = np.ascontiguousarray(S_in.T), np.ascontiguousarray((S_out @ pick).T)
        if not _all_zero(c.initial_state(1, torch.float64).q_state):   # the core starts from zeros of its own layout
            raise NotImplementedError("a staged deployment of an operator that does not start from the zero state")
        self._compiler, self._stages, self._wired = stage_compiler, None, None
        if sizes is not None:
            self._compile(*sizes)
        self.reset()

    def _compile(self, nx: int, nr: int, nu: int):
        c, S_in_T, S_out_T, compile_ = self.controller, self._S_in_T, self._S_out_T, self._compiler
        self._stages = (
            compile_(lambda x, r: _times(c.q_input(x, None, None, r), S_in_T), (nx, nr), "youla_first_input"),
            compile_(lambda x, xp, up, r: _times(c.q_input(x, xp, up, r), S_in_T), (nx, nx, nu, nr),
                     "youla_q_input"),
            compile_(lambda x, r, out: c.command(x, r, _times(out, S_out_T)), (nx, nr, S_out_T.shape[0]),
                     "youla_command"))
        bindable = all(hasattr(f, "bind_input") and hasattr(f, "bind_output") for f in self._stages)
        if bindable and hasattr(self._core, "bound"):
            step = self._core.bound(self._core_shape[0])
            if step.u.dtype == np.float64:
                self._wire(step, nx, nr, nu)
        self.reset()

    def _wire(self, step, nx, nr, nu):
        first, q_input, command = self._stages
        x, r, x_prev, u = np.zeros(nx), np.zeros(nr), np.zeros(nx), np.zeros(nu)
        for i, a in enumerate((x, r)):
            first.bind_input(i, a)
        for i, a in enumerate((x, x_prev, u, r)):
            q_input.bind_input(i, a)
        for i, a in enumerate((x, r, step.out)):
            command.bind_input(i, a)
        first.bind_output(0, step.u)
        q_input.bind_output(0, step.u)
        command.bind_output(0, u)     # the command is the next step's u_prev, in place
        self._wired = (step, x, r, x_prev, u, step.out[:, :self._core.n])

    def reset(self):
        self._q_state, self._x_prev, self._u_prev = np.zeros(self._core_shape[:1] + (self._core.n,)), None, None
        if self._wired is not None:
            self._wired[0].x[...] = self._q_state

    def __call__(self, x: np.ndarray, r: Optional[np.ndarray] = None) -> np.ndarray:
        if r is None:
            raise ValueError("a staged deployment needs the reference r")
        if self._stages is None:            # sizes not given: compiled on the first call
            self._compile(np.size(x), np.size(r), self.controller.nominal.input_dim)
        first, q_input, command = self._stages
        if self._wired is not None:
            step, x_in, r_in, x_prev, u, state = self._wired
            x_in[:] = x
            r_in[:] = r
            (first if self._x_prev is None else q_input).trigger()
            step()
            step.x[...] = state
            command.trigger()
            x_prev[:] = x_in
            self._x_prev = x_prev
            return u.copy()
        x = np.array(x, dtype=np.float64)   # a copy: it is kept as the next step's x_prev
        if self._x_prev is None:
            v = first(x, r)[0]
        else:
            v = q_input(x, self._x_prev, self._u_prev, r)[0]
        self._q_state, y = self._core.step_batch(self._q_state, v.reshape(self._core_shape))
        self._u_prev = command(x, r, np.concatenate([self._q_state, y], axis=1).reshape(-1))[0]
        self._x_prev = x
        return self._u_prev.copy()


def _times(v, M):
    """``v @ M`` for rows ``v`` (numpy, torch, or a traced array that implements ``@`` with a numpy matrix)."""
    if isinstance(v, torch.Tensor):
        return v @ torch.as_tensor(M, dtype=v.dtype, device=v.device)
    return v @ M


def _all_zero(state) -> bool:
    if state is None:
        return True
    if isinstance(state, (list, tuple)):
        return all(_all_zero(s) for s in state)
    return not bool(torch.as_tensor(state).any())


def _to_numpy(state):
    if state is None:
        return None
    if isinstance(state, (list, tuple)):
        return [_to_numpy(s) for s in state]
    return state.numpy()
