"""Does the SDP certificate search depend on the units of a model's state? As given against balanced.

RENs of every kind this package certifies by SDP alone when they come as ``.npz`` (contracting and Lipschitz,
input 3, state 8, hidden 32, output 2), exported, then put in other units: x = diag(t) x̃, w = diag(s) w̃ with
log2 t, log2 s drawn uniformly from [−k/2, k/2] (so the scales spread up to 2^k; not powers of two, so the
balancing cannot simply undo them). The same system in other units: contraction and the LMI's best γ do not
change. For each spread k, ``search_contraction`` at ᾱ = 1 and ``search_lipschitz`` run as given
(``balance=False``) and with the default (``balance=None``: balanced where a scale lies outside [1/16, 16]).
Reported: how many are certified, and γ over γ found for the model in its own units (the default path at k = 0).

Run: ``python benchmarks/bench_units.py``; writes benchmarks/results/bench_units.json.
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import no_options, write  # noqa: E402
import ren  # noqa: E402
from contraction.sdp import search_contraction, search_lipschitz  # noqa: E402

SPREADS = (0, 8, 12, 16, 24, 32)
MODELS = 6      # per kind


def in_units(E, t, s):
    return dict(A=E["A"] * t[None, :] / t[:, None], B1=E["B1"] * s[None, :] / t[:, None], B2=E["B2"] / t[:, None],
                C1=E["C1"] * t[None, :] / s[:, None], D11=E["D11"] * s[None, :] / s[:, None], D12=E["D12"] / s[:, None],
                C2=E["C2"] * t[None, :], D21=E["D21"] * s[None, :], D22=E["D22"])


def main():
    no_options(__doc__)
    models = []
    for i in range(MODELS):
        for kind in ("contracting", "lipschitz"):
            m = (ren.ContractingREN(3, 8, 32, 2, seed=i, dtype=torch.float64) if kind == "contracting"
                 else ren.LipschitzREN(3, 8, 32, 2, gamma=2.0, seed=i, dtype=torch.float64))
            models.append((kind, i, m.explicit(torch.float64).detach().numpy()))
    reference = {}   # γ of each model in its own units (k = 0, default path)
    rows = []
    for k in SPREADS:
        row = {"spread_log2": k, "models": len(models)}
        for mode, balance in (("default", None), ("as_given", False)):
            contracting, gammas, seconds = 0, {}, 0.0
            for kind, i, E in models:
                g = np.random.default_rng([k, i, kind == "lipschitz"])
                t = np.exp2(g.uniform(-k / 2, k / 2, E["A"].shape[0]))
                s = np.exp2(g.uniform(-k / 2, k / 2, E["D11"].shape[0]))
                U = in_units(E, t, s)
                t0 = time.perf_counter()
                c = search_contraction(U, 1.0, balance=balance)
                lip = search_lipschitz(U, balance=balance)
                seconds += time.perf_counter() - t0
                contracting += bool(c.verified)
                if lip.verified:
                    gammas[(kind, i)] = lip.gamma
            if k == 0 and mode == "default":
                reference = dict(gammas)
            ratios = [gammas[key] / reference[key] for key in gammas if key in reference]
            row[mode] = {"contraction_certified": contracting, "lipschitz_certified": len(gammas),
                         "gamma_over_own_units": [min(ratios), max(ratios)] if ratios else None,
                         "seconds": round(seconds, 2)}
        rows.append(row)
        print(f"spread 2^{k}: as given {row['as_given']['contraction_certified']}/{len(models)} contracting, "
              f"{row['as_given']['lipschitz_certified']} with γ {row['as_given']['gamma_over_own_units']}; "
              f"default {row['default']['contraction_certified']}/{len(models)}, "
              f"{row['default']['lipschitz_certified']} with γ {row['default']['gamma_over_own_units']}", flush=True)
    write("bench_units", {"sizes": {"input": 3, "state": 8, "hidden": 32, "output": 2}, "rows": rows})


if __name__ == "__main__":
    main()
