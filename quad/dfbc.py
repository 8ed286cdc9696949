"""Differential-flatness-based controller (DFBC), the base controller of NGTC.

1. a_PD = K_x (p_ref − p) + K_v (v_ref − v) + a_ref
2. F = m (a_PD + a_Q + g e_z): T_des = F·z_B (projection on the current body z), z_des = F/‖F‖
3. R_des from heading ψ_ref: x_des ∝ y_C × z_des, y_C = [−sin ψ, cos ψ, 0]
4. tilt-prioritised attitude law (Brescianini & D'Andrea): q_e = q⁻¹ ⊗ q_des = (w, x, y, z),
   Ω_att = 2/√(w² + z²) · diag(k_xy, k_xy, k_z) · [w x − y z, w y + x z, sgn(w) z]
5. rate feed-forward from jerk: h = (m/T)(j − (z_B·j) z_B), Ω_ff = [−h·y_B, h·x_B, ψ̇ (e_z·z_B)],
   with T floored at ``FF_THRUST_FLOOR``·m·g
6. rate loop: τ = J K_Ω (Ω_att + Ω_ff − Ω) + Ω × JΩ
7. exact box-QP allocation (:class:`quad.allocation.BoxAllocator`).

Reference r (B, 14) = [p (3), v (3), a (3), j (3), ψ, ψ̇]. ``a`` (B, 3) is the added acceleration
a_Q (m/s², world frame) of NGTC. One implementation for numpy and torch (see ``quad._xp``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import _xp as xp
from .allocation import BoxAllocator
from .params import QuadParams

__all__ = ["DFBC", "DFBCGains", "FastDFBC", "REF_DIM", "quat_from_rotation", "quat_mul", "quat_conj"]

REF_DIM = 14


FF_THRUST_FLOOR = 0.25  # fraction of m·g: the thrust below which the rate feed-forward stops growing


@dataclass(frozen=True)
class DFBCGains:
    """Gains. Position (18, 8) and k_z = 3 are the reference's. Its attitude gain k_xy = 150 with a
    rate loop K_Ω = (20, 20, 8) diverges at 100 Hz (measured: the loop θ̈ = 20·150 e − 20 θ̇ has
    ω_n·dt = 0.55 and ζ = 0.18, unstable once discretised, with or without the motor lag); the
    defaults below were picked by a sweep over k_xy ∈ {8, 12, 20, 30} × K_Ω ∈ {20, 40, 60}
    on the three feasible trajectories with drag (see the README)."""

    k_x: float = 18.0
    k_v: float = 8.0
    k_xy: float = 8.0
    k_z: float = 3.0
    k_rate: tuple = (40.0, 40.0, 10.0)


def quat_mul(a, b):
    """Hamilton product a ⊗ b of quaternions (…, 4), [w, x, y, z] (numpy, torch or symbolic, through
    ``quad._xp``)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def quat_conj(q):
    """Conjugate of unit quaternions ``q`` (…, 4), [w, x, y, z]: the inverse rotation."""
    return xp.stack([q[..., 0], -q[..., 1], -q[..., 2], -q[..., 3]])


def quat_from_rotation(x_b, y_b, z_b):
    """Quaternion (w first) of the rotation with columns x_b, y_b, z_b; branch-free on the batch
    (the four Shepperd cases, each evaluated with a guarded square root, then selected)."""
    m00, m01, m02 = x_b[..., 0], y_b[..., 0], z_b[..., 0]
    m10, m11, m12 = x_b[..., 1], y_b[..., 1], z_b[..., 1]
    m20, m21, m22 = x_b[..., 2], y_b[..., 2], z_b[..., 2]
    tr = m00 + m11 + m22
    eps = 1e-12

    def safe(v):
        return xp.sqrt(xp.where(v > eps, v, v * 0 + eps))

    s0 = 2 * safe(1 + tr)
    c0 = xp.stack([0.25 * s0, (m21 - m12) / s0, (m02 - m20) / s0, (m10 - m01) / s0])
    s1 = 2 * safe(1 + m00 - m11 - m22)
    c1 = xp.stack([(m21 - m12) / s1, 0.25 * s1, (m01 + m10) / s1, (m02 + m20) / s1])
    s2 = 2 * safe(1 + m11 - m00 - m22)
    c2 = xp.stack([(m02 - m20) / s2, (m01 + m10) / s2, 0.25 * s2, (m12 + m21) / s2])
    s3 = 2 * safe(1 + m22 - m00 - m11)
    c3 = xp.stack([(m10 - m01) / s3, (m02 + m20) / s3, (m12 + m21) / s3, 0.25 * s3])
    use0 = (tr > 0)[..., None]
    use1 = ((m00 >= m11) & (m00 >= m22))[..., None]
    use2 = (m11 >= m22)[..., None]
    q = xp.where(use0, c0, xp.where(use1, c1, xp.where(use2, c2, c3)))
    return q * xp.where(q[..., :1] < 0, q[..., :1] * 0 - 1, q[..., :1] * 0 + 1)  # w ≥ 0


