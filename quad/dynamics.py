"""Quadrotor dynamics: one set of equations, evaluated by numpy, torch (batched, differentiable)
or CasADi (the NMPC model).

State ξ (17) = [p (3), v (3), q (4, scalar first), Ω (3), rotor thrusts (4)]:

    ṗ = v
    v̇ = (T R(q) e_z + R(q) f_aero + f_ext) / m − g e_z
    q̇ = ½ q ⊗ [0; Ω]
    Ω̇ = J⁻¹ (τ + τ_ext − Ω × JΩ)
    u̇ = (u_cmd − u) / τ_mot,  [T; τ] = G u

f_aero (body frame, Sun et al. eq. 9) = [−k_dx v_Bx, −k_dy v_By, −k_dz v_Bz + k_h (v_Bx² + v_By²)],
v_B = Rᵀ v. Fixed-step RK4 at ``params.dt``, quaternion renormalised after each step. The equations
are written on components (lists of scalars or of batched columns) so the same code runs in every
backend.
"""
from __future__ import annotations

import functools
from dataclasses import replace
from typing import Optional, Sequence

import numpy as np
import torch

from . import _xp as xp
from .params import QuadParams

__all__ = ["STATE_DIM", "rotation_components", "rigid_body_rhs", "QuadDynamics", "FastDynamics", "hover_state",
           "mirror_state_matrix"]

STATE_DIM = 17


def rotation_components(qw, qx, qy, qz):
    """Rows of R(q) (body → world) as nested lists of component expressions."""
    return [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
            [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
            [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)]]


def rigid_body_rhs(v, q, w, T, tau, par: QuadParams, drag: bool = True, f_ext=(0.0, 0.0, 0.0),
                   tau_ext=(0.0, 0.0, 0.0), drag_coeffs=None):
    """Derivatives (ṗ, v̇, q̇, Ω̇) as component lists; inputs are component lists too. ``drag_coeffs``
    (k_x, k_y, k_z, k_h), when given, replace ``par.drag`` and ``par.drag_h`` (e.g. as symbolic inputs)."""
    qw, qx, qy, qz = q
    R = rotation_components(qw, qx, qy, qz)
    m, g = par.mass, par.gravity
    fb = [0.0, 0.0, T]
    if drag:
        vb = [R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2] for i in range(3)]  # Rᵀ v
        kx, ky, kz, kh = (*par.drag, par.drag_h) if drag_coeffs is None else drag_coeffs
        fb = [-kx * vb[0], -ky * vb[1], -kz * vb[2] + kh * (vb[0] * vb[0] + vb[1] * vb[1]) + T]
    acc = [(R[i][0] * fb[0] + R[i][1] * fb[1] + R[i][2] * fb[2] + f_ext[i]) / m for i in range(3)]
    acc[2] = acc[2] - g
    wx, wy, wz = w
    dq = [0.5 * (-qx * wx - qy * wy - qz * wz), 0.5 * (qw * wx + qy * wz - qz * wy),
          0.5 * (qw * wy - qx * wz + qz * wx), 0.5 * (qw * wz + qx * wy - qy * wx)]
    Jx, Jy, Jz = par.inertia
    dw = [(tau[0] + tau_ext[0] - (wy * Jz * wz - wz * Jy * wy)) / Jx,
          (tau[1] + tau_ext[1] - (wz * Jx * wx - wx * Jz * wz)) / Jy,
          (tau[2] + tau_ext[2] - (wx * Jy * wy - wy * Jx * wx)) / Jz]
    return list(v), acc, dq, dw


def mirror_state_matrix() -> np.ndarray:
    """(17, 17) signed permutation S: the vehicle's state reflected in the x–z plane (y → −y).

    p, v: y negated; q (scalar first): R → M R M with M = diag(1, −1, 1), i.e. (w, −x, y, −z); Ω, a
    pseudo-vector in the body frame: (−Ω_x, Ω_y, −Ω_z); rotor thrusts: left and right swapped (front-left ↔
    front-right, rear-right ↔ rear-left of the X layout, whose spin senses the swap also exchanges, so the yaw
    torque changes sign as a reflected Ω_z needs). The equations are symmetric under S when the reference is
    reflected with :func:`quad.trajectories.mirrored` (tested: DFBC's closed loop maps to S times itself).

    >>> S = mirror_state_matrix(); bool(np.allclose(S @ S, np.eye(17)))
    True
    """
    sign = np.array([1, -1, 1] * 2 + [1, -1, 1, -1] + [-1, 1, -1] + [1] * 4, dtype=np.float64)
    perm = np.array(list(range(13)) + [14, 13, 16, 15])
    S = np.zeros((STATE_DIM, STATE_DIM))
    S[np.arange(STATE_DIM), perm] = sign
    return S


