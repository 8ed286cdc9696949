"""Clarabel, SCS and the package's barrier method on the certificate searches ``verify.certify --sdp`` runs.

For each size, random contracting RENs (``ren.ContractingREN``, ᾱ = 0.95, input and output 4) are searched
once per solver, in one process and interleaved, the order rotated by model (this machine is shared and
noisy: compare ratios). Clarabel runs only where its memory estimate fits, as ``choose_solver`` decides:

- ``rate``: :func:`contraction.best_contraction_rate` (bisection on ᾱ, tol 10⁻³, every probe re-checked in
  float64), the contraction LMI of size 2n + q;
- ``gamma``: :func:`contraction.search_lipschitz` (smallest γ, re-checked and refined), LMI size 2n + q + m + p.

Half the models are the REN as built, half have every explicit matrix perturbed by 3 % (relative, entrywise),
so that the metric is no longer the one the parameterisation built in. What is compared: wall time, whether
the point verified, the certified ᾱ and γ (a verified result is a true bound; the lower one is the better;
each solver's loss is measured against the best verified value on the same model).

Run: ``python benchmarks/bench_sdp_solvers.py [--sizes 32,48,64,80] [--models 4] [--solvers SCS,BARRIER]
[--tasks rate,gamma] [--out FILE]``; writes ``benchmarks/results/sdp_solvers.json``.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._common import RESULTS, machine  # noqa: E402

SOLVERS = ("CLARABEL", "SCS", "BARRIER")
IO = 4   # input and output size of every model


def _model(size: int, index: int):
    """Explicit matrices of a random contracting REN with contraction-LMI size ``size`` (= 2n + q, q = 2n ± 1)."""
    import dataclasses
    import torch
    import ren
    from contraction.lmi import as_matrices
    n = size // 4
    q = size - 2 * n
    net = ren.ContractingREN(IO, n, q, IO, alpha_bar=0.95, seed=1000 * size + index, dtype=torch.float64)
    mats = dataclasses.asdict(as_matrices(net.explicit(torch.float64).detach()))
    if index % 2:
        rng = np.random.default_rng(size * 7919 + index)
        mats = {k: v * (1.0 + 0.03 * rng.standard_normal(v.shape)) for k, v in mats.items()}
    return mats, n, q


def _run(task: str, M, solver: str) -> dict:
    from contraction.sdp import best_contraction_rate, search_lipschitz
    t0 = time.perf_counter()
    if task == "rate":
        res = best_contraction_rate(M, solver=solver)
        value = res.alpha_bar if res.verified else None
    else:
        res = search_lipschitz(M, solver=solver)
        value = res.gamma if res.verified else None
    return {"solver": solver, "wall_s": round(time.perf_counter() - t0, 3), "verified": bool(res.verified),
            "value": value, "probes": res.extra.get("bisection_probes"), "status": res.status}


def main() -> None:
    from verify._cli import ArgumentParser
    from contraction.sdp import CLARABEL_MEMORY_LIMIT, clarabel_memory_estimate
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="32,48,64,80", help="contraction-LMI sizes 2n + q, comma separated")
    ap.add_argument("--models", type=int, default=4, help="models per size (half of them perturbed)")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help="solvers compared, comma separated")
    ap.add_argument("--tasks", default="rate,gamma", help="rate, gamma or both, comma separated")
    ap.add_argument("--out", default=str(RESULTS / "sdp_solvers.json"))
    args = ap.parse_args()
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
    except ValueError:
        ap.error(f"--sizes must be integers separated by commas, got {args.sizes!r}")
    if any(s < 8 for s in sizes) or args.models < 1:
        ap.error("sizes must be at least 8 and --models at least 1")
    solvers = tuple(s.strip().upper() for s in args.solvers.split(",") if s.strip())
    if not solvers or any(s not in SOLVERS for s in solvers):
        ap.error(f"--solvers must name some of {', '.join(SOLVERS)}, got {args.solvers!r}")
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if not tasks or any(t not in ("rate", "gamma") for t in tasks):
        ap.error(f"--tasks must name rate and/or gamma, got {args.tasks!r}")
    import torch
    torch.set_num_threads(1)
    rows = []
    for size in sizes:
        for index in range(args.models):
            M, n, q = _model(size, index)
            for task in tasks:
                k = 2 * n + q + (2 * IO if task == "gamma" else 0)
                # Clarabel only where its dense block fits, as choose_solver decides
                here = [s for s in solvers
                        if s != "CLARABEL" or clarabel_memory_estimate([k]) <= CLARABEL_MEMORY_LIMIT]
                shift = index % len(here)
                runs = [_run(task, M, s) for s in here[shift:] + here[:shift]]   # interleaved, order rotated
                by = {r["solver"]: r for r in runs}
                values = [r["value"] for r in runs if r["value"] is not None]
                best = min(values) if values else None
                for r in runs:
                    r["relative_loss_to_best"] = (r["value"] - best) / best if r["value"] is not None else None
                row = {"task": task, "lmi_size": k, "n": n, "q": q, "model": index, "perturbed": bool(index % 2),
                       **{s.lower(): by[s] for s in here}}
                rows.append(row)
                print(f"{task:5s} size {k:3d} model {index} ({'perturbed' if index % 2 else 'as built'}): "
                      + "  ".join(f"{s} {by[s]['wall_s']:7.2f} s {by[s]['value']}" for s in here), flush=True)
    summary = []
    for task in tasks:
        for k in sorted({r["lmi_size"] for r in rows if r["task"] == task}):
            sel = [r for r in rows if r["task"] == task and r["lmi_size"] == k]
            entry = {"task": task, "lmi_size": k, "models": len(sel)}
            for s in solvers:
                mine = [r[s.lower()] for r in sel if s.lower() in r]
                if not mine:
                    continue
                losses = [m["relative_loss_to_best"] for m in mine if m["relative_loss_to_best"] is not None]
                entry[s.lower()] = {"median_s": float(np.median([m["wall_s"] for m in mine])),
                                    "verified": sum(m["verified"] for m in mine),
                                    "largest_relative_loss_to_best": max(losses) if losses else None}
            summary.append(entry)
    out = {"benchmark": "sdp_solvers", "date": time.strftime("%Y-%m-%d %H:%M"), "machine": machine(),
           "solvers": list(solvers), "summary": summary, "runs": rows}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    for s in summary:
        print(json.dumps(s))


if __name__ == "__main__":
    main()