class DFBC:
    """The DFBC base controller; ``controller(x, r, a_Q)`` → commanded rotor thrusts.

    Batched: ``x`` (B, 17) and ``r`` (B, 14) numpy or torch (differentiable in torch);
    :meth:`control` is the single-instance numpy entry point. A CPU torch batch whose ``x`` or ``a`` asks for a
    gradient (training rollouts) runs through generated C of the same traced expression and back-propagates
    through its reverse-mode product (:class:`quad.codegen.BatchedGradientFunction`), and so does a float64 batch
    without gradient (flights, validation, teacher labels: the same command to rounding, 1.7× faster flights,
    ``benchmarks/bench_flight.py``); a float32 batch without gradient keeps torch's float32 arithmetic.
    ``use_generated_c = False`` keeps every batch in torch.
    """

    accepts_augmentation = True
    supports_numpy = True
    use_generated_c = True

    def __init__(self, params: QuadParams = QuadParams(), gains: DFBCGains = DFBCGains()):
        self.params, self.gains = params, gains
        self.allocator = BoxAllocator(params.allocation, params.u_max)

    def pd_acceleration(self, x, r):
        """Step 1, the position loop: a_PD = K_x (p_ref − p) + K_v (v_ref − v) + a_ref (…, 3) [m/s²] — what
        a_Q is added to (the NMPC teacher's labels are taken against it, ``quad.distill.nmpc_labels``)."""
        k = self.gains
        return k.k_x * (r[..., 0:3] - x[..., 0:3]) + k.k_v * (r[..., 3:6] - x[..., 3:6]) + r[..., 6:9]

    def wrench(self, x, r, a=None):
        """Desired collective thrust and body torques ν = [T; τ] (B, 4)."""
        par, k = self.params, self.gains
        q, w = x[..., 6:10], x[..., 10:13]
        j_r = r[..., 9:12]
        yaw, yaw_rate = r[..., 12], r[..., 13]
        acc = self.pd_acceleration(x, r)
        if a is not None:
            acc = acc + a
        g_vec = xp.const([0.0, 0.0, par.gravity], x)
        F = par.mass * (acc + g_vec)
        qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        z_b = xp.stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])
        x_b = xp.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy + qw * qz), 2 * (qx * qz - qw * qy)])
        y_b = xp.stack([2 * (qx * qy - qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz + qw * qx)])
        T = xp.dot(F, z_b)
        z_d = F / xp.norm(F)[..., None]
        zero = yaw * 0
        y_c = xp.stack([-xp.sin(yaw), xp.cos(yaw), zero])
        x_d = xp.cross(y_c, z_d)
        nx = xp.norm(x_d)[..., None]
        # guard ‖y_C × z_des‖ → 0 (z_des along y_C): keep the current body x projected
        x_d = xp.where(nx > 1e-6, x_d / xp.where(nx > 1e-6, nx, nx * 0 + 1), x_b)
        y_d = xp.cross(z_d, x_d)
        q_d = quat_from_rotation(x_d, y_d, z_d)
        q_e = quat_mul(quat_conj(q), q_d)
        ew, ex, ey, ez = q_e[..., 0], q_e[..., 1], q_e[..., 2], q_e[..., 3]
        nrm = xp.sqrt(ew * ew + ez * ez)
        scale = 2.0 / xp.where(nrm > 1e-6, nrm, nrm * 0 + 1e-6)  # guard: 180° tilt error
        om_att = xp.stack([scale * k.k_xy * (ew * ex - ey * ez), scale * k.k_xy * (ew * ey + ex * ez),
                           scale * k.k_z * xp.sign_neg_at_zero(ew) * ez])
        # the flatness rate feed-forward m/T·j⊥ is singular as T → 0: below a quarter of the hover
        # thrust it uses that floor (with the former 1e-3 N floor it reached ~10³ rad/s in near-free-fall
        # phases of Lissajous references and tumbled NGTC: measured, README)
        t_min = FF_THRUST_FLOOR * par.mass * par.gravity
        T_safe = xp.where(T > t_min, T, T * 0 + t_min)
        h = (par.mass / T_safe)[..., None] * (j_r - xp.dot(z_b, j_r)[..., None] * z_b)
        om_ff = xp.stack([-xp.dot(h, y_b), xp.dot(h, x_b), yaw_rate * z_b[..., 2]])
        J = xp.const(par.inertia, x)
        k_rate = xp.const(k.k_rate, x)
        Jw = J * w
        tau = J * (k_rate * (om_att + om_ff - w)) + xp.cross(w, Jw)
        return xp.stack([T, tau[..., 0], tau[..., 1], tau[..., 2]])

    def __call__(self, x, r, a=None):
        generated = self._generated(x, r, a) if isinstance(x, torch.Tensor) else None
        if generated is not None:
            return generated(x, r[:, :REF_DIM].to(x.dtype), torch.zeros_like(x[:, :3]) if a is None else a)
        nu = self.wrench(x, r, a)
        if xp.is_torch(nu):
            return self.allocator.solve_torch(nu)
        if xp.is_sym(nu):   # traced for generated C (quad.codegen.compile_stage)
            return xp.Sym(self.allocator.solve_symbolic(nu.sx))
        return np.stack([self.allocator.solve(n) for n in np.atleast_2d(nu)])

    def _generated(self, x, r, a):
        """The generated-C command (with its vector-Jacobian product) where this batch can use it, else None."""
        if not (self.use_generated_c and x.device.type == "cpu" and x.dim() == 2
                and x.dtype in (torch.float32, torch.float64)):
            return None
        wants_gradient = torch.is_grad_enabled() and (x.requires_grad or (isinstance(a, torch.Tensor) and a.requires_grad))
        if not wants_gradient and x.dtype != torch.float64:
            return None   # the C computes in float64: a float32 flight keeps float32 torch, as it was trained
        if not isinstance(r, torch.Tensor) or r.requires_grad or (isinstance(a, torch.Tensor) and a.dtype != x.dtype):
            return None   # no derivative with respect to the reference is generated
        return _gradient_function(self)

    def control(self, x: np.ndarray, r: np.ndarray, a=None) -> np.ndarray:
        """Single instance: x (17,), r (14,) → u (4,)."""
        nu = self.wrench(x[None], r[None], None if a is None else np.asarray(a)[None])[0]
        return self.allocator.solve(nu)

    def compiled(self) -> "FastDFBC":
        """This controller as generated C (see :class:`FastDFBC`)."""
        return FastDFBC(self)


