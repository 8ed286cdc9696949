"""``python -m verify.small_gain LOOP.npz --q Q_FILE``: is a Q robust to a linear loop's model error, proven?

LOOP.npz holds a discrete-time linear loop, float arrays only:

- ``A`` (n, n), ``B`` (n, m): the true plant, x⁺ = A x + B u + d;
- ``A_nominal``, ``B_nominal``: the nominal model Ĝ inside the Youla controller;
- the base controller, Q's output added to its command, either
  - ``K`` (m, n): a static gain, u = −K (x − r), or
  - ``A_k`` (q, q), ``B_k`` (q, n), ``C_k`` (m, q), ``D_k`` (m, n): a controller with a state of its own
    (integral action, a compensator), ξ⁺ = A_k ξ + B_k (x − r), u = C_k ξ + D_k (x − r), ξ_0 = 0;
- optionally, output feedback: ``C`` (p, n) and ``L`` (n, p), the measured output y = C x and the gain of the
  observer x̂ = x̂_pred + L (y − C x̂_pred), x̂_pred from the nominal model; the base controller then acts on x̂
  (:class:`youla.OutputFeedback`).

The mismatch channel a ↦ x̃ of the true plant under the base controller is certified from above
(:func:`youla.mismatch_gain_bound`: the bounded-real lemma, re-checked by the rounding-aware test; it also proves the
base closed loop Schur) and bounded from below
(the frequency response's peak). Q's Lipschitz bound γ_Q comes from ``python -m verify.certify`` on ``--q`` (a
REN file, a checkpoint holding one, or an ``.npz`` of explicit matrices), only when that certifies it, or from
``--gamma-q``. ``--feature-gain`` is the Lipschitz constant of Q's features in the surprise (1 when Q sees the
surprise itself; 1/dt for the surprise divided by dt). Then, with the incremental small-gain theorem:

- ``HOLDS``: γ_Q · feature gain · γ_Δ < 1 with the certified γ_Δ — proven (exit 0);
- ``FAILS``: already with γ_Δ's lower bound, or the base loop is unstable — the condition cannot be used (exit 1);
- ``NOT SHOWN``: between the two bounds, or Q has no certified Lipschitz bound (exit 1).

Unusable input (a missing or malformed file, shapes that do not fit, values that are not finite) is one line on
stderr and exit 2. Files are read with ``np.load(allow_pickle=False)`` and ``verify.certify``'s loader: nothing in
them is executed.

Examples
--------
``python -m verify.small_gain loop.npz --q q.pt --feature-gain 20 --json report.json``
"""
from __future__ import annotations

import math
import sys
import zipfile
from pathlib import Path
from typing import Optional

import numpy as np

from ._cli import ArgumentParser

__all__ = ["check_loop", "load_loop", "main", "render"]

EXIT_HOLDS, EXIT_NOT_SHOWN, EXIT_ERROR = 0, 1, 2
_PLANT_KEYS = ("A", "B", "A_nominal", "B_nominal")
_STATIC_KEYS, _DYNAMIC_KEYS, _OBSERVER_KEYS = ("K",), ("A_k", "B_k", "C_k", "D_k"), ("C", "L")
_MAX_DIM = 300   # the bounded-real LMI is (3n + m)²: beyond a few hundred states the SDP takes hours


def load_loop(path: str) -> dict:
    """The loop's float64 arrays from ``path`` (the plant's four, ``K`` or ``A_k, B_k, C_k, D_k``, and ``C, L``
    under output feedback); :class:`verify.loading.InputError` (one line) otherwise."""
    from .loading import InputError, _exactly_float64
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with np.load(p, allow_pickle=False) as z:
            static, dynamic = "K" in z.files, any(k in z.files for k in _DYNAMIC_KEYS)
            if static and dynamic:
                raise InputError(f"{path}: the base controller is K or A_k, B_k, C_k, D_k, not both")
            observed = [k for k in _OBSERVER_KEYS if k in z.files]
            if len(observed) == 1:
                raise InputError(f"{path}: output feedback needs both C and L, got only {observed[0]}")
            keys = _PLANT_KEYS + (_DYNAMIC_KEYS if dynamic else _STATIC_KEYS) + (_OBSERVER_KEYS if observed else ())
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise InputError(f"{path}: the loop needs arrays {', '.join(_PLANT_KEYS)} and K (or A_k, B_k, C_k, "
                                 f"D_k); missing {', '.join(missing)}")
            arrays = {k: np.asarray(z[k]) for k in keys}
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npz of float arrays ({type(exc).__name__})") from None
    for k, a in arrays.items():
        if a.dtype.kind not in "biuf" or a.ndim != 2 or max(a.shape) > _MAX_DIM:
            raise InputError(f"{path}: {k} must be a 2-D real array (at most {_MAX_DIM} wide), got "
                             f"{a.dtype} of shape {a.shape}")
        arrays[k] = _exactly_float64(path, k, a)
        if not np.isfinite(arrays[k]).all():
            raise InputError(f"{path}: {k} has entries that are not finite")
    n, m = arrays["B"].shape
    q = arrays["A_k"].shape[0] if "A_k" in arrays else 0
    p_out = arrays["C"].shape[0] if "C" in arrays else 0
    want = {"A": (n, n), "B": (n, m), "A_nominal": (n, n), "B_nominal": (n, m), "K": (m, n),
            "A_k": (q, q), "B_k": (q, n), "C_k": (m, q), "D_k": (m, n), "C": (p_out, n), "L": (n, p_out)}
    wrong = [f"{k} {a.shape} (expected {want[k]})" for k, a in arrays.items() if a.shape != want[k]]
    if n == 0 or m == 0 or wrong:
        raise InputError(f"{path}: shapes do not fit B's {(n, m)}" + (f" and A_k's {(q, q)}" if "A_k" in arrays
                                                                      else "") + ": " + ("; ".join(wrong) or "empty"))
    states = n + q + (n if "C" in arrays else 0)
    if states > _MAX_DIM or ("C" in arrays and p_out == 0):
        raise InputError(f"{path}: the loop has {states} states (more than {_MAX_DIM}) or C measures nothing")
    return arrays


