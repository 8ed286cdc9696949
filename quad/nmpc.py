"""NMPC baseline (Sun et al.; Agilicious defaults) by real-time iteration in CasADi with hpipm.

Model: the rigid body of :mod:`quad.dynamics` without drag or motor lag, state [p, q, v, Ω] (13),
input the four rotor thrusts; horizon N = 20, stage dt = 50 ms, one RK4 step per stage.
Cost Σ ‖W^{1/2}(y_k − y_ref,k)‖² + terminal, y = [p, e_q, v, Ω, u] with weights
Q_p = (200, 200, 500), Q_q = (5, 5, 200), Q_v = 1, Q_Ω = 1, R_u = 6 per rotor;
e_q = [w x − y z, w y + x z, z]/√(w² + z² + 10⁻³) of q_e = q⁻¹ ⊗ q_ref.
Constraints 0 ≤ u ≤ u_max, |Ω| ≤ (10, 10, 4) rad/s.

Solver: one SQP iteration per control step (RTI) with the Gauss-Newton Hessian 2 JᵣᵀJᵣ, written
directly — one CasADi function returns the QP data (H, gradient, gap Jacobian, gaps) and one hpipm
call (``speed_abs`` mode) solves it. The QP-data function is generated as C and compiled with
the system compiler once, cached outside the repository (``$NGTC_CACHE_DIR``, default
``~/.cache/ngtc/nmpc``); without a compiler it runs interpreted (slower, same answers).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import _xp as xp
from .dynamics import rigid_body_rhs
from .params import QuadParams

__all__ = ["NMPC", "NMPCWeights"]

NX, NU = 13, 4


class NMPCWeights:
    """The NMPC's stage weights (the paper's Table I) and its body-rate bounds [rad/s]: position, attitude (error
    quaternion vector part), velocity, body rate, rotor thrust."""
    Q_p = (200.0, 200.0, 500.0)
    Q_q = (5.0, 5.0, 200.0)
    Q_v = (1.0, 1.0, 1.0)
    Q_w = (1.0, 1.0, 1.0)
    R_u = (6.0, 6.0, 6.0, 6.0)
    omega_max = (10.0, 10.0, 4.0)


def _quat_err(q, qr):
    """e_q of q_e = q⁻¹ ⊗ q_r (components)."""
    w0, x0, y0, z0 = q[0], -q[1], -q[2], -q[3]
    w1, x1, y1, z1 = qr[0], qr[1], qr[2], qr[3]
    w = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
    x = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1
    y = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1
    z = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1
    s = ca.sqrt(w * w + z * z + 1e-3)
    return ca.vertcat(w * x - y * z, w * y + x * z, z) / s


class NMPC:
    """Real-time-iteration NMPC; ``u = nmpc.control(x17, t, trajectory)`` (plant state of
    :mod:`quad.dynamics`, time s, a :class:`quad.trajectories.Trajectory`)."""

    def __init__(self, params: QuadParams = QuadParams(), horizon: int = 20, stage_dt: float = 0.05,
                 weights=NMPCWeights, compile: bool = True):
        self.params, self.N, self.h, self.wts = params, horizon, stage_dt, weights
        self._build(compile)
        self.reset()

    # -- problem ------------------------------------------------------------------------------
    def _f(self, x, u):
        par = self.params
        G = par.allocation
        q, v, w = [x[3 + i] for i in range(4)], [x[7 + i] for i in range(3)], [x[10 + i] for i in range(3)]
        T = u[0] + u[1] + u[2] + u[3]
        tau = [sum(G[i + 1, j] * u[j] for j in range(4)) for i in range(3)]
        dp, dv, dq, dw = rigid_body_rhs(v, q, w, T, tau, par, drag=False)
        return ca.vertcat(*dp, *dq, *dv, *dw)

    def _F(self, x, u):
        h = self.h
        k1 = self._f(x, u)
        k2 = self._f(x + 0.5 * h * k1, u)
        k3 = self._f(x + 0.5 * h * k2, u)
        k4 = self._f(x + h * k3, u)
        return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)

    def _residual(self, x, u, ref, terminal=False):
        W = self.wts
        sq = lambda a: np.sqrt(np.asarray(a, dtype=float))  # noqa: E731
        r = [sq(W.Q_p) * (x[0:3] - ref[0:3]), sq(W.Q_q) * _quat_err(x[3:7], ref[3:7]),
             sq(W.Q_v) * (x[7:10] - ref[7:10]), sq(W.Q_w) * (x[10:13] - ref[10:13])]
        if not terminal:
            r.append(sq(W.R_u) * (u - ref[13:17]))
        return ca.vertcat(*r)

    def _build(self, compile: bool):
        N = self.N
        xs = [ca.SX.sym(f"x{k}", NX) for k in range(N + 1)]
        us = [ca.SX.sym(f"u{k}", NU) for k in range(N)]
        refs = ca.SX.sym("ref", 17, N + 1)
        w = []
        for k in range(N):
            w += [xs[k], us[k]]
        w.append(xs[N])
        w = ca.vertcat(*w)
        F = ca.Function("F", [xs[0], us[0]], [self._F(xs[0], us[0])])
        gaps, res = [], []
        for k in range(N):
            gaps.append(F(xs[k], us[k]) - xs[k + 1])
            res.append(self._residual(xs[k], us[k], refs[:, k]))
        res.append(self._residual(xs[N], None, refs[:, N], terminal=True))
        g, r = ca.vertcat(*gaps), ca.vertcat(*res)
        Jr, Jg = ca.jacobian(r, w), ca.jacobian(g, w)
        H = 2 * ca.mtimes(Jr.T, Jr)
        grad = 2 * ca.mtimes(Jr.T, r)
        fun = ca.Function("nmpc_rti", [w, refs], [H, grad, Jg, g])
        self.nw = w.shape[0]
        self._fun = self._compiled(fun) if compile else fun
        opts = {"N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [0] * (N + 1),
                "hpipm": {"mode": "speed_abs", "iter_max": 50}, "print_problem": False, "error_on_fail": False}
        self._qp = ca.conic("qp", "hpipm", {"h": H.sparsity(), "a": Jg.sparsity()}, opts)
        # bounds on the variables (absolute), turned into step bounds each call
        lb, ub = np.full(self.nw, -np.inf), np.full(self.nw, np.inf)
        om = np.asarray(self.wts.omega_max)
        for k in range(N + 1):
            o = k * (NX + NU)
            lb[o + 10:o + 13], ub[o + 10:o + 13] = -om, om
            if k < N:
                lb[o + NX:o + NX + NU], ub[o + NX:o + NX + NU] = 0.0, self.params.u_max
        self._lb, self._ub = lb, ub
        self.compiled = compile and not isinstance(self._fun, ca.Function) or getattr(self, "_is_external", False)

    def _compiled(self, fun: ca.Function):
        from .codegen import compile_casadi
        ext, ok = compile_casadi(fun, "nmpc", flags=("-O1",))
        self._is_external = ok
        return ext

    # -- references ---------------------------------------------------------------------------
    def references(self, t: float, traj, q_now: np.ndarray) -> np.ndarray:
        """(17, N+1) stage references [p, q, v, Ω, u] from the flat outputs at t + k·h: attitude from
        the thrust direction and heading (sign aligned with the current attitude), Ω_ref = 0,
        u_ref = the collective thrust spread evenly."""
        par = self.params
        ts = t + self.h * np.arange(self.N + 1)
        s = traj.sample(ts)   # any trajectory with sample(t): p, v, a, yaw (…)
        F = par.mass * (s["a"] + np.array([0.0, 0.0, par.gravity]))
        Tn = np.linalg.norm(F, axis=1)
        z = F / Tn[:, None]
        yc = np.stack([-np.sin(s["yaw"]), np.cos(s["yaw"]), np.zeros_like(s["yaw"])], 1)
        x = xp.cross(yc, z)   # row-wise, product by product as np.cross (the same bits), without its axis handling
        x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)
        y = xp.cross(z, x)
        from .dfbc import quat_from_rotation
        q = quat_from_rotation(x, y, z)
        prev = q_now
        for k in range(len(q)):  # continuity of sign along the horizon
            if q[k] @ prev < 0:
                q[k] = -q[k]
            prev = q[k]
        ref = np.zeros((17, self.N + 1))
        ref[0:3] = s["p"].T
        ref[3:7] = q.T
        ref[7:10] = s["v"].T
        ref[13:17] = np.clip(Tn / 4.0, 0.0, par.u_max)[None, :]
        return ref

    # -- control ------------------------------------------------------------------------------
    def reset(self):
        self._w = None

    @staticmethod
    def to_nmpc_state(x17: np.ndarray) -> np.ndarray:
        return np.concatenate([x17[0:3], x17[6:10], x17[3:6], x17[10:13]])

    def _initial_guess(self, x13):
        hover = self.params.mass * self.params.gravity / 4
        w = np.zeros(self.nw)
        for k in range(self.N + 1):
            o = k * (NX + NU)
            w[o:o + NX] = x13
            if k < self.N:
                w[o + NX:o + NX + NU] = hover
        return w

    def control(self, x17: np.ndarray, t: float, traj) -> np.ndarray:
        x13 = self.to_nmpc_state(np.asarray(x17, dtype=np.float64))
        if self._w is None:
            self._w = self._initial_guess(x13)
        w = self._w
        ref = self.references(t, traj, x13[3:7])
        H, g, A, gap = self._fun(w, ref)
        lbx, ubx = self._lb - w, self._ub - w
        lbx[:NX] = ubx[:NX] = x13 - w[:NX]  # the measured state is fixed
        gap = np.asarray(gap).ravel()
        sol = self._qp(h=H, g=g, a=A, lba=-gap, uba=-gap, lbx=lbx, ubx=ubx)
        dw = np.asarray(sol["x"]).ravel()
        if not np.all(np.isfinite(dw)):
            dw = np.zeros_like(w)
        self._w = w + dw
        u = self._w[NX:NX + NU]
        return np.clip(u, 0.0, self.params.u_max)
