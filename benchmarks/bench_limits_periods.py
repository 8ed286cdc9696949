"""Do slopes switching through longer periods raise the γ floor of ``contraction.certificate_limits``?

The gain's lower end tries constant slopes and then slopes switching periodically, the ℓ2 gain of the lifted periodic
model: ``switching=k`` tries periods up to k, each started from the best cycle one shorter (the default, 3 since
2026-12-25, was 2 before this benchmark).
Measured on the 16 random RENs of ``bench_limits.py`` (the same sizes, seeds and scales) at k = 1–4, and on the
shipped NGTC Q (``models/ngtc.pt``) at k = 2 and 4: the floor, its relative rise over k = 2, the period at which it
was found and the search's time. Where ``benchmarks/results/bench_limits.json`` holds a model's verified SDP γ it is
copied beside, with the gap (SDP − floor) / SDP (no SDP is solved here).

Run: ``python benchmarks/bench_limits_periods.py``; writes benchmarks/results/bench_limits_periods.json.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._common import RESULTS, no_options, write  # noqa: E402
from benchmarks.bench_limits import SHIPPED, random_models  # noqa: E402
from contraction.limits import certificate_limits  # noqa: E402
from contraction.lmi import as_matrices  # noqa: E402

PERIODS = (1, 2, 3, 4)
SHIPPED_PERIODS = (2, 4)


def floors(M, periods):
    out = {}
    for k in periods:
        t0 = time.perf_counter()
        lim = certificate_limits(M, switching=k)
        out[str(k)] = {"gain_lower": lim.gain_lower, "found_at_period": lim.extra.get("gain_product_length"),
                       "s": round(time.perf_counter() - t0, 3)}
    base = out["2"]["gain_lower"]
    for row in out.values():
        row["rise_over_period_2"] = None if base is None or row["gain_lower"] is None else (
            row["gain_lower"] / base - 1.0)
    return out


def main():
    no_options(__doc__)
    previous = RESULTS / "bench_limits.json"
    sdp = {}
    if previous.exists():
        sdp = {r["model"]: r.get("gamma_sdp") for r in json.loads(previous.read_text())["random"]}
    rows = []
    for name, _, _, M in random_models():
        row = {"model": name, "periods": floors(M, PERIODS), "gamma_sdp": sdp.get(name)}
        if row["gamma_sdp"]:
            for r in row["periods"].values():
                r["gamma_gap"] = (row["gamma_sdp"] - r["gain_lower"]) / row["gamma_sdp"]
        rows.append(row)
        print(name, {k: round(v["gain_lower"], 6) for k, v in row["periods"].items()},
              {k: v["s"] for k, v in row["periods"].items()}, flush=True)
    shipped = None
    if SHIPPED.exists():
        from verify.loading import load_model
        shipped = {"model": "shipped NGTC Q",
                   "periods": floors(as_matrices(load_model(str(SHIPPED)).matrices), SHIPPED_PERIODS)}
        print(shipped, flush=True)
    rises = {k: [r["periods"][str(k)]["rise_over_period_2"] for r in rows] for k in PERIODS}
    summary = {"random_models": len(rows),
               "rise_over_period_2_max": {str(k): float(max(v)) for k, v in rises.items()},
               "models_raised_by_longer_periods": int(sum(
                   max(r["periods"][str(k)]["rise_over_period_2"] for k in PERIODS if k > 2) > 1e-9 for r in rows)),
               "time_ratio_to_period_2_median": {str(k): float(np.median(
                   [r["periods"][str(k)]["s"] / r["periods"]["2"]["s"] for r in rows])) for k in PERIODS}}
    print(summary)
    write("bench_limits_periods", {"summary": summary, "random": rows, "shipped": shipped})


if __name__ == "__main__":
    main()
