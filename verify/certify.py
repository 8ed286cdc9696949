"""``python -m verify.certify PATH``: a verdict on a recurrent model's stability you can trust.

Load (never executing code from the file) → identify → check → report (text, optional JSON) →
exit status: 0 certified, 1 not certified, 2 unusable input.

What "certified" means: the float64 explicit model computed from the file is contracting — a
metric P ≻ 0 and multiplier Λ ≻ 0 were found (in closed form for a REN of this package, by SDP
otherwise) and the explicit contraction LMI was verified positive definite by a rounding-aware
Cholesky test. A solver status alone never certifies; an empirical test never certifies either.
"Refuted" (``contraction_refuted``) means the opposite was shown: a fixed point under a constant input whose
Jacobian has spectral radius ≥ 1, or, on relu's kink, a ray from it that the model stretches by λ ≥ 1 per step
(:func:`contraction.empirical.fixed_point_test`).
With ``--limits`` (on with ``--sdp``) the report also gives the other end: the lowest rate and bound any
certificate of the LMI form could prove (:func:`contraction.certificate_limits`); one above a certified value
withdraws it, and where some fixed choice of slopes is unstable no certificate of the form exists.
"""
from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ._cli import ArgumentParser

__all__ = ["certify", "main", "render"]

# below this prescribed γ a Lipschitz REN's closed-form margin shrinks like γ² and drowns in rounding (measured:
# γ = 10⁻⁴ fails the Lipschitz check by a factor 3 000, γ = 10⁻⁸ the contraction check too; γ = 10⁻² passes both)
SMALL_GAMMA = 1e-4
# --empirical's gradient ascent on twin pairs: steps per pair (of --horizon at most), and the share of the certified
# bound above 1 that counts as a contradiction (float64 rounding of the simulation itself stays far below it)
ADVERSARIAL_HORIZON = 30
ADVERSARIAL_RTOL = 1e-6
# the share above a certified ᾱ or γ at which a lower end of the LMI form (a float64 eigenvalue or singular value,
# accurate far below it) contradicts the certificate
LIMIT_RTOL = 1e-6

EXIT_CERTIFIED, EXIT_NOT_CERTIFIED, EXIT_ERROR = 0, 1, 2


def _pd(res) -> dict:
    return None if res is None else {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                     for k, v in res.as_dict().items()}