def check_loop(loop: dict, gamma_q: Optional[float], feature_gain: float = 1.0, *, gamma_q_source: str = "given",
               solver: Optional[str] = None, gamma_q_floor: Optional[float] = None) -> dict:
    """The small-gain report of a Q with Lipschitz bound ``gamma_q`` (None: unknown) on ``loop``
    (:func:`load_loop`'s arrays): ``{"verdict", "holds", "gamma_delta_bound", "gamma_delta_lower",
    "base_spectral_radius", "gamma_q", "feature_gain", "product", ...}``.

    ``gamma_q_floor``: a γ below which no certificate of Q's form exists (``contraction.certificate_limits``'
    ``gain_lower``); the report then says whether the condition fails for every such certificate
    (``fails_for_any_certificate``: floor · feature gain · the lower bound on γ_Δ ≥ 1), not only for this one."""
    import youla
    from youla.plants import LinearDynamicFeedback, LinearPlant, LinearStateFeedback
    plant = LinearPlant(loop["A"], loop["B"], discrete=True)
    nominal = LinearPlant(loop["A_nominal"], loop["B_nominal"], discrete=True)
    n, m = loop["B"].shape
    base = (LinearStateFeedback(loop["K"]) if "K" in loop else
            LinearDynamicFeedback(*(loop[k] for k in _DYNAMIC_KEYS)))
    ctrl = youla.YoulaController(base, nominal, youla.ZeroOperator(n, m))
    if "C" in loop:
        ctrl = youla.OutputFeedback(ctrl, youla.LinearObserver(loop["C"], loop["L"]))
    rep = youla.small_gain_check(plant, ctrl, gamma_q=gamma_q if gamma_q is not None else 0.0,
                                 feature_gain=feature_gain, method="certified", solver=solver,
                                 gamma_q_floor=gamma_q_floor)
    holds = None if gamma_q is None and rep.base_spectral_radius < 1 else rep.holds
    verdict = {True: "HOLDS", False: "FAILS", None: "NOT SHOWN"}[holds]
    return {"verdict": verdict, "holds": holds, "states": n, "inputs": m,
            "controller_states": 0 if "K" in loop else int(loop["A_k"].shape[0]),
            "measured_outputs": int(loop["C"].shape[0]) if "C" in loop else None,
            "base_spectral_radius": rep.base_spectral_radius, "base_stable": rep.base_spectral_radius < 1,
            "gamma_delta_bound": rep.gamma_delta_bound, "gamma_delta_lower": rep.gamma_delta_estimate,
            "gamma_q": gamma_q, "gamma_q_source": gamma_q_source if gamma_q is not None else None,
            "feature_gain": feature_gain, "product": None if gamma_q is None else rep.product,
            "gamma_q_floor": gamma_q_floor, "fails_for_any_certificate": rep.fails_for_any_certificate,
            "floor_product": None if rep.gamma_q_floor is None else rep.gamma_q_floor * rep.gamma_delta_estimate,
            "assumptions": rep.assumptions}


