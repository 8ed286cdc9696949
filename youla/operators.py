"""Q operators: a REN adapter, Q ≡ 0, a parallel (affine) combination, a change of frame, a group average, a
low-pass filter on some of Q's inputs."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from ren import REN
from ren.explicit import explicit_rollout, explicit_step

__all__ = ["RENOperator", "ZeroOperator", "ParallelOperator", "FramedOperator", "GroupAverageOperator",
           "LowPassInputOperator"]


class RENOperator(nn.Module):
    """Any :class:`ren.REN` as a Q operator; the explicit model is built once per rollout.

    ``output_scale`` multiplies Q's output (units of the augmentation channel per unit of REN
    output); the Lipschitz bound of the operator is then ``output_scale · γ_REN · input scale``.
    """

    def __init__(self, model: REN, output_scale: float = 1.0):
        super().__init__()
        self.ren = model
        self.input_dim, self.output_dim = model.input_dim, model.output_dim
        self.output_scale = float(output_scale)

    def initial_state(self, batch, dtype, device=None):
        return torch.zeros(batch, self.ren.state_dim, dtype=dtype, device=device)

    def stepper(self, dtype):
        E = self.ren.explicit(dtype)
        s = self.output_scale

        def f(state, v):
            x_next, y = explicit_step(E, state, v)
            return x_next, s * y if s != 1.0 else y
        return f

    def rollout(self, v_seq: torch.Tensor, dtype=None) -> torch.Tensor:
        """Q's output sequence (B, T, p) for the input sequence ``v_seq`` (B, T, m) from a zero state —
        e.g. a teacher's labels on features another controller's closed loop produced."""
        E = self.ren.explicit(dtype or v_seq.dtype)
        y, _ = explicit_rollout(E, None, v_seq.to(dtype or v_seq.dtype))
        return self.output_scale * y

    def numpy_stepper(self):
        """``f(state (B, n), v (B, m)) -> (state, y (B, p))`` in numpy float64 via the compiled REN stepper
        (B = 1: one instance; B > 1: one batched kernel call)."""
        with torch.no_grad():
            st = self.ren.explicit(torch.float64).stepper()
        s = self.output_scale

        def f(state, v):
            x_next, y = st.step_batch(state, v)
            if s != 1.0:
                y *= s    # y is the stepper's fresh array
            return x_next, y
        return f

    def linear_core(self):
        """``(S_in, core, S_out)``: this operator as y = S_out · [core's k outputs] with the core's k inputs
        S_in · v, for a deployment that evaluates the linear maps elsewhere (compiled, with the base controller:
        :meth:`youla.YoulaController.deploy`). Here k = 1, S_in = I and S_out = output_scale · I; ``core`` is
        the REN's compiled float64 stepper (:class:`ren.NumpyStepper`: ``core.step_batch(state (k, n), u (k, m))
        -> (state, y (k, p))``, ``core.bound(k)``, sizes ``core.n``, ``core.p``)."""
        with torch.no_grad():
            st = self.ren.explicit(torch.float64).stepper()
        return np.eye(self.input_dim), st, self.output_scale * np.eye(self.output_dim)

    @property
    def lipschitz_bound(self):
        gamma = getattr(self.ren, "gamma", None)
        return None if gamma is None else self.output_scale * gamma


class ZeroOperator:
    """Q ≡ 0: the augmented controller is exactly the base controller."""

    def __init__(self, input_dim: int, output_dim: int):
        self.input_dim, self.output_dim = input_dim, output_dim
        self.lipschitz_bound = 0.0

    def initial_state(self, batch, dtype, device=None):
        return None

    def stepper(self, dtype):
        p = self.output_dim
        return lambda state, v: (None, torch.zeros(v.shape[0], p, dtype=v.dtype, device=v.device))


class ParallelOperator:
    """Σᵢ cᵢ·Qᵢ (each Qᵢ with its own state): the closed loop is affine in this combination.

    Contracting when every Qᵢ is (the states do not interact); Lipschitz with Σᵢ |cᵢ| γᵢ when every γᵢ is known.
    """

    def __init__(self, operators: Sequence, weights: Sequence[float]):
        self.operators, self.weights = list(operators), [float(w) for w in weights]
        self.input_dim, self.output_dim = self.operators[0].input_dim, self.operators[0].output_dim
        bounds = [getattr(op, "lipschitz_bound", None) for op in self.operators]
        self.lipschitz_bound = (None if any(b is None for b in bounds)
                                else sum(abs(w) * b for w, b in zip(self.weights, bounds)))

    def rollout(self, v_seq: torch.Tensor, dtype=None) -> torch.Tensor:
        """Σᵢ cᵢ·Qᵢ's output sequence (B, T, p) from zero states (needs every ``Qᵢ.rollout``)."""
        return sum(w * op.rollout(v_seq, dtype) for op, w in zip(self.operators, self.weights))

    def numpy_stepper(self):
        return _combined([op.numpy_stepper() for op in self.operators], self.weights)

    def initial_state(self, batch, dtype, device=None):
        return [op.initial_state(batch, dtype, device) for op in self.operators]

    def stepper(self, dtype):
        return _combined([op.stepper(dtype) for op in self.operators], self.weights)