def hover_state(params: QuadParams, position=(0.0, 0.0, 0.0), batch: Optional[int] = None, dtype=torch.float64):
    """Hover at ``position`` with the rotor thrusts that balance gravity. numpy (17,) or torch (B, 17)."""
    x = np.zeros(STATE_DIM)
    x[0:3] = position
    x[6] = 1.0
    x[13:17] = params.mass * params.gravity / 4.0
    if batch is None:
        return x
    return torch.as_tensor(x, dtype=dtype).repeat(batch, 1)


class QuadDynamics:
    """RK4 integration of the 17-state model, batched torch (``step``) and single-instance numpy
    (``step_numpy``), both from :func:`rigid_body_rhs`.

    ``u_cmd`` are commanded rotor thrusts [N], clipped to [0, u_max]; ``f_ext`` (world, N) and
    ``tau_ext`` (body, N·m) default to the parameters' constant external force and torque. A float64 CPU
    batch that needs no gradient steps through generated C of :meth:`step_symbolic` (same answer, a fraction of
    torch's per-operation overhead); ``use_generated_c = False`` keeps it in torch.
    """

    state_dim, input_dim = STATE_DIM, 4
    supports_numpy = True

    def __init__(self, params: QuadParams = QuadParams(), drag: bool = True, motor_lag: bool = True):
        self.params, self.drag, self.motor_lag = params, drag, motor_lag
        self.dt = params.dt
        self.G = params.allocation

    # -- the derivative on component lists --------------------------------------------------------
    def _deriv(self, comps: Sequence, u_cmd: Sequence, f_ext, tau_ext, drag_coeffs=None):
        par = self.params
        v, q, w, ur = comps[3:6], comps[6:10], comps[10:13], comps[13:17]
        G = self.G
        T = ur[0] + ur[1] + ur[2] + ur[3]
        tau = [G[i + 1, 0] * ur[0] + G[i + 1, 1] * ur[1] + G[i + 1, 2] * ur[2] + G[i + 1, 3] * ur[3] for i in range(3)]
        dp, dv, dq, dw = rigid_body_rhs(v, q, w, T, tau, par, self.drag, f_ext, tau_ext, drag_coeffs)
        if self.motor_lag:
            du = [(u_cmd[i] - ur[i]) / par.tau_mot for i in range(4)]
        else:
            du = [0.0 * ur[i] for i in range(4)]
        return dp + dv + dq + dw + du

    def _externals(self, f_ext, tau_ext):
        p = self.params
        return (p.external_force if f_ext is None else f_ext), (p.external_torque if tau_ext is None else tau_ext)

    # -- batched torch ----------------------------------------------------------------------------
    def step(self, x: torch.Tensor, u_cmd: torch.Tensor, d: Optional[torch.Tensor] = None, f_ext=None, tau_ext=None):
        """x (B, 17), u_cmd (B, 4) → x⁺ (B, 17); ``d`` an additive state disturbance (youla contract).

        ``f_ext`` / ``tau_ext``: (3,) sequences or (B, 3) tensors. numpy arrays go row by row
        through :meth:`step_numpy` (single-instance deployment).
        """
        if isinstance(x, np.ndarray):
            xn = np.stack([self.step_numpy(xi, ui, f_ext, tau_ext) for xi, ui in zip(x, np.asarray(u_cmd))])
            return xn if d is None else xn + d
        if xp.is_sym(x):   # one instance traced for generated C (quad.codegen.compile_stage)
            if f_ext is not None or tau_ext is not None:
                raise ValueError("a traced step takes the parameters' external force and torque only")
            xn = xp.Sym(self.step_symbolic(x.sx, xp.Sym._raw(u_cmd)))
            return xn if d is None else xn + d
        fe, te = self._externals(f_ext, tau_ext)
        if self._batched_c_applies(x, u_cmd, fe, te):
            xn = self._step_batched_c(x, u_cmd, fe, te)
            return xn if d is None else xn + d
        generated = self._generated_gradient(x, u_cmd, fe, te)
        if generated is not None:
            # the clip stays in torch so that its derivative is torch's (1 on the bounds, which a saturated
            # allocation reaches exactly)
            dt = x.dtype
            fe, te = (e.to(dt) if isinstance(e, torch.Tensor) else torch.tensor([[float(a) for a in e]], dtype=dt)
                      for e in (fe, te))
            drag = (*self.params.drag, self.params.drag_h) if self.drag else (0.0,) * 4
            xn = generated(x, u_cmd.clamp(0.0, self.params.u_max), fe, te, torch.tensor([drag], dtype=dt))
            return xn if d is None else xn + d
        fe = [fe[:, i] for i in range(3)] if isinstance(fe, torch.Tensor) else list(fe)
        te = [te[:, i] for i in range(3)] if isinstance(te, torch.Tensor) else list(te)
        u = u_cmd.clamp(0.0, self.params.u_max)
        if not self.motor_lag:  # rotor thrusts follow the command instantly
            x = torch.cat([x[:, :13], u], dim=1)
        uc = [u[:, i] for i in range(4)]
        h = self.dt

        def f(z):
            return torch.stack(self._deriv([z[:, i] for i in range(STATE_DIM)], uc, fe, te), dim=1)

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        xn = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        q = xn[:, 6:10]
        xn = torch.cat([xn[:, :6], q / torch.linalg.norm(q, dim=1, keepdim=True), xn[:, 10:]], dim=1)
        return xn if d is None else xn + d

    # -- batched generated C, for flights without gradient ------------------------------------------
    # A float64 CPU batch that needs no gradient (flights, validation, teacher labels) steps through generated C
    # of step_symbolic — the same expression — mapped over chunks of BATCH_CHUNK rows: torch spends ~150 small
    # operations per derivative evaluation, whose overhead, not arithmetic, was 60 % of a 2-row flight's time
    # (benchmarks/bench_flight.py). ``use_generated_c = False`` keeps every step in torch.
    BATCH_CHUNK, TAIL_CHUNK = 64, 8   # rows per generated-C call; the rest of a batch goes in chunks of 8
    use_generated_c = True
    # The map is generated as a loop over one step's code. Unrolled (CasADi's ``expand``: 64 copies, 1.2 MB of C),
    # it took 32× longer to compile (20 s against 0.6 s per vehicle; the test suite builds ~20 vehicles), and its
    # flights were no faster (benchmarks/bench_flight.py, "plant_unrolled_and_dfbc_c"); the two agree bit for bit.
    unroll_batch_map = False

    def __getstate__(self):   # the compiled functions hold CasADi buffers: rebuilt (from the cache) after a copy
        state = dict(self.__dict__)
        state.pop("_batched", None)
        return state

    def _batched_c_applies(self, x, u_cmd, fe, te) -> bool:
        if not (self.use_generated_c and x.dtype == torch.float64 and x.device.type == "cpu" and x.dim() == 2):
            return False
        if torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in (x, u_cmd, fe, te)):
            return False
        return self._batched_fn(self.BATCH_CHUNK) is not None and self._batched_fn(self.TAIL_CHUNK) is not None

    def _batched_fn(self, chunk: int):
        """The generated-C step mapped over ``chunk`` rows, or None."""
        built = self.__dict__.setdefault("_batched", {})
        key = (chunk, self.unroll_batch_map)
        if key not in built:   # built once per model and chunk (None: no CasADi or no compiler)
            built[key] = None
            try:
                import casadi as ca

                from .codegen import FastFunction
                x, u, fe, te = (ca.SX.sym(n, k) for n, k in (("x", STATE_DIM), ("u", 4), ("fe", 3), ("te", 3)))
                one = ca.Function("quad_step_ext", [x, u, fe, te], [self.step_symbolic(x, u, fe, te)])
                mapped = one.map(chunk, "serial")
                fn = FastFunction(mapped.expand() if self.unroll_batch_map else mapped, "dynamics_batch")
                built[key] = fn if fn.compiled else None
            except Exception:   # noqa: BLE001 -- any failure to build leaves the torch step
                built[key] = None
        return built[key]

    def _step_batched_c(self, x, u_cmd, fe, te) -> torch.Tensor:
        from .codegen import write_chunk
        n = x.shape[0]
        # the rows go straight into the generated function's input arrays: a 2-row flight's step spent ~200 µs in
        # torch.cat, padding and copies around ~10 µs of C (benchmarks/bench_flight.py)
        cols = [x.detach().to(torch.float64).reshape(n, STATE_DIM).numpy(),
                u_cmd.detach().to(torch.float64).reshape(n, 4).numpy()]
        for e in (fe, te):
            e = e.detach().to(torch.float64).numpy() if isinstance(e, torch.Tensor) else np.array([float(a) for a in e])
            cols.append(e.reshape(-1, 3))   # (n, 3), or (1, 3) that every row shares
        out = np.empty((n, STATE_DIM))
        s0 = 0
        while s0 < n:
            C = self.BATCH_CHUNK if n - s0 >= self.BATCH_CHUNK else self.TAIL_CHUNK
            fn = self._batched_fn(C)
            k = min(C, n - s0)
            write_chunk(fn, cols, s0, k, C)
            fn.trigger()
            out[s0:s0 + k] = fn.output_array(0).reshape(C, STATE_DIM)[:k]
            s0 += k
        return torch.from_numpy(out)

    # -- batched generated C with a gradient, for training rollouts ---------------------------------
    # A CPU batch (float32 or float64) whose state or command asks for a gradient steps through generated C of
    # step_symbolic with its vector-Jacobian product (reverse mode of the same expression, also generated C),
    # evaluated in float64: the torch step's ~600 small operations per RK4 step, and as many in its backward,
    # were most of a training iteration (benchmarks/bench_train.py). The drag coefficients are inputs, so the
    # training plant's drag randomisation (a new model each iteration) reuses one compiled pair.
    def _generated_gradient(self, x, u_cmd, fe, te):
        """The generated-C step with its vector-Jacobian product where this batch can use it, else None."""
        if not (self.use_generated_c and isinstance(u_cmd, torch.Tensor) and x.device.type == "cpu" and x.dim() == 2
                and x.dtype in (torch.float32, torch.float64) and u_cmd.dtype == x.dtype):
            return None
        if not (torch.is_grad_enabled() and (x.requires_grad or u_cmd.requires_grad)):
            return None
        if any(isinstance(t, torch.Tensor) and t.requires_grad for t in (fe, te)):
            return None
        return _gradient_function(self)

    # -- single instance numpy --------------------------------------------------------------------
    def step_numpy(self, x: np.ndarray, u_cmd: np.ndarray, f_ext=None, tau_ext=None) -> np.ndarray:
        """x (17,), u_cmd (4,) → x⁺ (17,), float64 (same equations, scalar arithmetic).

        Rows x (B, 17), u_cmd (B, 4) step together, each exactly as it would step alone (the same operations
        element by element; ``f_ext`` / ``tau_ext`` (3,) are shared by every row)."""
        fe, te = self._externals(f_ext, tau_ext)
        fe, te = [float(a) for a in fe], [float(a) for a in te]
        u = np.clip(np.asarray(u_cmd, dtype=np.float64), 0.0, self.params.u_max)
        x = np.asarray(x, dtype=np.float64)
        rows = x.ndim == 2
        if rows:   # component-major (17, B): each component a row of B values, as the scalar path's floats
            x, u = x.T, u.T
        if not self.motor_lag:
            x = np.concatenate([x[:13], u])
        uc = list(u) if rows else [float(a) for a in u]
        h = self.dt

        def f(z):
            return np.array(self._deriv(list(z) if rows else z.tolist(), uc, fe, te))

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        xn = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        q = xn[6:10]
        # |q|² summed in one stated order, for a row alone and in a batch alike (the same bits as the 4-vector dot
        # product this replaced, measured on 2·10⁵ random quaternions here; a BLAS may sum in another order)
        xn[6:10] = q / np.sqrt(((q[0] * q[0] + q[1] * q[1]) + q[2] * q[2]) + q[3] * q[3])
        return xn.T.copy() if rows else xn

    # -- symbolic (CasADi), for generated C -------------------------------------------------------
    def step_symbolic(self, x, u_cmd, f_ext=None, tau_ext=None, drag_coeffs=None, clamp: bool = True):
        """x (SX 17), u_cmd (SX 4) → x⁺ (SX 17): :meth:`step_numpy` as an expression, with the
        parameters' constant external force and torque, or ``f_ext`` / ``tau_ext`` (SX 3) as inputs;
        ``drag_coeffs`` (SX 4: k_x, k_y, k_z, k_h) in place of the parameters' drag; ``clamp=False`` for a
        command already clipped to [0, u_max] (the gradient path clips in torch, with torch's derivative)."""
        import casadi as ca
        if f_ext is None and tau_ext is None:
            fe, te = self._externals(None, None)
            fe, te = [float(a) for a in fe], [float(a) for a in te]
        else:
            fe, te = [f_ext[i] for i in range(3)], [tau_ext[i] for i in range(3)]
        dc = None if drag_coeffs is None else [drag_coeffs[i] for i in range(4)]
        u = ca.fmin(ca.fmax(u_cmd, 0.0), self.params.u_max) if clamp else u_cmd
        if not self.motor_lag:
            x = ca.vertcat(x[:13], u)
        uc = [u[i] for i in range(4)]
        h = self.dt

        def f(z):
            return ca.vertcat(*self._deriv([z[i] for i in range(STATE_DIM)], uc, fe, te, dc))

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        xn = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        q = xn[6:10]
        return ca.vertcat(xn[:6], q / ca.sqrt(ca.dot(q, q)), xn[10:])

    def compiled(self) -> "FastDynamics":
        """This model's single-instance step as generated C (see :class:`FastDynamics`)."""
        return FastDynamics(self)