def _gradient_function(dfbc: DFBC):
    """u = DFBC(x, r, a) traced (wrench and the 81-set allocation, as :class:`FastDFBC`) with its vector-Jacobian
    product to x and a, as generated C over batches; None without CasADi or a compiler."""
    from .codegen import cached_gradient_function

    def build():
        import casadi as ca
        x, r, a = ca.SX.sym("x", 17), ca.SX.sym("r", REF_DIM), ca.SX.sym("a", 3)
        u = dfbc.allocator.solve_symbolic(dfbc.wrench(xp.Sym(x), xp.Sym(r), xp.Sym(a)).sx)
        return ca.Function("dfbc_command", [x, r, a], [u])

    return cached_gradient_function(("dfbc", dfbc.params, dfbc.gains), build, wrt=(0, 2), kind="dfbc_grad")


class FastDFBC:
    """One DFBC instance evaluated by generated C: :meth:`DFBC.wrench` traced symbolically
    (``quad._xp.Sym``) and :meth:`BoxAllocator.solve_symbolic`, compiled by :mod:`quad.codegen`.

    Same contract as :class:`DFBC` for one instance: ``ctl(x (1, 17), r (1, ≥14), a (1, 3))`` →
    u (1, 4), and ``control(x (17,), r (14,), a=None)`` → (4,). Agrees with the numpy path to
    rounding (tested).
    """

    accepts_augmentation = True
    supports_numpy = True

    def __init__(self, dfbc: DFBC):
        import casadi as ca

        from .codegen import FastFunction
        self.params, self.gains = dfbc.params, dfbc.gains
        x, r, a = ca.SX.sym("x", 17), ca.SX.sym("r", REF_DIM), ca.SX.sym("a", 3)
        nu = dfbc.wrench(xp.Sym(x), xp.Sym(r), xp.Sym(a)).sx
        u = dfbc.allocator.solve_symbolic(nu)
        self._f = FastFunction(ca.Function("dfbc_step", [x, r, a], [u]), "dfbc")
        self.compiled = self._f.compiled
        self._zero = np.zeros(3)

    def control(self, x: np.ndarray, r: np.ndarray, a=None) -> np.ndarray:
        return self._f(x, np.ravel(r)[:REF_DIM], self._zero if a is None else a)[0]

    def __call__(self, x, r, a=None):
        x, r = np.asarray(x), np.asarray(r)
        if x.ndim == 2:
            if x.shape[0] != 1:
                raise ValueError("FastDFBC steps one instance; use DFBC for batches")
            # (1, n) rows go into the generated function as they are (codegen.FastFunction)
            return self._f(x, r[:, :REF_DIM], self._zero if a is None else a)[0][None]
        return self.control(x, r, a)