def _compiled_equilibrium(D11: np.ndarray, activation: str):
    """w = σ(b + D11 w) for rows b, by the REN kernel (float64), numpy in and out."""
    import torch
    from ren.explicit import equilibrium
    D = torch.as_tensor(D11, dtype=torch.float64)
    DT = D.T.contiguous()

    def solve(b: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return equilibrium(torch.as_tensor(np.ascontiguousarray(b), dtype=torch.float64), D, activation, DT).numpy()
    return solve


def _explicit_step(M: dict, activation: str):
    import torch
    from ren.explicit import Explicit
    E = Explicit(**{k: torch.as_tensor(v, dtype=torch.float64) for k, v in M.items()}, activation=activation)
    return E, (lambda x, u: E.step(x, u))


def certify(path: str, *, sdp: bool = False, empirical: bool = False, margin: float = 0.0,
            solver: Optional[str] = None, pairs: int = 1000, horizon: int = 100, seed: int = 0,
            best_rate: bool = True, progress: bool = False, limits: Optional[bool] = None) -> dict:
    """Run the checks and return the report dictionary (see the module docstring for the verdict).

    ``progress``: show the SDP searches' progress on stderr (a terminal only; they take minutes at paper size).
    ``limits``: also search the lower ends no certificate of this form can beat (:mod:`contraction.limits`);
    None: with ``sdp`` only (at paper size the search takes 10–30 s).
    """
    from contraction.lmi import as_matrices, check_certificate, sharpest_rate
    from .loading import load_model, sha256_of
    t_start = time.perf_counter()
    timings = {}
    t0 = time.perf_counter()
    loaded = load_model(path)
    digest = sha256_of(Path(path))
    timings["load_s"] = time.perf_counter() - t0
    M = as_matrices(loaded.matrices)
    report = {"file": str(path), "sha256": digest, "model": loaded.description, "source": loaded.source,
              "activation": loaded.activation, "sizes": loaded.sizes, "checks": [], "notes": []}
    if loaded.location:
        report["location_in_checkpoint"] = loaded.location
    D11 = loaded.matrices["D11"]
    acyclic = bool(np.all(np.triu(D11) == 0))
    report["acyclic_equilibrium"] = acyclic
    cert_alpha, cert_gamma, contraction_ok = None, None, False
    margin_info, solver_used = None, "closed form (no solver)"
    # the certificate behind the reported rate: its P and ᾱ together make the decay bound
    # |Δx_t| ≤ √cond(P)·ᾱᵗ·|Δx_0|, so they must never come from two different certificates
    bound_P = None

    def sharpen(P, lam, alpha, where=None):
        # where: the model in the exactly scaled coordinates an SDP certificate was checked in (P, λ there)
        t0 = time.perf_counter()
        r = sharpest_rate(M if where is None else where, P, lam, alpha, min_relative_margin=margin)
        timings["sharpest_rate_s"] = timings.get("sharpest_rate_s", 0.0) + time.perf_counter() - t0
        return r

    # 1. the model's own certificate, rebuilt in closed form
    if loaded.ren_model is not None:
        t0 = time.perf_counter()
        cert = loaded.ren_model.certificate()
        Q = S = R = None
        if cert.gamma is None and cert.Q is not None:
            Q, S, R = cert.Q, cert.S, cert.R
        chk = check_certificate(M, cert.P, cert.multiplier, cert.alpha_bar, gamma=cert.gamma, Q=Q, S=S, R=R)
        timings["closed_form_s"] = time.perf_counter() - t0
        rel_ok = chk.contraction.margin >= margin
        entry = {"check": "closed-form certificate", "kind": cert.kind, "alpha_bar": cert.alpha_bar,
                 "P_positive_definite": _pd(chk.P_positive), "multiplier_positive": chk.multiplier_positive,
                 "well_posedness": _pd(chk.well_posed), "contraction": _pd(chk.contraction),
                 "verified": bool(chk.verified and rel_ok)}
        if cert.gamma is not None:
            entry["gamma"] = cert.gamma
            entry["lipschitz"] = _pd(chk.supply)
        elif cert.Q is not None:
            entry["supply"] = {"Q": cert.Q.tolist(), "S": cert.S.tolist(), "R": cert.R.tolist()}
            entry["qsr"] = _pd(chk.supply)
        report["checks"].append(entry)
        if chk.contraction.verified and chk.P_positive.verified and chk.multiplier_positive and rel_ok:
            rate = sharpen(cert.P, cert.multiplier, cert.alpha_bar)
            entry["sharpest_rate"] = _rate_entry(rate, cert.P)
            contraction_ok, cert_alpha = True, rate.alpha_bar
            margin_info = {"contraction_lambda_min": chk.contraction.lambda_min,
                           "contraction_relative": chk.contraction.margin, "rounding_bound": chk.contraction.tau}
            bound_P = cert.P
            if cert.gamma is not None and chk.supply.verified:
                cert_gamma = cert.gamma
                margin_info["lipschitz_lambda_min"] = chk.supply.lambda_min
            elif cert.gamma is not None:
                cert_gamma = _proved_gamma(M, cert, chk, entry, report)
                if cert_gamma is not None:
                    margin_info["lipschitz_lambda_min"] = entry["gamma_proved"]["lambda_min"]
        elif not chk.contraction.verified:
            note = (f"the model's own contraction certificate does not verify in float64 (contraction LMI λ_min "
                    f"{_fmt(chk.contraction.lambda_min, '.3g')} against a rounding bound "
                    f"{_fmt(chk.contraction.tau, '.3g')})")
            if cert.gamma is not None and cert.gamma < SMALL_GAMMA:
                note += (f"; a REN built with γ = {cert.gamma:.3g} is this ill-conditioned by construction (its margin "
                         "shrinks like γ²): build it with γ = 1 and scale its output by the γ wanted")
            report["notes"].append(note + "; --sdp searches a certificate of its own")
        elif not rel_ok:
            report["notes"].append(f"closed-form margin {chk.contraction.margin:.3g} is below --margin {margin:g}")
    else:
        report["notes"].append("the file carries no certificate of its own: only the SDP search can certify it")
        sdp = True

    # the lower ends of the LMI form (checked against the certificates in 3.); they also start the SDP's bisection
    lim = None
    if sdp if limits is None else limits:
        from contraction.limits import LimitsUnavailable, certificate_limits
        t0 = time.perf_counter()
        try:
            lim = certificate_limits(M, gain=M.m > 0 and M.p > 0, seed=seed)
        except LimitsUnavailable as exc:
            report["notes"].append(f"limits of the LMI form not searched: {exc}")
        timings["limits_s"] = time.perf_counter() - t0

    # 2. SDP search
    if sdp:
        from contraction.sdp import SDPError, best_contraction_rate, search_contraction, search_lipschitz
        t0 = time.perf_counter()
        bar = _bar(progress, "SDP best rate" if best_rate else "SDP contraction search")
        try:
            if best_rate:
                res = best_contraction_rate(M, solver=solver, callback=lambda i, k, r: _advance(bar, i, k, r),
                                            lower=None if lim is None else lim.rate_lower)
            else:
                res = search_contraction(M, 1.0, solver=solver)
        except SDPError as exc:
            raise _Unusable(str(exc)) from None
        finally:
            bar.close()
        timings["sdp_contraction_s"] = time.perf_counter() - t0
        how = {"centers": "the method of centres"}.get(res.extra.get("method"), "bisection")
        entry = {"check": "SDP contraction search" + (f" (best rate by {how})" if best_rate else ""),
                 **res.summary(), "contraction": _pd(res.check.contraction) if res.check else None}
        ok = res.verified and res.check.contraction.margin >= margin
        entry["verified"] = bool(ok)
        report["checks"].append(entry)
        if ok:
            rate = sharpen(*res.checked_point[1:], res.alpha_bar, where=res.checked_point[0])
            entry["sharpest_rate"] = _rate_entry(rate, res.P)
            if not contraction_ok or rate.alpha_bar < cert_alpha:
                solver_used = res.solver
                margin_info = {"contraction_lambda_min": res.check.contraction.lambda_min,
                               "contraction_relative": res.check.contraction.margin,
                               "rounding_bound": res.check.contraction.tau}
                cert_alpha, bound_P = rate.alpha_bar, res.P
            contraction_ok = True
        t0 = time.perf_counter()
        bar = _bar(progress, "SDP minimum γ")
        try:
            lres = search_lipschitz(M, solver=solver)
            bar.set_postfix_str(f"γ {lres.gamma:.5g}" if lres.verified and lres.gamma is not None else "none")
            bar.update(1)
        except SDPError as exc:
            raise _Unusable(str(exc)) from None
        finally:
            bar.close()
        timings["sdp_lipschitz_s"] = time.perf_counter() - t0
        report["checks"].append({"check": "SDP minimum Lipschitz bound", **lres.summary(),
                                 "lipschitz": _pd(lres.check.supply) if lres.check else None})
        if lres.verified and lres.gamma is not None:
            cert_gamma = lres.gamma if cert_gamma is None else min(cert_gamma, lres.gamma)
            if not contraction_ok and lres.check.contraction.verified:
                rate = sharpen(*lres.checked_point[1:], 1.0, where=lres.checked_point[0])
                report["checks"][-1]["sharpest_rate"] = _rate_entry(rate, lres.P)
                contraction_ok, cert_alpha, bound_P = True, rate.alpha_bar, lres.P

    # 3. the lower ends of the LMI form: a rate or bound certified below them would be a bug in the checks
    if lim is not None:
        report["limits"] = lim.as_dict()
        k = lim.extra.get("product_length", 1)
        which = ("the model has spectral radius" if k == 1 else
                 f"a product of {k} such models has spectral radius^(1/{k})")
        if contraction_ok and lim.rate_lower > cert_alpha * (1.0 + LIMIT_RTOL):
            report["notes"].append(f"CONTRADICTION: with the slopes fixed {which} "
                                   f"{lim.rate_lower:.6g} > the certified rate {cert_alpha:.6g} — this is a bug; "
                                   "verdict withdrawn")
            contraction_ok = False
        if contraction_ok and cert_gamma is not None and lim.gain_lower is not None and \
                lim.gain_lower > cert_gamma * (1.0 + LIMIT_RTOL):
            report["notes"].append(f"CONTRADICTION: with the slopes fixed the model's gain is {lim.gain_lower:.6g} > "
                                   f"the certified Lipschitz bound {cert_gamma:.6g} — this is a bug; bound withdrawn")
            cert_gamma = None
        if not lim.certifiable:
            report["notes"].append(f"no contraction certificate of this LMI form exists: with the activation's slopes "
                                   f"fixed ({_slopes_text(report['limits']['slopes_at_rate'])}) {which} "
                                   f"{lim.rate_lower:.6g} ≥ 1 (the model itself may still contract: "
                                   "its slopes are the activation's, which the LMIs do not use)")

    # 4. empirical twin trajectories
    if empirical:
        if not acyclic:
            report["notes"].append("empirical test skipped: D11 is not strictly lower triangular")
        else:
            from contraction.empirical import adversarial_bound_share, empirical_contraction, metric_directions
            t0 = time.perf_counter()
            _, step = _explicit_step(loaded.matrices, loaded.activation)
            beta = _sqrt_cond(bound_P) if contraction_ok and bound_P is not None else None
            if M.n == 0:
                report["notes"].append("empirical test skipped: the model has no state")
            else:
                # with a certificate, its metric's eigenvectors first: where its bound can be tight
                directions = metric_directions(bound_P) if contraction_ok and bound_P is not None else None
                er = empirical_contraction(step, M.n, M.m, pairs=pairs, horizon=horizon, seed=seed, beta=beta,
                                           certificate_P=bound_P if contraction_ok else None,
                                           certified_alpha=cert_alpha if contraction_ok else None,
                                           dx_directions=directions)
                report["empirical"] = {"alpha": er.alpha, "beta": er.beta, "pairs": er.pairs, "horizon": er.horizon,
                                       "confidence": {"epsilon": er.epsilon, "delta": er.delta,
                                                      "statement": er.confidence_statement()},
                                       "pareto_front": [{"alpha": a, "beta": b} for a, b in er.front[:10]],
                                       "contradictions": er.contradictions, "directed_pairs": er.directed_pairs,
                                       "bound_share": er.bound_share}
                adversarial = None
                if directions is not None:   # then gradient ascent from the metric's eigenvectors
                    adversarial = adversarial_bound_share(step, bound_P, cert_alpha, M.m, seed=seed,
                                                          horizon=min(horizon, ADVERSARIAL_HORIZON))
                    report["empirical"]["adversarial"] = adversarial
                timings["empirical_s"] = time.perf_counter() - t0
                if er.contradictions or (adversarial is not None and adversarial["share"] > 1.0 + ADVERSARIAL_RTOL):
                    report["notes"].append("CONTRADICTION: simulation violated the certified bound "
                                           "|Δx_t| ≤ √cond(P)·ᾱᵗ|Δx_0| — this is a bug; verdict withdrawn")
                    contraction_ok = False

    # 5. fixed points: one whose Jacobian has spectral radius ≥ 1 refutes contraction in any metric; with a
    # certificate, ρ there can be at most the certified rate (‖∂f/∂x‖_P ≤ ᾱ at every state)
    fp = None
    if acyclic and M.n > 0:
        from contraction.empirical import fixed_point_test
        t0 = time.perf_counter()
        fp = fixed_point_test(loaded.matrices, loaded.activation, seed=seed,
                              equilibrium=_compiled_equilibrium(loaded.matrices["D11"], loaded.activation))
        timings["fixed_points_s"] = time.perf_counter() - t0
        report["fixed_points"] = fp.as_dict()
        if contraction_ok and fp.max_spectral_radius is not None and \
                fp.max_spectral_radius > cert_alpha + fp.tolerance * max(1.0, max(p["jacobian_norm"] for p in fp.points)):
            report["notes"].append(f"CONTRADICTION: a fixed point's Jacobian (or a ray at relu's kink) has spectral "
                                   f"radius {fp.max_spectral_radius:.6g} > the certified rate {cert_alpha:.6g} — "
                                   f"this is a bug; verdict withdrawn")
            contraction_ok = False
    refuted = bool(fp is not None and fp.refuted)
    report.update({
        "verdict": "certified" if contraction_ok else "not certified",
        "contraction_refuted": refuted,
        "contracting": bool(contraction_ok),
        "contraction_rate": cert_alpha if contraction_ok else None,
        "certified_bound": ({"beta": _sqrt_cond(bound_P), "alpha": cert_alpha,
                             "statement": "|Δx_t| ≤ β·αᵗ·|Δx_0| for any two state trajectories driven by the same "
                                          "input (β = √cond(P) of the certificate that proves α)"}
                            if contraction_ok and bound_P is not None else None),
        "lipschitz_bound": cert_gamma if contraction_ok else None,
        "margin": margin_info,
        "solver": solver_used if contraction_ok else (report["checks"][-1].get("solver") if report["checks"] else None),
        "required_relative_margin": margin,
    })
    timings["total_s"] = time.perf_counter() - t_start
    report["timings"] = {k: round(v, 4) for k, v in timings.items()}
    try:
        from importlib.metadata import version
        report["versions"] = {p: version(p) for p in ("ngtc", "numpy", "scipy", "cvxpy", "torch")}
    except Exception:
        pass
    return report


class _Unusable(Exception):
    pass


def _proved_gamma(M, cert, chk, entry: dict, report: dict) -> Optional[float]:
    """The smallest γ the closed-form (P, Λ) proves when the prescribed one fails the float64 check, or None.

    A REN built with a small γ has a Lipschitz-LMI margin that shrinks like γ² against entries that do not, so below
    γ ≈ 10⁻⁴ it drowns in the rounding bound although the construction is exact. The LMI's margin grows with γ, so
    the same certificate proves a slightly larger bound, found by bisection with the same rigorous check
    (:func:`contraction.tightest_gamma`); that bound, not the prescribed one, is what the report may claim.
    """
    from contraction.lmi import lipschitz_lmi
    from contraction.sdp import tightest_gamma
    g = tightest_gamma(M, cert.P, cert.multiplier, cert.alpha_bar, hint=cert.gamma)
    res = None if g is None else lipschitz_lmi(M, cert.P, cert.multiplier, g, cert.alpha_bar).verify()
    why = (f"the prescribed γ = {cert.gamma:.6g} is not verifiable in float64 with the construction's certificate "
           f"(Lipschitz LMI λ_min {_fmt(chk.supply.lambda_min, '.3g')} against a rounding bound "
           f"{_fmt(chk.supply.tau, '.3g')})")
    if res is None or not res.verified:   # tightest_gamma returns a verified γ; never claim one that did not re-check
        report["notes"].append(why + ", nor is any γ up to 4³⁰ times it: no Lipschitz bound is claimed")
        return None
    entry["gamma_proved"] = {"gamma": g, **_pd(res)}
    report["notes"].append(why + f"; the same (P, Λ) proves γ = {g:.6g}. Below γ ≈ 10⁻⁴ the construction's margin "
                           "shrinks like γ²: a REN built with γ = 1 and its output scaled by the γ wanted keeps it")
    return g


def _bar(progress: bool, desc: str):
    """A progress bar on stderr, shown only on a terminal (``disable=None``), so reports and logs stay clean."""
    from tqdm import tqdm
    return tqdm(total=1, desc=desc, file=sys.stderr, leave=False, disable=None if progress else True)


def _advance(bar, probe: int, probes: int, res) -> None:
    """One probe of the rate search done: ``probes`` is the number the search makes (1 when ᾱ = 1 fails; None
    when it is not known in advance, as under the method of centres)."""
    bar.total = probes
    bar.set_postfix_str(f"ᾱ {res.alpha_bar:.5g} {'certified' if res.verified else 'not certified'}")
    bar.update(1)


def _rate_entry(rate, P) -> dict:
    """The sharpened rate of one certificate, with the β = √cond(P) that goes with it."""
    return {"alpha_bar": rate.alpha_bar, "prescribed": rate.prescribed, "beta": _sqrt_cond(P),
            "contraction": _pd(rate.check)}


def _sqrt_cond(P) -> float:
    from contraction.empirical import metric_beta
    return 1.0 if P is None else metric_beta(P)


def _slopes_text(d: dict) -> str:
    parts = [f"{d[k]} at {k}" for k in ("zero", "one") if d[k]] + ([f"{d['between']} between"] if d["between"] else [])
    return ", ".join(parts)


def _fmt(x, spec=".4g"):
    return "—" if x is None else format(x, spec)


def _refuted_or_not_shown(report: dict) -> str:
    fp = report.get("fixed_points") or {}
    if not report.get("contraction_refuted"):
        return "not shown"
    worst = max(fp["points"], key=lambda p: p["spectral_radius"])
    what = ("a fixed point's Jacobian has spectral radius" if "kink" not in worst else
            "at a fixed point on relu's kink, a linear piece stretches a ray by")
    return f"no, refuted: {what} {fp['max_spectral_radius']:.6g} ≥ 1, so some pairs near it separate"


def render(report: dict) -> str:
    """Human-readable report."""
    s = report["sizes"]
    lines = [f"verify.certify — {report['file']}",
             f"  model      {report['model']}, activation {report['activation']}"
             + ("" if report.get("acyclic_equilibrium", True) else " (D11 not triangular)"),
             f"  sizes      input m={s['input_dim']}, state n={s['state_dim']}, hidden q={s['hidden_dim']}, output p={s['output_dim']}",
             f"  sha256     {report['sha256']}", "", "  checks"]
    for c in report["checks"]:
        mark = "verified" if c.get("verified") else "NOT verified"
        lines.append(f"    - {c['check']}: {mark}")
        con = c.get("contraction")
        if con:
            lines.append(f"        contraction LMI (size {con['size']}): λ_min = {_fmt(con['lambda_min'])}, "
                         f"relative margin {_fmt(con['relative_margin'])}, rounding bound τ = {_fmt(con['tau'])}"
                         + (" (not finite: the entries are near float64's limits, so nothing is shown)"
                            if con["tau"] is None and con["lambda_min"] is not None else ""))
        for key, label in (("lipschitz", "Lipschitz LMI"), ("qsr", "(Q,S,R) LMI")):
            if c.get(key):
                r = c[key]
                lines.append(f"        {label} (size {r['size']}): λ_min = {_fmt(r['lambda_min'])}, "
                             f"{'verified' if r['verified'] else 'NOT verified'}")
        if "solver" in c:
            lines.append(f"        solver {c['solver']}, status {c['status']}, {c['solve_time_s']} s"
                         + (f", ᾱ = {_fmt(c['alpha_bar'])}" if c.get("alpha_bar") is not None else "")
                         + (f", γ = {_fmt(c['gamma'])}" if c.get("gamma") is not None else "")
                         + (f"; solved in balanced coordinates (scales {_fmt(c['balance_range'][0], '.3g')} to "
                            f"{_fmt(c['balance_range'][1], '.3g')})" if c.get("balanced") else "")
                         + (f", checked in {c['checked_in']}" if c.get("balanced") and "checked_in" in c else "")
                         + (f"; output in the units ỹ = {_fmt(c['output_scale'], '.3g')}·y (γ too large for the solver "
                            "in the file's), the bound divided back exactly" if "output_scale" in c else ""))
        elif "alpha_bar" in c:
            lines.append(f"        prescribed ᾱ = {c['alpha_bar']}" + (f", γ = {c['gamma']}" if "gamma" in c else ""))
        gp = c.get("gamma_proved")
        if gp:
            lines.append(f"        same (P, Λ) at γ = {_fmt(gp['gamma'], '.6g')} (from {_fmt(c['gamma'], '.6g')}): "
                         f"λ_min = {_fmt(gp['lambda_min'])}, τ = {_fmt(gp['tau'])}, verified (the smallest γ this "
                         "certificate proves in float64)")
        sr = c.get("sharpest_rate")
        if sr and sr["alpha_bar"] < sr["prescribed"]:
            lines.append(f"        same (P, Λ) at ᾱ = {_fmt(sr['alpha_bar'], '.6g')} (from {_fmt(sr['prescribed'], '.6g')}): λ_min = {_fmt(sr['contraction']['lambda_min'])}, "
                         f"τ = {_fmt(sr['contraction']['tau'])}, verified (the sharpest rate this certificate proves)")
    lim = report.get("limits")
    if lim:
        lines += ["", f"  limits of the LMI form (the activation's slopes fixed; search by gradient ascent, "
                      f"{lim['evaluations']} linear models)"]
        certified = report["checks"] and report.get("contracting")
        rate = report.get("contraction_rate") if certified else None
        k = lim.get("product_length", 1)
        where = (f"at slopes {_slopes_text(lim['slopes_at_rate'])}" if k == 1 else
                 f"of a product of {k} models with slopes fixed ({_slopes_text(lim['slopes_at_rate'])}), to the 1/{k}")
        lines.append(f"    no certificate proves a rate below ᾱ = {_fmt(lim['rate_lower'], '.6g')} "
                     f"(spectral radius {where})"
                     + (f"; certified {_fmt(rate, '.6g')}, {_fmt(rate - lim['rate_lower'], '.3g')} above it"
                        if rate is not None else ""))
        if lim.get("gain_lower") is not None:
            gamma = report.get("lipschitz_bound") if certified else None
            periods = lim.get("gain_product_length", 1)
            how = ("H∞ norm at slopes" if periods == 1 else "ℓ2 gain with the slopes switching between two choices,"
                   if periods == 2 else f"ℓ2 gain with the slopes switching periodically through {periods} choices,")
            lines.append(f"    no certificate proves a Lipschitz bound below γ = {_fmt(lim['gain_lower'], '.6g')} "
                         f"({how} {_slopes_text(lim['slopes_at_gain'])})"
                         + (f"; certified {_fmt(gamma, '.6g')}, {_fmt(gamma / lim['gain_lower'], '.4g')}× it"
                            if gamma is not None else ""))
    if "empirical" in report:
        e = report["empirical"]
        lines += ["", "  empirical (twin trajectories, same inputs)",
                  f"    fitted α = {_fmt(e['alpha'])} for β = {_fmt(e['beta'])} over {e['pairs']} pairs × {e['horizon']} steps"]
        if e["alpha"] >= 1.0:   # no rate below 1 fits: the pairs did not come together over the horizon
            lines.append(f"    no contraction seen over the horizon: the largest distance ratio |Δx_t|/|Δx_0| was "
                         f"{_fmt(e['beta'])} (evidence against contraction, not a proof either way)")
        else:
            lines.append(f"    {e['confidence']['statement']}")
        share = e.get("bound_share")
        if share and share.get("sampled") is not None:
            directed = (f", {e['directed_pairs']} more along the metric's eigenvectors {_fmt(share['directed'], '.3g')}"
                        if share.get("directed") is not None else "")
            lines.append(f"    largest share of the certified bound √cond(P)·ᾱᵗ reached: sampled pairs "
                         f"{_fmt(share['sampled'], '.3g')}{directed} (1 would be the bound attained)")
        adv = e.get("adversarial")
        if adv:
            lines.append(f"    gradient ascent from the {adv['pairs']} eigenvector pairs ({adv['iters']} steps, "
                         f"{adv['horizon']}-step horizon) reached {_fmt(adv['share'], '.3g')} of it")
        if e["contradictions"]:
            lines.append(f"    !!! {len(e['contradictions'])} CONTRADICTIONS of the certified bound, e.g. {e['contradictions'][0]}")
    fp = report.get("fixed_points")
    if fp and not fp.get("skipped"):
        lines += ["", "  fixed points (Newton from the origin and random states, constant inputs)"]
        if fp["points"]:
            worst = max(fp["points"], key=lambda p: p["spectral_radius"])
            kink = worst.get("kink")
            what = ("largest spectral radius of the Jacobian ρ" if kink is None else
                    f"largest growth along a ray of a linear piece at relu's kink ({kink['neurons']} neuron(s) there; "
                    f"flown {kink['flown_steps']} steps) λ")
            lines.append(f"    {len(fp['points'])} found; {what} = "
                         f"{_fmt(worst['spectral_radius'], '.6g')} at |x*| = {_fmt(worst['state_norm'])}, "
                         f"|u| = {_fmt(worst['input_norm'])} (residual {_fmt(worst['residual'], '.2g')})"
                         + ("  ≥ 1: contraction is refuted" if fp["refuted"] else ""))
        else:
            lines.append("    none found (nothing is refuted)")
    for note in report["notes"]:
        lines.append(f"  note: {note}")
    m = report.get("margin") or {}
    lines += ["", f"  VERDICT: {report['verdict'].upper()}",
              f"    contracting: {'yes' if report['contracting'] else _refuted_or_not_shown(report)}"
              f"; certified rate ᾱ = {_fmt(report['contraction_rate'])}"
              f"; Lipschitz bound γ = {_fmt(report['lipschitz_bound'])}"]
    b = report.get("certified_bound")
    if b:
        lines.append(f"    decay bound: |Δx_t| ≤ {_fmt(b['beta'])}·{_fmt(b['alpha'])}ᵗ·|Δx_0| "
                     f"for any two state trajectories under the same input")
    if m:
        lines.append(f"    margin: λ_min = {_fmt(m.get('contraction_lambda_min'))} "
                     f"(relative {_fmt(m.get('contraction_relative'))}), rounding bound {_fmt(m.get('rounding_bound'))}; "
                     f"verified in floating point")
    lines.append(f"    time: {report['timings']['total_s']:.3f} s")
    return "\n".join(lines)


def _parser():
    ap = ArgumentParser(prog="python -m verify.certify", description=(
        "Certify contraction (and a Lipschitz bound) of a REN file, a checkpoint containing one, "
        "or an .npz of explicit matrices. Exit 0 certified, 1 not certified, 2 unusable input."))
    ap.add_argument("path", help="ren.save file (.pt), controller checkpoint, or .npz of explicit matrices")
    ap.add_argument("--json", metavar="OUT", help="also write the report as JSON to OUT")
    ap.add_argument("--sdp", action="store_true", help="also search a certificate by SDP (best rate, smallest γ)")
    ap.add_argument("--empirical", action="store_true", help="also run twin-trajectory tests and fit (β, α)")
    ap.add_argument("--limits", action="store_true",
                    help="also search the lowest rate and bound any certificate of this form can prove (on with --sdp)")
    ap.add_argument("--margin", type=float, default=0.0,
                    help="smallest relative LMI margin λ_min/‖M‖ accepted (default 0: any verified margin)")
    ap.add_argument("--solver", choices=["CLARABEL", "SCS", "BARRIER", "clarabel", "scs", "barrier"],
                    help="SDP solver (default: by size)")
    ap.add_argument("--pairs", type=int, default=1000, help="twin pairs for --empirical (default 1000)")
    ap.add_argument("--horizon", type=int, default=100, help="steps per pair for --empirical (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quiet", action="store_true", help="print only the verdict line")
    ap.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return ap


def main(argv=None) -> int:
    """The command ``python -m verify.certify``; returns 0 certified, 1 not certified, 2 unusable input."""
    args = _parser().parse_args(argv)
    if not (math.isfinite(args.margin) and 0 <= args.margin < 1) or args.pairs < 2 or args.horizon < 1:
        print("error: --margin must lie in [0, 1), --pairs ≥ 2 and --horizon ≥ 1", file=sys.stderr)
        return EXIT_ERROR
    from ._cli import run_check, write_json
    report = run_check(lambda: certify(args.path, sdp=args.sdp, empirical=args.empirical, margin=args.margin,
                                       solver=args.solver.upper() if args.solver else None, pairs=args.pairs,
                                       horizon=args.horizon, seed=args.seed, progress=not args.quiet,
                                       limits=True if args.limits else None),
                       args.path, args.debug)
    if report is None or not write_json(args.json, report, _json_default):
        return EXIT_ERROR
    print(f"{report['verdict']}: {args.path}" if args.quiet else render(report))
    return EXIT_CERTIFIED if report["contracting"] else EXIT_NOT_CERTIFIED


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(type(o).__name__)


if __name__ == "__main__":
    sys.exit(main())