@functools.lru_cache(maxsize=64)
def _structure(params: QuadParams, drag: bool, motor_lag: bool) -> tuple:
    """What the generated step depends on: everything but the drag values, which are its inputs (a rollout asks at
    every step, and the training plant draws new drag values every iteration)."""
    return replace(params, drag=(0.0, 0.0, 0.0), drag_h=0.0), drag, motor_lag


def _gradient_function(model: QuadDynamics):
    """The generated-C step with its vector-Jacobian product (:class:`quad.codegen.BatchedGradientFunction`;
    inputs x, u, f_ext, tau_ext, drag coefficients; gradients to x and u) for models of ``model``'s structure
    (any drag values), or None without CasADi or a compiler."""
    from .codegen import cached_gradient_function

    def build():
        import casadi as ca
        x, u, fe, te, dc = (ca.SX.sym(n, k) for n, k in (("x", STATE_DIM), ("u", 4), ("fe", 3), ("te", 3), ("dc", 4)))
        return ca.Function("quad_step", [x, u, fe, te, dc], [model.step_symbolic(x, u, fe, te, dc, clamp=False)])

    return cached_gradient_function(("dynamics", *_structure(model.params, model.drag, model.motor_lag)), build,
                                    wrt=(0, 1), kind="dynamics_grad")


class FastDynamics:
    """One-instance RK4 step of a :class:`QuadDynamics` as generated C (:mod:`quad.codegen`), with
    the parameters' constant external force and torque. ``step(x, u, d=None)`` takes (17,) or
    (1, 17) and answers in the same shape; agrees with :meth:`QuadDynamics.step_numpy` to rounding."""

    state_dim, input_dim = STATE_DIM, 4
    supports_numpy = True

    def __init__(self, model: QuadDynamics):
        import casadi as ca

        from .codegen import FastFunction
        self.params, self.dt = model.params, model.dt
        x, u = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", 4)
        self._f = FastFunction(ca.Function("quad_step", [x, u], [model.step_symbolic(x, u)]), "dynamics")
        self.compiled = self._f.compiled

    def step(self, x, u_cmd, d=None):
        x = np.asarray(x)
        xn = self._f(x, u_cmd)[0]
        if x.ndim == 2:
            if x.shape[0] != 1:
                raise ValueError("FastDynamics steps one instance; use QuadDynamics for batches")
            xn = xn[None]
        return xn if d is None else xn + d
