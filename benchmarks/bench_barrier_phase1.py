"""How central must a rate probe's point be? The barrier's phase-I stop (``contraction.barrier.PHASE1_RELATIVE_GAP``).

A contraction probe of :func:`contraction.best_contraction_rate` (the method of centres) is a feasibility problem:
the barrier ends its phase I once the margin t < 0 is known to within ``PHASE1_RELATIVE_GAP`` of itself, and the
next probe is the rate ``sharpest_rate`` proves at that point. A looser stop takes fewer Newton steps per probe but
may leave a less central point, hence a smaller step of the rate and more probes. This measures the whole search,
for each value in ``--gaps``, in one process, the order rotated by model (this machine is shared and noisy: compare
ratios to the first value): wall time, probes, Newton steps, the verified rate. The shipped value is 0.3 since
2026-12-25 (0.1 before; this benchmark's first run, docs/benchmarks.md).

Models: random contracting RENs as in ``bench_sdp_solvers.py`` (``--sizes``, ``--models``), and with ``--shipped``
the shipped Q, ``models/ngtc.pt`` (rate LMI size 320; about 3 minutes per value).

Run: ``python benchmarks/bench_barrier_phase1.py [--gaps 0.1,0.3,0.5] [--sizes 48,80] [--models 4] [--shipped]
[--out FILE]``; writes ``benchmarks/results/barrier_phase1.json``.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._common import RESULTS, machine  # noqa: E402
from benchmarks.bench_barrier_extend import _models, _run  # noqa: E402
from benchmarks.bench_sdp_solvers import IO  # noqa: E402


def main() -> None:
    from verify._cli import ArgumentParser
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaps", default="0.1,0.3,0.5", help="values of PHASE1_RELATIVE_GAP, comma separated; the first "
                                                         "is the reference of the ratios")
    ap.add_argument("--sizes", default="48,80", help="contraction-LMI sizes 2n + q of random RENs (empty: none)")
    ap.add_argument("--models", type=int, default=4, help="random models per size (half of them perturbed)")
    ap.add_argument("--shipped", action="store_true", help="also the shipped Q, models/ngtc.pt")
    ap.add_argument("--out", default=str(RESULTS / "barrier_phase1.json"))
    args = ap.parse_args()
    try:
        gaps = [float(g) for g in args.gaps.split(",") if g.strip()]
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        ap.error("--gaps must be numbers and --sizes integers, separated by commas")
    if len(gaps) < 2 or any(not 0.0 < g < 1.0 for g in gaps):
        ap.error("--gaps needs at least two values in (0, 1)")
    names = [f"gap {g:g}" for g in gaps]
    rows = []
    for name, index, M in _models(ap, sizes, args.models, args.shipped):
        n, q = M["A"].shape[0], M["D11"].shape[0]
        order = list(range(len(gaps)))
        order = order[index % len(gaps):] + order[:index % len(gaps)]
        runs = {}
        for i in order:
            runs[names[i]] = _run("rate", M, names[i], {"PHASE1_RELATIVE_GAP": gaps[i]})
        ref = runs[names[0]]
        row = {"model": name, "lmi_size": 2 * n + q, "runs": [runs[k] for k in names]}
        for k in names[1:]:
            r = runs[k]
            r["wall_ratio"] = r["wall_s"] / ref["wall_s"]
            r["newton_ratio"] = r["newton"] / max(1, ref["newton"])
            r["rate_change"] = None if r["value"] is None or ref["value"] is None else r["value"] - ref["value"]
        rows.append(row)
        print(f"{name:22s} (size {2 * n + q:3d}): " + "; ".join(
            f"{k} {runs[k]['wall_s']:7.2f} s {runs[k]['solves']} probes {runs[k]['newton']:4d} steps ᾱ "
            f"{runs[k]['value']}" for k in names), flush=True)
    summary = []
    for k in sorted({r["lmi_size"] for r in rows}):
        here = [r for r in rows if r["lmi_size"] == k]
        for j, g in enumerate(gaps[1:], 1):
            runs = [r["runs"][j] for r in here]
            summary.append({"lmi_size": k, "gap": g, "against": gaps[0], "models": len(here),
                            "wall_ratio_median": float(np.median([r["wall_ratio"] for r in runs])),
                            "newton_ratio_median": float(np.median([r["newton_ratio"] for r in runs])),
                            "probes": [r["solves"] for r in runs],
                            "reference_probes": [r["runs"][0]["solves"] for r in here],
                            "rate_change_max": max((r["rate_change"] for r in runs if r["rate_change"] is not None),
                                                   default=None),
                            "rate_change_min": min((r["rate_change"] for r in runs if r["rate_change"] is not None),
                                                   default=None),
                            "all_verified": all(x["verified"] for r in here for x in r["runs"])})
    for s in summary:
        print(f"size {s['lmi_size']:3d} ({s['models']} models) gap {s['gap']:g} against {s['against']:g}: wall "
              f"{s['wall_ratio_median']:.2f}, Newton steps {s['newton_ratio_median']:.2f}, probes {s['probes']} "
              f"against {s['reference_probes']}, ᾱ change {s['rate_change_min']} … {s['rate_change_max']}, "
              f"all verified {s['all_verified']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "barrier_phase1", "date": time.strftime("%Y-%m-%d %H:%M"),
                               "machine": machine(), "io": IO, "gaps": gaps, "summary": summary, "runs": rows},
                              indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