def _combined(steppers, weights):
    """One step of Σᵢ cᵢ·Qᵢ from the steppers of the Qᵢ (torch or numpy alike)."""
    def f(states, v):
        new, out = [], 0.0
        for fi, si, wi in zip(steppers, states, weights):
            s, y = fi(si, v)
            new.append(s)
            out = out + wi * y
        return new, out
    return f


def _orthogonal(M, d: int, name: str) -> np.ndarray:
    """``M`` as a float64 array, checked to be an orthogonal d × d matrix (ValueError naming it otherwise)."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (d, d) or not np.allclose(M.T @ M, np.eye(d), atol=1e-12):
        raise ValueError(f"{name} must be an orthogonal {d} × {d} matrix")
    return M


class FramedOperator:
    """``y = P_out · Q(P_in · v)``: an operator seen in another frame, ``P_in`` (m × m) and ``P_out`` (p × p)
    orthogonal.

    Why: a plant symmetric under a reflection or rotation S gives, from any Q, its image under S (e.g. the
    quadrotor's mirror image y → −y, :func:`quad.ngtc.mirror_operator`). Orthogonal maps keep every guarantee:
    Q's state update is untouched (contraction in the state, uniformly in the input, holds as it did) and
    ``|P_out (Q(P_in v) − Q(P_in v'))| = |Q(P_in v) − Q(P_in v')| ≤ γ |v − v'|``: the Lipschitz bound is Q's.

    >>> op = FramedOperator(ZeroOperator(2, 1), np.diag([1.0, -1.0]), -np.eye(1))
    >>> op.lipschitz_bound, op.input_dim, op.output_dim
    (0.0, 2, 1)
    """

    def __init__(self, operator, input_map, output_map):
        self.operator = operator
        self.input_dim, self.output_dim = operator.input_dim, operator.output_dim
        self.input_map = _orthogonal(input_map, self.input_dim, "input_map")
        self.output_map = _orthogonal(output_map, self.output_dim, "output_map")
        self.lipschitz_bound = getattr(operator, "lipschitz_bound", None)

    def _maps(self, dtype, device=None):
        return (torch.as_tensor(self.input_map, dtype=dtype, device=device),
                torch.as_tensor(self.output_map, dtype=dtype, device=device))

    def initial_state(self, batch, dtype, device=None):
        return self.operator.initial_state(batch, dtype, device)

    def stepper(self, dtype):
        f = self.operator.stepper(dtype)

        P_in, P_out = self._maps(dtype)   # once per stepper, as the REN's explicit model is

        def step(state, v):
            state, y = f(state, v @ P_in.T)
            return state, y @ P_out.T
        return step

    def rollout(self, v_seq: torch.Tensor, dtype=None) -> torch.Tensor:
        """The framed operator's output sequence (B, T, p) from a zero state (needs ``operator.rollout``)."""
        P_in, P_out = self._maps(dtype or v_seq.dtype, v_seq.device)
        return self.operator.rollout(v_seq.to(P_in.dtype) @ P_in.T, dtype) @ P_out.T

    def numpy_stepper(self):
        f = self.operator.numpy_stepper()

        def step(state, v):
            state, y = f(state, v @ self.input_map.T)
            return state, y @ self.output_map.T
        return step

    def linear_core(self):
        """The inner operator's :meth:`RENOperator.linear_core` with the frame's maps folded into S_in, S_out."""
        S_in, core, S_out = self.operator.linear_core()
        return S_in @ self.input_map, core, self.output_map @ S_out


class GroupAverageOperator:
    """``y = (1/k) Σⱼ P_out,j · Q(P_in,j · v)``: Q averaged over k orthogonal changes of frame (e.g. a symmetry
    group of the plant: the identity and a reflection), one copy of Q's state per frame.

    If the maps form a group that the plant, base controller and features respect, the loop with this operator is
    exactly equivariant under it, whatever Q is. The guarantees carry over: the k states do not interact (each
    contracts as Q's does), and the average of k maps each Lipschitz with γ is Lipschitz with γ. The k copies run
    as one batch of k·B through Q (one kernel call per step when deployed; one rollout in training).
    Same outputs as ``ParallelOperator([FramedOperator(Q, P_in,j, P_out,j) …], [1/k] * k)``, faster (tested).

    >>> op = GroupAverageOperator(ZeroOperator(2, 1), [(np.eye(2), np.eye(1)), (np.diag([1.0, -1.0]), -np.eye(1))])
    >>> op.lipschitz_bound, op.k
    (0.0, 2)
    """

    def __init__(self, operator, maps):
        self.operator = operator
        self.input_dim, self.output_dim = operator.input_dim, operator.output_dim
        if not maps:
            raise ValueError("a group average needs at least one pair of maps")
        self.k = len(maps)
        self.lipschitz_bound = getattr(operator, "lipschitz_bound", None)
        self._P_in = np.stack([_orthogonal(a, self.input_dim, "input_map") for a, _ in maps])     # (k, m, m)
        self._P_out = np.stack([_orthogonal(b, self.output_dim, "output_map") for _, b in maps])  # (k, p, p)

    def initial_state(self, batch, dtype, device=None):
        return self.operator.initial_state(self.k * batch, dtype, device)

    def _spread(self, v, P_in):          # (B, …, m) → (k·B, …, m), frame-major
        return torch.cat([v @ P.T for P in P_in])

    def _gather(self, y, P_out):         # (k·B, …, p) → (B, …, p): the average of the outputs seen back
        return sum(Y @ P.T for Y, P in zip(y.chunk(self.k), P_out)) / self.k

    def stepper(self, dtype):
        f = self.operator.stepper(dtype)

        P_in, P_out = (torch.as_tensor(M, dtype=dtype) for M in (self._P_in, self._P_out))   # once per stepper

        def step(state, v):
            state, y = f(state, self._spread(v, P_in))
            return state, self._gather(y, P_out)
        return step

    def rollout(self, v_seq: torch.Tensor, dtype=None) -> torch.Tensor:
        """The averaged operator's output sequence (B, T, p) from zero states (needs ``operator.rollout``)."""
        dt = dtype or v_seq.dtype
        P_in, P_out = (torch.as_tensor(M, dtype=dt, device=v_seq.device) for M in (self._P_in, self._P_out))
        return self._gather(self.operator.rollout(self._spread(v_seq.to(dt), P_in), dtype), P_out)

    def numpy_stepper(self):
        f, k = self.operator.numpy_stepper(), self.k
        m, p = self.input_dim, self.output_dim
        spread_T = np.ascontiguousarray(self._P_in.reshape(k * m, m).T)              # v ↦ [P_in,j v]ⱼ
        gather_T = np.ascontiguousarray(np.concatenate(list(self._P_out), 1).T / k)  # [yⱼ]ⱼ ↦ Σ P_out,j yⱼ / k

        def step(state, v):             # v (B, m), state (k·B, n) frame-major; two small products per step
            B = v.shape[0]
            state, y = f(state, (v @ spread_T).reshape(B, k, m).transpose(1, 0, 2).reshape(k * B, m))
            return state, y.reshape(k, B, p).transpose(1, 0, 2).reshape(B, k * p) @ gather_T
        return step

    def linear_core(self):
        """The inner operator's :meth:`RENOperator.linear_core` run on the k frames: S_in stacks the inner S_in
        after each P_in,j, S_out averages each P_out,j after the inner S_out (the core steps k times the
        inner's instances, frame-major, as :meth:`initial_state` lays out the states)."""
        S_in, core, S_out = self.operator.linear_core()
        if S_in.shape[0] != self.input_dim:   # a core of several instances: its state layout is not frame-major
            raise NotImplementedError("a group average of an operator with a core of several instances")
        return (np.concatenate([S_in @ P for P in self._P_in]), core,
                np.concatenate([P @ S_out for P in self._P_out], axis=1) / self.k)


class LowPassInputOperator:
    """``y_t = Q(w_t)`` with the first ``channels`` inputs low-pass filtered: w_t = [f_t, v_t[channels:]],
    f_t = ρ f_{t−1} + (1 − ρ) v_t[:channels], f_{−1} = 0, pole ρ ∈ [0, 1).

    The filter is linear, time-invariant and has no parameters. Its guarantees, which carry Q's: it contracts at the
    rate ρ, and its incremental ℓ2 gain is its H∞ norm, (1 − ρ)/(1 − ρ) = 1 (at zero frequency; every input is
    passed with gain ≤ 1). So the cascade contracts (a contracting system driven by a contracting one; the
    filter's state does not depend on Q's), and ``|y − y'|ℓ2 ≤ γ |w − w'|ℓ2 ≤ γ |v − v'|ℓ2``: the Lipschitz
    bound is Q's. ``verify.certify`` certifies Q; these two facts are what extend it to the cascade (tested:
    the gain on random signals, the step response, agreement of every path).
    Why: in a Youla loop the surprise channel is a feedback; beyond an actuator limit its high-frequency content
    is what a learnt Q answers with its largest pushes (``docs/ngtc_experiments.md``, *A low-pass on the
    surprise*). ``pole = τ / (τ + dt)`` is the backward-Euler image of 1 / (τ s + 1).

    >>> op = LowPassInputOperator(ZeroOperator(3, 1), channels=2, pole=0.5)
    >>> op.lipschitz_bound, op.channels, op.pole
    (0.0, 2, 0.5)
    """

    def __init__(self, operator, channels: int, pole: float):
        self.operator = operator
        self.input_dim, self.output_dim = operator.input_dim, operator.output_dim
        if not 0 < int(channels) <= self.input_dim:
            raise ValueError(f"channels must be in 1..{self.input_dim}, got {channels}")
        if not 0.0 <= float(pole) < 1.0:
            raise ValueError(f"the filter's pole must be in [0, 1), got {pole}")
        self.channels, self.pole = int(channels), float(pole)
        self.lipschitz_bound = getattr(operator, "lipschitz_bound", None)

    def initial_state(self, batch, dtype, device=None):
        return (self.operator.initial_state(batch, dtype, device),
                torch.zeros(batch, self.channels, dtype=dtype, device=device))

    def _step(self, g, cat):
        """One step of the cascade around the inner operator's step ``g`` (torch or numpy alike, by ``cat``)."""
        d, rho = self.channels, self.pole

        def step(state, v):
            q_state, f_prev = state
            f = rho * f_prev + (1.0 - rho) * v[:, :d]
            q_state, y = g(q_state, cat([f, v[:, d:]]))
            return (q_state, f), y
        return step

    def stepper(self, dtype):
        return self._step(self.operator.stepper(dtype), lambda parts: torch.cat(parts, dim=1))

    def filter_sequence(self, v_seq: torch.Tensor) -> torch.Tensor:
        """(B, T, m) → (B, T, m): what Q is shown along the input sequence ``v_seq``, from a zero filter state."""
        d, rho = self.channels, self.pole
        out, f = [], torch.zeros_like(v_seq[:, 0, :d])
        for t in range(v_seq.shape[1]):
            f = rho * f + (1.0 - rho) * v_seq[:, t, :d]
            out.append(f)
        return torch.cat([torch.stack(out, 1), v_seq[:, :, d:]], dim=2)

    def rollout(self, v_seq: torch.Tensor, dtype=None) -> torch.Tensor:
        """The output sequence (B, T, p) from zero states (needs ``operator.rollout``)."""
        return self.operator.rollout(self.filter_sequence(v_seq.to(dtype or v_seq.dtype)), dtype)

    def numpy_stepper(self):
        return self._step(self.operator.numpy_stepper(), lambda parts: np.concatenate(parts, axis=1))

    def linear_core(self):
        """The inner operator's :meth:`RENOperator.linear_core` with the filter moved into the core's REN: each of
        the core's k instances is :func:`ren.with_input_low_pass` of the inner REN — one explicit model of state
        n + ``channels`` stepped by the same compiled kernel, so the filter costs no operation of its own per step.
        That is this operator whenever S_in maps v's first ``channels`` entries to each instance's first
        ``channels`` and the rest to the rest (one pole on every filtered channel commutes with any such map: the
        frames of :func:`quad.ngtc.symmetrised` are of this kind). NotImplementedError otherwise, or for a core
        that is not a REN stepper — a deployment then runs the plain path."""
        from ren.explicit import NumpyStepper, with_input_low_pass
        S_in, core, S_out = self.operator.linear_core()
        m, d = self.input_dim, self.channels
        blocks = S_in.reshape(-1, m, m)
        if np.any(blocks[:, :d, d:]) or np.any(blocks[:, d:, :d]):
            raise NotImplementedError("a low-pass behind maps that mix filtered and unfiltered inputs")
        if not isinstance(core, NumpyStepper):
            raise NotImplementedError("a low-pass in front of a core that is not a REN stepper")
        return S_in, NumpyStepper(with_input_low_pass(core.explicit, d, self.pole), core.weights), S_out
