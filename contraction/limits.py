"""What no certificate of this package's LMIs can prove: lower ends for the rate ᾱ and the bound γ.

The LMIs of :mod:`contraction.lmi` cover the activation by the incremental sector condition
Δw_i (Δv_i − Δw_i) ≥ 0 with a diagonal multiplier Λ ⪰ 0. Every constant slope matrix J = diag(j), j ∈ [0, 1]^q,
satisfies it (Δw = J Δv), so a certificate (P ≻ 0, Λ) of rate ᾱ proves in particular that the *linear* model with
those slopes,

    A_J = A + B1 K C1,   K = (I − J D11)⁻¹ J,

contracts in the metric P at rate ᾱ: A_Jᵀ P A_J ⪯ ᾱ² P, hence ρ(A_J) ≤ ᾱ; and, the metric being one for all
slopes, ρ(A_Jk ⋯ A_J1) ≤ ᾱᵏ for any k slope choices (a lower end of their joint spectral radius). Likewise a
Lipschitz certificate of bound γ (ᾱ ≤ 1) bounds that linear model's ℓ2 gain, its H∞ norm ‖G_J‖∞ ≤ γ, with
G_J(z) = D22 + D21 K D12 + (C2 + D21 K C1)(zI − A_J)⁻¹(B2 + B1 K D12). So any slopes give lower ends for every
certificate of the form, in any coordinates (diagonal rescalings of state and hidden units leave the set of A_J
unchanged): no (P, Λ) proves a rate below max ρ(A_Jk ⋯ A_J1)^(1/k), nor a bound below max_j ‖G_J‖∞. Where some
product has ρ ≥ 1, no certificate of contraction of this form exists at all (the model itself may still contract:
its slopes are the activation's, not the chosen ones).

:func:`certificate_limits` searches the slopes by projected gradient ascent (analytic gradients of the spectral
radius and of the largest singular value at the peak frequency), single models first, then products of up to
three; for the gain, then slopes switching periodically through up to three choices (``switching``; the norm of
the lifted system, which one certificate's metric also covers; gradient by autograd). The values it returns are
float64 evaluations at the slopes it returns, not rigorous enclosures. They tell a user how far a found ᾱ or γ can
still be from the best one; they never make a verdict, and ``verify.certify`` withdraws one that a lower end exceeds
(that would be a bug in a check).

Examples
--------
>>> import ren
>>> from contraction.limits import certificate_limits
>>> net = ren.LipschitzREN(2, 3, 6, 1, gamma=2.0, seed=0)
>>> lim = certificate_limits(net.explicit())
>>> lim.rate_lower < 1.0 and lim.gain_lower <= 2.0     # below what the model's own certificate proves
True
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ._blas import one_blas_thread
from .lmi import as_matrices
from .sdp import frequency_grid, frequency_peak

__all__ = ["CertificateLimits", "LimitsUnavailable", "certificate_limits", "slope_linearisation"]

# the grid of frequencies in [0, π] on which the ascent follows the gain's peak (the result is refined by
# contraction.sdp.frequency_peak); A_J's eigenvalue angles are added, where lightly damped peaks sit
_GAIN_GRID = 65
# a longer product or cycle is reported only where it raises the lower end by more than this (relative): a cycle
# that repeats one choice gives the constant slopes' value to rounding, and must not be called a switching
_RISE = 1e-9


class LimitsUnavailable(ValueError):
    """No slope choice could be evaluated in float64 (entries near its limits): no lower end is given."""


@dataclass
class CertificateLimits:
    """Lower ends, found by search, for any rate and bound an LMI certificate of this package proves.

    Attributes
    ----------
    rate_lower : float
        max ρ(A_J) found, or max ρ(A_Jk ⋯ A_J1)^(1/k) over products: no contraction certificate proves ᾱ below it.
    rate_slopes : (k, q) ndarray
        The slopes at which it was found: one row per factor of the product A_Jk ⋯ A_J1 (k = 1: one model).
    gain_lower : float or None
        max ‖G_J‖∞ found, or the ℓ2 gain of slopes switching periodically through k choices where that is larger
        (at the slopes ``gain_slopes``): no Lipschitz certificate proves γ below it. None when not asked, or when
        ``rate_lower`` ≥ 1 (then no certificate exists and the gain is infinite for that j).
    gain_slopes : (k, q) ndarray or None
        One row per slope choice the gain switches through (k = 1: constant slopes).
    certifiable : bool
        ``rate_lower < 1``. False where some A_J (or product, to the 1/k) has ρ ≥ 1: no contraction certificate of
        this form exists.
    evaluations : int
        Linear models evaluated.
    wall_s : float
    """

    rate_lower: float
    rate_slopes: np.ndarray
    gain_lower: Optional[float] = None
    gain_slopes: Optional[np.ndarray] = None
    evaluations: int = 0
    wall_s: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def certifiable(self) -> bool:
        return bool(self.rate_lower < 1.0)

    def as_dict(self) -> dict:
        return {"rate_lower": self.rate_lower, "gain_lower": self.gain_lower, "certifiable": self.certifiable,
                "slopes_at_rate": _describe(self.rate_slopes),
                "slopes_at_gain": None if self.gain_slopes is None else _describe(self.gain_slopes),
                "evaluations": self.evaluations, "wall_s": round(self.wall_s, 3), **self.extra}


def _describe(j: np.ndarray) -> dict:
    j = np.asarray(j)
    zero, one = j <= 1e-9, j >= 1 - 1e-9
    return {"zero": int(zero.sum()), "one": int(one.sum()), "between": int((~zero & ~one).sum())}


class _Slopes:
    """The linear models of one explicit model with its slopes fixed, with their gradients in j."""

    def __init__(self, M):
        self.M = M
        self.eye_q = np.eye(M.q)
        self.evaluations = 0
        # a REN's D11 is strictly lower triangular: then both solves are triangular, with a unit diagonal
        self.lower = bool(np.all(np.triu(M.D11) == 0))
        self.CD = np.hstack([M.C1, M.D12])
        self._torch = None   # the matrices as tensors, for the switching gain's autograd

    def _solve(self, j, rhs, transposed_left=False):
        """(I − D11 J)⁻¹ rhs, or with ``transposed_left`` (I − J D11)⁻ᵀ rhs."""
        import scipy.linalg as sla
        M = self.M
        if transposed_left:
            mat = self.eye_q - M.D11.T * j[None, :]          # (I − J D11)ᵀ, upper triangular for a REN
            return (sla.solve_triangular(mat, rhs, lower=False, unit_diagonal=True, check_finite=False)
                    if self.lower else np.linalg.solve(mat, rhs))
        mat = self.eye_q - M.D11 * j[None, :]                  # I − D11 J, lower triangular for a REN
        return (sla.solve_triangular(mat, rhs, lower=True, unit_diagonal=True, check_finite=False)
                if self.lower else np.linalg.solve(mat, rhs))

    def linear(self, j, state_only=False):
        """(A_J, B_J, C_J, D_J) (A_J alone with ``state_only``); K = J (I − D11 J)⁻¹ applied to [C1 D12]."""
        M = self.M
        n = M.n
        X = j[:, None] * self._solve(j, M.C1 if state_only else self.CD)
        self.evaluations += 1
        A = M.A + M.B1 @ X[:, :n]
        if state_only:
            return A
        KC1, KD12 = X[:, :n], X[:, n:]
        return A, M.B2 + M.B1 @ KD12, M.C2 + M.D21 @ KC1, M.D22 + M.D21 @ KD12

    def rate(self, j):
        """ρ(A_J) and its gradient in j."""
        return self.product_rate(j)

    def product_rate(self, stacked):
        """ρ(A_Jk ⋯ A_J1)^(1/k) for k slope vectors stacked in one (k·q,) array, and its gradient in them.

        Every A_J contracts in a certificate's one metric P, so their products do too: ρ(A_Jk ⋯ A_J1) ≤ ᾱᵏ. A
        product can exceed every single A_J's radius (a switching the activation's slopes may follow)."""
        import scipy.linalg as sla
        M = self.M
        q, n = M.q, M.n
        js = stacked.reshape(-1, q) if q else np.zeros((1, 0))   # without hidden units: the one model A
        k = js.shape[0]
        As = [self.linear(j, state_only=True) for j in js]
        # suffix (A_k ⋯ A_{i+1}) and prefix (A_{i−1} ⋯ A_1) products: dΠ = suffix_i dA_i prefix_i
        prefix = [np.eye(n)]
        for A in As[:-1]:
            prefix.append(A @ prefix[-1])
        suffix, S = [None] * k, np.eye(n)
        for t in range(k - 1, -1, -1):
            suffix[t], S = S, S @ As[t]
        prod = As[-1] @ prefix[-1]
        w, vl, vr = sla.eig(prod, left=True, right=True)
        i = int(np.argmax(np.abs(w)))
        lam, u, v = w[i], vl[:, i], vr[:, i]
        rho = float(abs(lam))
        denom = np.vdot(u, v)
        if rho == 0.0 or abs(denom) < 1e-300:
            return 0.0, np.zeros_like(stacked)
        value = rho ** (1.0 / k)
        scale = value / (k * rho)          # d(ρ^(1/k)) = ρ^(1/k) / (k ρ) dρ
        grad = np.empty((k, q))
        for t in range(k):
            a = self._solve(js[t], M.B1.T @ (suffix[t].conj().T @ u).conj(), transposed_left=True)
            b = self._solve(js[t], M.C1 @ (prefix[t] @ v))
            grad[t] = scale * (np.conj(lam) * (a * b / denom)).real / rho
        return value, grad.reshape(-1)

    def switching_gain(self, stacked, points=_GAIN_GRID, with_gradient=True, gradient_through="peak"):
        """The ℓ2 gain of the model whose slopes switch periodically through the k rows of ``stacked`` (k·q,),
        as the H∞ norm of its lifted system (x_{t+k} from x_t and the k inputs between), largest on a grid of
        ``points`` lifted frequencies; its gradient by torch's autograd. One certificate's metric and γ cover every
        slope sequence, so this bounds every certifiable γ from below too. ``gradient_through="grid"``: the
        backward pass through every grid point, as until 2026-12-25 (the same gradient, slower; kept for
        benchmarks/bench_limits_gradient.py)."""
        import torch
        M = self.M
        n, q, m, p = M.n, M.q, M.m, M.p
        if self._torch is None:
            self._torch = {f: torch.as_tensor(getattr(M, f)) for f in ("A", "B1", "B2", "C1", "D11", "D21", "D22",
                                                                         "C2")}
            self._torch["CD"] = torch.as_tensor(self.CD)
            self._torch["I"] = torch.eye(q, dtype=torch.float64)
        T = self._torch
        js = torch.tensor(stacked.reshape(-1, q), dtype=torch.float64, requires_grad=with_gradient)
        k = js.shape[0]
        with torch.set_grad_enabled(with_gradient):
            parts = []
            for i in range(k):
                mat = T["I"] - T["D11"] * js[i][None, :]
                X = js[i][:, None] * (torch.linalg.solve_triangular(mat, T["CD"], upper=False, unitriangular=True)
                                      if self.lower else torch.linalg.solve(mat, T["CD"]))
                parts.append((T["A"] + T["B1"] @ X[:, :n], T["B2"] + T["B1"] @ X[:, n:],
                              T["C2"] + T["D21"] @ X[:, :n], T["D22"] + T["D21"] @ X[:, n:]))
            self.evaluations += k
            eye = torch.eye(n, dtype=torch.float64)
            prefix = [eye]                       # A_i ⋯ A_1 after i steps
            for A, *_ in parts:
                prefix.append(A @ prefix[-1])
            Phi = prefix[-1]
            if n and float(np.max(np.abs(np.linalg.eigvals(Phi.detach().numpy())))) >= 1.0:
                return np.inf, np.zeros_like(stacked)

            def carry(j0, i):                     # A_{i−1} ⋯ A_{j0+1} B_{j0}: input j0 to the state before step i
                X = parts[j0][1]
                for A, *_ in parts[j0 + 1:i]:
                    X = A @ X
                return X
            Gam = torch.cat([carry(j0, k) for j0 in range(k)], 1)
            Psi = torch.cat([parts[i][2] @ prefix[i] for i in range(k)], 0)
            Del = torch.cat([torch.cat([parts[i][3] if i == j0 else parts[i][2] @ carry(j0, i) if j0 < i else
                                        torch.zeros(p, m, dtype=torch.float64) for j0 in range(k)], 1)
                             for i in range(k)], 0)
            w = torch.linspace(0.0, np.pi, points, dtype=torch.float64)

            def peak(z, Phi, Gam, Psi, Del):     # the largest σ̄ of the lifted frequency response at the points z
                shifted = z[:, None, None] * eye.to(torch.complex128)[None] - Phi.to(torch.complex128)[None]
                R = torch.linalg.solve(shifted, Gam.to(torch.complex128)[None].expand(z.shape[0], -1, -1))
                G = Psi.to(torch.complex128)[None] @ R + Del.to(torch.complex128)[None]
                return torch.linalg.matrix_norm(G, ord=2)
            z = torch.exp(1j * w)
            if with_gradient and gradient_through == "grid":
                best = peak(z, Phi, Gam, Psi, Del).max()
                best.backward()
                return float(best.detach()), js.grad.numpy().reshape(-1).copy()
            with torch.no_grad():
                sigma = peak(z, Phi.detach(), Gam.detach(), Psi.detach(), Del.detach())
            top = int(torch.argmax(sigma))
            if not with_gradient:
                return float(sigma[top]), None
            # the max's gradient is the gradient at its frequency: the grid's other points are not differentiated
            # (the backward pass through all of them was half the search's time)
            best = peak(z[top:top + 1], Phi, Gam, Psi, Del)[0]
            best.backward()
        return float(sigma[top]), js.grad.numpy().reshape(-1).copy()

    def gain(self, j, with_gradient=True):
        """The largest singular value of G_J on the grid (and A_J's eigenvalue angles), its gradient in j."""
        M = self.M
        A, B, C, D = self.linear(j)
        n = A.shape[0]
        eig = np.linalg.eigvals(A) if n else np.zeros(0)
        if n and np.max(np.abs(eig)) >= 1.0:
            return np.inf, np.zeros_like(j)
        # without a state the gain is ‖D_J‖ at every frequency: one point does
        w = frequency_grid(eig, _GAIN_GRID if n else 1)
        Rz = np.linalg.inv(np.exp(1j * w)[:, None, None] * np.eye(n)[None] - A[None])
        G = D[None] + C[None] @ Rz @ B[None]
        s = np.linalg.norm(G, ord=2, axis=(1, 2))
        k = int(np.argmax(s))
        if not with_gradient:
            return float(s[k]), None
        U, sv, Vh = np.linalg.svd(G[k], full_matrices=False)
        ul, vr = U[:, 0], Vh[0].conj()
        R = Rz[k]
        # dG = (D21 + C R B1) dK (D12 + C1 R B): dσ = Re(ulᴴ dG vr)
        row = ul.conj() @ (M.D21 + C @ R @ M.B1)
        col = (M.D12 + M.C1 @ R @ B) @ vr
        a = self._solve(j, row, transposed_left=True)
        b = self._solve(j, col)
        return float(sv[0]), (a * b).real


def _evaluate(f, j):
    """f(j) = (value, gradient), or None where it cannot be evaluated in float64 (a singular I − J D11, entries
    that overflow): such slopes are skipped, never reported."""
    try:
        val, g = f(j)
    except (np.linalg.LinAlgError, ValueError, FloatingPointError):
        return None
    if not (np.isfinite(val) and np.all(np.isfinite(g))):
        return None
    return val, g


def _ascend(f, j0, iterations):
    """Projected gradient ascent on [0, 1]^q with a step that grows on success and halves on failure; None where
    the start itself cannot be evaluated."""
    j = np.clip(np.asarray(j0, dtype=np.float64), 0.0, 1.0)
    first = _evaluate(f, j)
    if first is None:
        return None
    val, g = first
    step = 0.1
    for _ in range(iterations):
        norm = float(np.linalg.norm(g))
        if norm == 0.0 or step < 1e-7:
            break
        jn = np.clip(j + step * np.sqrt(j.size) * g / norm, 0.0, 1.0)
        trial = _evaluate(f, jn)
        if trial is not None and trial[0] > val:
            j, (val, g), step = jn, trial, 1.5 * step
        else:
            step *= 0.5
    return val, j


def slope_linearisation(model, slopes):
    """The linear model (A_J, B_J, C_J, D_J) of an explicit model with its activation's slopes fixed at j.

    Parameters
    ----------
    model : ren.Explicit, mapping of arrays or ExplicitMatrices
    slopes : (q,) array in [0, 1]

    Returns
    -------
    tuple of ndarray
        (A_J (n, n), B_J (n, m), C_J (p, n), D_J (p, m)), float64.
    """
    M = as_matrices(model)
    j = np.asarray(slopes, dtype=np.float64).reshape(-1)
    if j.shape != (M.q,) or not np.all((j >= 0) & (j <= 1)):
        raise ValueError(f"slopes must be {M.q} values in [0, 1]")
    return _Slopes(M).linear(j)


@one_blas_thread
def certificate_limits(model, *, gain: bool = True, iterations: int = 100, starts=None, products: int = 3,
                       switching: Optional[int] = None, random_starts: int = 8,
                       seed: Optional[int] = 0) -> CertificateLimits:
    """Lower ends for the rate ᾱ and the bound γ that any LMI certificate of this package can prove.

    Parameters
    ----------
    model : ren.Explicit, mapping of arrays or ExplicitMatrices
    gain : bool
        Also search the gain's lower end (about as long again as the rate's).
    iterations : int
        Ascent steps of the three best starts; every start first takes a fifth of them (at least 10; half for the
        gain).
    starts : sequence of (q,) arrays, optional
        Slopes to start from. Default: all ½, all 0, all 1 and ``random_starts`` draws (``seed``), uniform on
        [0, 1]^q and on its vertices in turn.
    products : int
        Also search products of up to this many linear models, each with slopes of its own:
        ρ(A_Jk ⋯ A_J1)^(1/k) is a lower end too (every A_J contracts in the certificate's one metric), and can
        exceed every single radius (measured on a random REN: 0.534 → 0.616 at k = 2).
        Starts: the best sequence one shorter with the best single slopes appended, the same with a draw, and a
        draw of all k.
    switching : int, optional
        For the gain, also slopes switching periodically through up to this many choices (the ℓ2 gain of the
        lifted system; 1: constant slopes only). Default: ``products``. Each period starts as the products do, from
        the best cycle one shorter. Measured on 16 random RENs (``benchmarks/bench_limits_periods.py``): period 3
        raised the floor over period 2 on 4 of them, by up to 4.6 %, for 1.7× the search's time; period 4 on 2
        more, by up to 2.8 %.
    random_starts : int
    seed : int or None

    Returns
    -------
    CertificateLimits
        ``rate_lower`` ≤ every rate a contraction certificate proves, ``gain_lower`` ≤ every Lipschitz bound
        (both float64 evaluations, see the module docstring).

    Raises
    ------
    LimitsUnavailable
        Where no start gives a linear model float64 can evaluate.

    Examples
    --------
    >>> import numpy as np
    >>> from contraction.limits import certificate_limits
    >>> M = {"A": np.array([[0.5]]), "B1": np.array([[1.0]]), "B2": np.zeros((1, 1)), "C1": np.array([[0.3]]),
    ...      "D11": np.zeros((1, 1)), "D12": np.zeros((1, 1)), "C2": np.zeros((1, 1)), "D21": np.zeros((1, 1)),
    ...      "D22": np.zeros((1, 1))}
    >>> round(certificate_limits(M, gain=False).rate_lower, 12)    # max over j of |0.5 + 0.3 j|
    0.8
    """
    with np.errstate(all="ignore"):   # overflowing slopes are skipped by _evaluate, not warned about
        return _certificate_limits(as_matrices(model), gain, iterations, starts, products, switching, random_starts,
                                   seed)


def _multistart(f, starts, iterations, keep=3, first=5, all_finished=False):
    """Every start ascended briefly, the best ``keep`` of them to the end: the ascent's local maxima are many
    (measured: one draw of eight found 0.733 where the fixed starts stopped at 0.574), and most starts are
    settled early."""
    short = [(found, s) for s in starts if (found := _ascend(f, s, max(10, iterations // first))) is not None]
    short.sort(key=lambda item: -item[0][0])
    finished = []
    for (val, j), _ in short[:keep]:
        found = _ascend(f, j, iterations)
        finished.append(found if found is not None and found[0] >= val else (val, j))
    finished.sort(key=lambda item: -item[0])
    return finished if all_finished else (finished[0] if finished else None)


def _lengthened(f, single, longest, iterations, rng, keep=3):
    """Sequences of 2, 3, … ``longest`` slope choices ascended for ``f`` (a product's radius, a cycle's gain), each
    started from the best one shorter with ``single`` appended, the same with a draw, and a draw of all k; yields
    (k, value, sequence) until a length finds nothing float64 can evaluate."""
    q = single.size
    seq = single
    for k in range(2, longest + 1):
        found = _multistart(f, [np.concatenate([seq, single]), np.concatenate([seq, rng.uniform(0.0, 1.0, q)]),
                                rng.uniform(0.0, 1.0, k * q)], iterations, keep=keep)
        if found is None:
            return
        seq = found[1]
        yield k, found[0], seq


def _certificate_limits(M, gain, iterations, starts, products, switching, random_starts, seed) -> CertificateLimits:
    periods = products if switching is None else switching
    if isinstance(periods, bool) or not isinstance(periods, (int, np.integer)) or periods < 1:
        raise ValueError(f"switching must be a whole number ≥ 1, got {switching!r}")
    t0 = time.perf_counter()
    q = M.q
    lin = _Slopes(M)
    rng = np.random.default_rng(seed)
    if starts is None:
        # the middle, both ends, and draws: uniform on [0, 1]^q and on its vertices, in turn
        starts = [np.full(q, 0.5), np.zeros(q), np.ones(q)] + [
            rng.uniform(0.0, 1.0, q) if i % 2 == 0 else (rng.uniform(size=q) < 0.5).astype(float)
            for i in range(random_starts)]
    starts = [np.clip(np.asarray(s, dtype=np.float64).reshape(-1), 0.0, 1.0) for s in starts]
    if any(s.shape != (q,) for s in starts):
        raise ValueError(f"each start must have {q} slopes")
    if M.n == 0:
        best_rate, best_j, rate_points = 0.0, starts[0], []
    else:
        finished = _multistart(lin.rate, starts, iterations, all_finished=True)
        if not finished:
            raise LimitsUnavailable("no slope choice gives a linear model that float64 can evaluate")
        (best_rate, best_j), rate_points = finished[0], [j for _, j in finished]
    length = 1
    if M.n and q and best_rate < 1.0:   # without hidden units every A_J is A
        for k, value, seq in _lengthened(lin.product_rate, best_j, products, iterations, rng):
            if value > best_rate * (1.0 + _RISE):
                best_rate, best_j, length = value, seq, k
    result = CertificateLimits(rate_lower=float(best_rate), rate_slopes=best_j.reshape(length, q),
                               extra={"product_length": length})
    if gain and result.certifiable:
        # where the radius peaks a resonance is near: the rate's three finished points start the gain, with the
        # middle and both ends; the gain climbs more slowly than the radius (from all 1: 2.16 after 20 steps, 2.52
        # after 100 on the shipped Q), so its starts are ranked after half the steps
        found = _multistart(lin.gain, rate_points + starts[:3], iterations, first=2)
        if found is not None:
            # the grid's peak refined between its neighbours: a larger value at the same slopes
            result.gain_lower = max(found[0], float(frequency_peak(*lin.linear(found[1]))))
            result.gain_slopes = found[1].reshape(1, q)
            if M.n and q:
                # slopes switching periodically: the lifted system's norm can exceed every constant one's
                # (measured on a random REN at period 2: 1.527 → 1.567, the SDP's γ 1.743)
                for k, value, seq in _lengthened(lin.switching_gain, found[1], periods, iterations // 2, rng, keep=2):
                    fine = lin.switching_gain(seq, points=8 * _GAIN_GRID, with_gradient=False)[0]
                    value = max(value, fine if np.isfinite(fine) else 0.0)
                    if value > result.gain_lower * (1.0 + _RISE):
                        result.gain_lower, result.gain_slopes = value, seq.reshape(k, q)
            result.extra["gain_product_length"] = len(result.gain_slopes)
    result.evaluations = lin.evaluations
    result.wall_s = time.perf_counter() - t0
    return result
