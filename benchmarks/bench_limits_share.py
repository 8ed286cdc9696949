"""How close do the lower ends of the LMI form come to the certificates RENs carry by construction?

150 random RENs (contracting with ᾱ drawn on [0.5, 1], Lipschitz with γ on [0.3, 5], a third of them with ᾱ too;
state 1–6, hidden 1–16, direct parameters scaled ×0.5–4 after the initialisation, so far from it): the closed-form
certificate's sharpest rate (``contraction.sharpest_rate``, 8 decimals, verified) and prescribed γ against
``contraction.certificate_limits`` (60 ascent steps per start). A share above 1 would be a wrong certificate (or a
wrong lower end); close to 1 says the search finds where a certificate is tight. No SDP is solved.

Run: ``python benchmarks/bench_limits_share.py``; writes benchmarks/results/bench_limits_share.json.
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

MODELS = 150


def main():
    no_options(__doc__)
    rng = np.random.default_rng(7)
    rows = []
    t_all = time.perf_counter()
    for i in range(MODELS):
        n, q, scale, kind = int(rng.integers(1, 7)), int(rng.integers(1, 17)), float(rng.uniform(0.5, 4)), i % 3
        if kind == 0:
            gamma = None
            net = ren.ContractingREN(2, n, q, 2, alpha_bar=float(rng.uniform(0.5, 1)), seed=i, dtype=torch.float64)
        else:
            gamma = float(rng.uniform(0.3, 5))
            alpha = float(rng.uniform(0.6, 1)) if kind == 2 else 1.0
            net = ren.LipschitzREN(2, n, q, 2, gamma=gamma, alpha_bar=alpha, seed=i, dtype=torch.float64)
        with torch.no_grad():
            for p in net.parameters():
                p.mul_(scale)
        M = as_matrices(net.explicit(torch.float64))
        cert = net.certificate()
        rate = sharpest_rate(M, cert.P, cert.multiplier, cert.alpha_bar, decimals=8)
        t0 = time.perf_counter()
        lim = certificate_limits(M, iterations=60)
        rows.append({"state": n, "hidden": q, "scale": scale, "verified": bool(rate.check.verified),
                     "rate": rate.alpha_bar, "rate_lower": lim.rate_lower,
                     "rate_share": lim.rate_lower / rate.alpha_bar,
                     "product_length": lim.extra["product_length"], "gamma": gamma, "gain_lower": lim.gain_lower,
                     "gamma_share": None if gamma is None else lim.gain_lower / gamma,
                     "limits_s": round(time.perf_counter() - t0, 3)})
    rs = np.array([r["rate_share"] for r in rows])
    gs = np.array([r["gamma_share"] for r in rows if r["gamma_share"] is not None])
    summary = {"models": len(rows), "verified": sum(r["verified"] for r in rows),
               "rate_share_max": float(rs.max()), "rate_share_median": float(np.median(rs)),
               "gamma_share_max": float(gs.max()), "gamma_share_median": float(np.median(gs)),
               "above_one": int((rs > 1).sum() + (gs > 1).sum()),
               "products_raised": sum(r["product_length"] > 1 for r in rows),
               "wall_s": round(time.perf_counter() - t_all, 1)}
    print(summary)
    write("bench_limits_share", {"summary": summary, "models": rows})


if __name__ == "__main__":
    main()
