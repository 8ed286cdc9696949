"""How far are the certified rates and bounds from what any certificate of the LMI form can prove?

``contraction.certificate_limits`` gives lower ends (the spectral radius and H∞ norm of the model with its activation's
slopes fixed, maximised over the slopes by gradient ascent); the SDP searches give upper ends (the best rate by
``best_contraction_rate``, the smallest γ by ``search_lipschitz``, each re-verified). The best certificate of the form
lies between. Measured on random RENs (contracting and Lipschitz, γ = 2; their direct parameters at the
initialisation and ×2) at two sizes, and on the shipped NGTC Q (``models/ngtc.pt``; its SDP ends are read from
``results/ngtc_certificate_sdp.json``, written by ``verify.certify models/ngtc.pt --sdp``, minutes).
Reported per model: both ends, the gap (upper − lower) / upper, the closed-form certificate's rate and bound, the
time of the lower ends' search, and the SDP bisection for the best rate with its bracket from 0 and from the lower end
(``best_contraction_rate(lower=…)``, as ``verify.certify --sdp`` runs it): probes, time, rate.

Run: ``python benchmarks/bench_limits.py``; writes benchmarks/results/bench_limits.json.
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import no_options, write  # noqa: E402
import ren  # noqa: E402
from contraction.limits import certificate_limits  # noqa: E402
from contraction.lmi import as_matrices, sharpest_rate  # noqa: E402
from contraction.sdp import best_contraction_rate, search_lipschitz  # noqa: E402

SIZES = ((4, 16), (8, 32))   # (state, hidden); input 3, output 2 (at 16, 64 the SDP takes minutes per model)
SEEDS = (0, 1)
SCALES = (1.0, 2.0)
SHIPPED = Path(__file__).resolve().parents[1] / "models" / "ngtc.pt"
SDP_REPORT = Path(__file__).resolve().parents[1] / "results" / "ngtc_certificate_sdp.json"


def measure(name, M, closed_rate, closed_gamma, tol=1e-4):
    t0 = time.perf_counter()
    lim = certificate_limits(M)
    t_lim = time.perf_counter() - t0
    t0 = time.perf_counter()
    rate = best_contraction_rate(M, tol=tol)
    t_rate = time.perf_counter() - t0
    t0 = time.perf_counter()
    started = best_contraction_rate(M, tol=tol, lower=lim.rate_lower)   # the bracket from the lower end
    t_started = time.perf_counter() - t0
    t0 = time.perf_counter()
    gam = search_lipschitz(M)
    t_sdp = t_rate + time.perf_counter() - t0
    row = {"model": name, "rate_lower": lim.rate_lower, "rate_sdp": rate.alpha_bar if rate.verified else None,
           "rate_closed_form": closed_rate, "gain_lower": lim.gain_lower,
           "gamma_sdp": gam.gamma if gam.verified else None, "gamma_closed_form": closed_gamma,
           "limits_s": round(t_lim, 3), "limits_evaluations": lim.evaluations, "sdp_s": round(t_sdp, 2),
           "solver": rate.solver, "product_length": lim.extra["product_length"],
           "bisection": {"probes": rate.extra["bisection_probes"], "s": round(t_rate, 2),
                         "from_lower_probes": started.extra["bisection_probes"], "from_lower_s": round(t_started, 2),
                         "from_lower_rate": started.alpha_bar if started.verified else None}}
    if row["rate_sdp"] is not None:
        row["rate_gap"] = (row["rate_sdp"] - lim.rate_lower) / row["rate_sdp"]
    if row["gamma_sdp"] is not None and lim.gain_lower is not None:
        row["gamma_gap"] = (row["gamma_sdp"] - lim.gain_lower) / row["gamma_sdp"]
    print(f"{name:28s} ᾱ ∈ [{lim.rate_lower:.5f}, {row['rate_sdp'] or float('nan'):.5f}] (closed form "
          f"{closed_rate:.5f})  γ ∈ [{lim.gain_lower or float('nan'):.4f}, {row['gamma_sdp'] or float('nan'):.4f}]"
          f"{'' if closed_gamma is None else f' (closed form {closed_gamma:.4f})'}  limits {t_lim:.2f} s, "
          f"SDP {t_sdp:.1f} s", flush=True)
    return row


def random_models():
    """The benchmark's random RENs, in order: (name, fields, net, explicit matrices); bench_limits_periods.py uses
    the same."""
    for n, q in SIZES:
        for seed in SEEDS:
            for scale in SCALES:
                for kind in ("contracting", "lipschitz"):
                    net = (ren.ContractingREN(3, n, q, 2, seed=seed, dtype=torch.float64) if kind == "contracting"
                           else ren.LipschitzREN(3, n, q, 2, gamma=2.0, seed=seed, dtype=torch.float64))
                    with torch.no_grad():
                        for p in net.parameters():
                            p.mul_(scale)
                    fields = {"kind": kind, "state": n, "hidden": q, "seed": seed, "scale": scale}
                    yield f"{kind} n{n} q{q} s{seed} ×{scale:g}", fields, net, as_matrices(net.explicit(torch.float64))


def main():
    no_options(__doc__)
    rows = []
    for name, fields, net, M in random_models():
        cert = net.certificate()
        closed = sharpest_rate(M, cert.P, cert.multiplier, cert.alpha_bar, decimals=6).alpha_bar
        rows.append({**fields, **measure(name, M, closed, cert.gamma)})
    shipped = None
    if SHIPPED.exists():
        # the SDP side from the committed `verify.certify --sdp` report (its searches take minutes here)
        import json
        from verify.loading import load_model
        loaded = load_model(str(SHIPPED))
        M = as_matrices(loaded.matrices)
        cert = loaded.ren_model.certificate()
        closed = sharpest_rate(M, cert.P, cert.multiplier, cert.alpha_bar).alpha_bar
        t0 = time.perf_counter()
        lim = certificate_limits(M)
        t_lim = time.perf_counter() - t0
        shipped = {"model": "shipped NGTC Q", "rate_lower": lim.rate_lower, "rate_closed_form": closed,
                   "gain_lower": lim.gain_lower, "gamma_closed_form": cert.gamma, "limits_s": round(t_lim, 2),
                   "limits_evaluations": lim.evaluations, "product_length": lim.extra["product_length"]}
        if SDP_REPORT.exists():
            rep = json.loads(SDP_REPORT.read_text())
            shipped.update({"rate_sdp": rep["contraction_rate"], "gamma_sdp": rep["lipschitz_bound"],
                            "sdp_report": str(SDP_REPORT.relative_to(SHIPPED.parents[1])),
                            "sdp_report_sha256": rep["sha256"]})
            shipped["rate_gap"] = (shipped["rate_sdp"] - lim.rate_lower) / shipped["rate_sdp"]
            shipped["gamma_gap"] = (shipped["gamma_sdp"] - lim.gain_lower) / shipped["gamma_sdp"]
        print(shipped, flush=True)
    gaps = [r["rate_gap"] for r in rows if "rate_gap" in r]
    ggaps = [r["gamma_gap"] for r in rows if "gamma_gap" in r]
    summary = {"random_models": len(rows), "rate_gap_median": float(np.median(gaps)), "rate_gap_max": float(max(gaps)),
               "gamma_gap_median": float(np.median(ggaps)), "gamma_gap_max": float(max(ggaps)),
               "limits_s_median": float(np.median([r["limits_s"] for r in rows])),
               "bisection_time_ratio_median": float(np.median([r["bisection"]["from_lower_s"] / r["bisection"]["s"]
                                                               for r in rows])),
               "bisection_time_ratio_with_limits_median": float(np.median(
                   [(r["bisection"]["from_lower_s"] + r["limits_s"]) / r["bisection"]["s"] for r in rows])),
               "bisection_rate_diff_max": float(max(abs(r["bisection"]["from_lower_rate"] - r["rate_sdp"])
                                                    for r in rows))}
    print(summary)
    write("bench_limits", {"summary": summary, "random": rows, "shipped": shipped})


if __name__ == "__main__":
    main()