def render(report: dict) -> str:
    q = report.get("controller_states", 0)
    base = f"base controller with {q} state{'s' if q > 1 else ''} of its own" if q else "static base gain K"
    p_out = report.get("measured_outputs")
    if p_out:
        base += f", on an observer's estimate from {p_out} measured output{'s' if p_out > 1 else ''}"
    lines = [f"loop       {report['states']} states, {report['inputs']} inputs, {base}; base closed loop spectral "
             f"radius {report['base_spectral_radius']:.6g} ({'stable' if report['base_stable'] else 'UNSTABLE'})"]
    if report["gamma_delta_bound"] is not None:
        lines.append(f"mismatch   γ_Δ ≤ {report['gamma_delta_bound']:.6g} (certified, re-checked); "
                     f"≥ {report['gamma_delta_lower']:.6g} (frequency response)")
    elif report["base_stable"]:
        lines.append(f"mismatch   no certificate found; γ_Δ ≥ {report['gamma_delta_lower']:.6g} (frequency response)")
    else:
        lines.append("mismatch   γ_Δ = ∞ (the base loop is unstable)")
    if report["gamma_q"] is None:
        lines.append("Q          no certified Lipschitz bound")
    else:
        lines.append(f"Q          γ_Q = {report['gamma_q']:.6g} ({report['gamma_q_source']}) × feature gain "
                     f"{report['feature_gain']:.6g}"
                     + (f"; no certificate of Q's form proves γ below {report['gamma_q_floor']:.6g}"
                        if report.get("gamma_q_floor") is not None else ""))
    v = report["verdict"]
    if v == "HOLDS":
        why = f"γ_Q·γ_Δ ≤ {report['product']:.6g} < 1: the loop through Q inherits incremental stability (proven)"
    elif v == "FAILS":
        reached = report["gamma_q"] * report["feature_gain"] * report["gamma_delta_lower"]
        why = ("the base loop is unstable" if not report["base_stable"] else
               f"already γ_Q·(lower bound) = {reached:.6g} ≥ 1: the condition cannot be used")
        if report["base_stable"] and report.get("fails_for_any_certificate"):
            why += f", with any certificate of Q's form (its floor gives {report['floor_product']:.6g} ≥ 1)"
        elif report["base_stable"] and report.get("fails_for_any_certificate") is False:
            why += (f" with this certificate; a sharper one of Q's form might (its floor gives "
                    f"{report['floor_product']:.6g} < 1)")
    else:
        why = ("Q has no certified Lipschitz bound" if report["gamma_q"] is None else
               "between the bounds: neither proven nor refuted")
    return "\n".join(lines + [f"VERDICT: {v}: {why}"])


def _parser():
    ap = ArgumentParser(prog="python -m verify.small_gain", description=(
        "Prove (or refute) the small-gain condition of a Q on a linear loop's model error. Exit 0 holds, "
        "1 fails or not shown, 2 unusable input."))
    ap.add_argument("loop", help=".npz with A, B (true plant), A_nominal, B_nominal (nominal model), and K (u = -K x) "
                                 "or A_k, B_k, C_k, D_k (a base controller with a state); under output feedback "
                                 "also C and L (y = C x, the observer's gain)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--q", metavar="FILE", help="Q's file: its Lipschitz bound as verify.certify certifies it")
    src.add_argument("--gamma-q", type=float, metavar="G", help="Q's Lipschitz bound, given")
    ap.add_argument("--feature-gain", type=float, default=1.0,
                    help="Lipschitz constant of Q's features in the surprise (default 1; 1/dt for surprise/dt)")
    ap.add_argument("--limits", action="store_true",
                    help="with --q: also the smallest γ any certificate of Q's LMI form could prove, and whether the "
                         "condition fails for every such certificate (verify.certify --limits; 30 s at paper size)")
    ap.add_argument("--json", metavar="OUT", help="also write the report as JSON to OUT")
    ap.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return ap


def main(argv=None) -> int:
    """The command ``python -m verify.small_gain``; returns 0 holds, 1 fails or not shown, 2 unusable input."""
    args = _parser().parse_args(argv)
    if args.limits and args.q is None:
        print("error: --limits needs --q (the lower end is searched in Q's file)", file=sys.stderr)
        return EXIT_ERROR
    from ._cli import run_check, write_json
    from .certify import certify
    for name, value in (("--gamma-q", args.gamma_q), ("--feature-gain", args.feature_gain)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            print(f"error: {name} must be a finite number ≥ 0, got {value}", file=sys.stderr)
            return EXIT_ERROR

    def work():
        loop = load_loop(args.loop)
        floor = None
        if args.q is not None:
            q_report = certify(args.q, best_rate=False, limits=args.limits)
            gamma_q, source = q_report["lipschitz_bound"], "verify.certify: " + q_report["verdict"]
            floor = (q_report.get("limits") or {}).get("gain_lower") if gamma_q is not None else None
        else:
            gamma_q, source = args.gamma_q, "given"
        return check_loop(loop, gamma_q, args.feature_gain, gamma_q_source=source, gamma_q_floor=floor)

    report = run_check(work, args.loop, args.debug)
    if report is None or not write_json(args.json, report):
        return EXIT_ERROR
    print(render(report))
    return EXIT_HOLDS if report["holds"] else EXIT_NOT_SHOWN


if __name__ == "__main__":
    sys.exit(main())
