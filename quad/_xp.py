"""A tiny array shim so one implementation serves numpy (single instance), torch (batched) and
CasADi (symbolic, for generated C: :class:`Sym`).

Arrays are indexed on their last axis only (``x[..., 0:3]``, ``x[..., 0]``, ``x[..., None]``);
that is all the controller code uses, and all :class:`Sym` implements.
"""
from __future__ import annotations

import numpy as np
import torch


class Sym:
    """A CasADi SX column standing for one instance of a batched array (last axis = the column).

    Supports what :mod:`quad.dfbc` needs: last-axis indexing, broadcasting arithmetic with
    scalars, comparisons and ``&``/``|``/``~`` (CasADi logic), ``sum(-1)``.
    """

    __array_ufunc__ = None  # numpy scalars/arrays defer to our reflected operators

    def __init__(self, sx):
        import casadi as ca
        self.sx = sx if isinstance(sx, ca.SX) else ca.SX(sx)

    @staticmethod
    def _raw(v):
        import casadi as ca
        if isinstance(v, Sym):
            return v.sx
        if isinstance(v, (ca.SX, ca.DM)):
            return v
        return ca.DM(np.asarray(v, dtype=np.float64).reshape(-1, 1))

    def __getitem__(self, key):
        if isinstance(key, tuple):
            if len(key) != 2 or key[0] is not Ellipsis:
                raise IndexError("Sym supports x[..., i], x[..., a:b] and x[..., None] only")
            key = key[1]
        if key is None:
            if self.sx.shape[0] != 1:
                raise IndexError("x[..., None] on a Sym is defined for scalars only")
            return self
        return Sym(self.sx[key])

    def sum(self, axis=-1):
        import casadi as ca
        return Sym(ca.sum1(self.sx))

    def _bin(op):
        def f(self, other):
            return Sym(op(self.sx, Sym._raw(other)))
        return f

    def _rbin(op):
        def f(self, other):
            return Sym(op(Sym._raw(other), self.sx))
        return f

    import operator as _op
    __add__, __radd__ = _bin(_op.add), _rbin(_op.add)
    __sub__, __rsub__ = _bin(_op.sub), _rbin(_op.sub)
    __mul__, __rmul__ = _bin(_op.mul), _rbin(_op.mul)
    __truediv__, __rtruediv__ = _bin(_op.truediv), _rbin(_op.truediv)
    __pow__ = _bin(_op.pow)
    __gt__, __ge__, __lt__, __le__ = _bin(_op.gt), _bin(_op.ge), _bin(_op.lt), _bin(_op.le)
    del _op

    def __and__(self, other):
        import casadi as ca
        return Sym(ca.logic_and(self.sx, Sym._raw(other)))

    def __or__(self, other):
        import casadi as ca
        return Sym(ca.logic_or(self.sx, Sym._raw(other)))

    del _bin, _rbin

    def __invert__(self):
        import casadi as ca
        return Sym(ca.logic_not(self.sx))

    def __neg__(self):
        return Sym(-self.sx)

    def __matmul__(self, M):
        """``v @ M`` for a row v (this instance) and a constant matrix M (n × k): the column Mᵀ v."""
        import casadi as ca
        return Sym(ca.mtimes(ca.DM(np.asarray(M, dtype=np.float64).T), self.sx))


def is_torch(x) -> bool:
    return isinstance(x, torch.Tensor)


def is_sym(x) -> bool:
    return isinstance(x, Sym)


def _sym_vertcat(xs):
    """stack and cat of Sym columns are both a vertical concatenation (one instance, last axis)."""
    import casadi as ca
    return Sym(ca.vertcat(*[Sym._raw(x) for x in xs]))


def stack(xs, axis=-1):
    if is_torch(xs[0]):
        return torch.stack(xs, dim=axis)
    if any(is_sym(x) for x in xs):
        return _sym_vertcat(xs)
    return np.stack(xs, axis=axis)


def _unary(torch_f, np_f, ca_name):
    def f(x):
        if is_torch(x):
            return torch_f(x)
        if is_sym(x):
            import casadi as ca
            return Sym(getattr(ca, ca_name)(x.sx))
        return np_f(x)
    return f


sqrt = _unary(torch.sqrt, np.sqrt, "sqrt")
sin = _unary(torch.sin, np.sin, "sin")
cos = _unary(torch.cos, np.cos, "cos")


def where(c, a, b):
    if is_torch(c):
        return torch.where(c, a, b)
    if is_sym(c) or is_sym(a) or is_sym(b):
        import casadi as ca
        a_, b_ = Sym._raw(a), Sym._raw(b)
        n = max(a_.shape[0], b_.shape[0])
        a_ = ca.repmat(a_, n // a_.shape[0], 1) if a_.shape[0] != n else a_
        b_ = ca.repmat(b_, n // b_.shape[0], 1) if b_.shape[0] != n else b_
        return Sym(ca.if_else(Sym._raw(c), a_, b_))
    return np.where(c, a, b)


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
    if is_torch(like):
        return torch.as_tensor(np.asarray(M), dtype=like.dtype, device=like.device)
    if is_sym(like):
        return Sym(Sym._raw(M))
    return np.asarray(M)


def sign_neg_at_zero(x):
    """sgn(x) with sgn(0) = −1 (the tilt-prioritised law's convention)."""
    one = x * 0 + 1
    return where(x > 0, one, -one)


def cat(xs, axis=-1):
    if is_torch(xs[0]):
        return torch.cat(xs, dim=axis)
    if any(is_sym(x) for x in xs):
        return _sym_vertcat(xs)
    return np.concatenate(xs, axis=axis)
