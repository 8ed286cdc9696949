"""The barrier's Hessian at paper size: the shipped form against the previous one, alone and in a whole probe.

One Newton step of the barrier forms tr(S⁻¹F_iS⁻¹F_j) from the LMI's rank-2 terms (R × R term pairs, R ≈ 3 400 at
paper size) and sums them over each variable's terms. The previous form (``previous_grad_hess``, shipped until
2026-12-25) took one dense product VᵀS⁻¹V over every term's vector and summed by two ``numpy.add.reduceat`` passes;
the shipped one (``contraction.barrier._PsdCone.add_grad_hess``) takes the terms whose vector is a single entry
(2 080 of 3 360 there) by gathers of S⁻¹, the dense product only over the rest and over the rows their vectors
use, and sums by a sparse 0/1 matrix; and a variable whose F_j = c·I (phase I's t: 320 terms before) by traces.
An earlier version of this benchmark (commit 69e19f8) measured sums by gathers instead of reduceat, not adopted
(docs/benchmarks.md).

On the shipped Q's first rate probe (ᾱ = 1, ``verify.certify --sdp``'s first), in the probe's own problem (phase I,
with t, F_t = −I) and without t (phase II's form): the cone's Hessian and gradient both ways, interleaved,
``--repeat`` times each (medians; the machine is shared: compare ratios), and their largest difference. Then the
whole probe with each form, interleaved ``--probes`` rounds: Newton steps, the time per step, the rate's point.

Run: ``python benchmarks/bench_barrier_hessian.py [--repeat 15] [--probes 2]``; writes
benchmarks/results/barrier_hessian.json.
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._common import write  # noqa: E402
from benchmarks.bench_barrier_extend import _shipped, barrier_solves  # noqa: E402


def _probe_point():
    """The conic data of the shipped Q's rate probe at ᾱ = 1 and the barrier's point for it."""
    from contraction.sdp import search_contraction
    with barrier_solves() as calls:
        res = search_contraction(_shipped(), 1.0, solver="BARRIER")
    (c, A, b, nonneg, psd_sizes), solved = calls[-1]
    seen = {"data": (c, A, b, nonneg, list(psd_sizes)), "x": solved.x, "newton": solved.newton_steps,
            "solve_s": solved.solve_time_s}
    return seen, bool(res.verified)


def _previous_terms(cone):
    """The cone's terms as they were until 2026-12-25: a variable whose F_j = c·I had k of them too, c e_i e_iᵀ
    each (pivot i, vector c/2·e_i); every variable's terms one run, in the variables' order."""
    if "_previous_terms" not in cone.__dict__:
        runs = np.diff(np.append(cone.starts, cone.p.size))
        owners = [np.repeat(cone.variables, runs)]
        pivots, vectors = [cone.p], [cone.V]
        for j, c in cone.identity:
            owners.append(np.full(cone.k, j))
            pivots.append(np.arange(cone.k))
            vectors.append(0.5 * c * np.eye(cone.k))
        owners = np.concatenate(owners)
        order = np.argsort(owners, kind="stable")
        variables, starts = np.unique(owners[order], return_index=True)
        cone._previous_terms = (np.concatenate(pivots)[order], np.hstack(vectors)[:, order], variables, starts)
    return cone._previous_terms


def previous_grad_hess(cone, W):
    """The cone's gradient and Hessian as shipped until 2026-12-25: one dense VᵀWV over every term, c·I included,
    sums by reduceat."""
    g = np.zeros(cone.m)
    H = np.zeros((cone.m, cone.m))
    p, V, variables, starts = _previous_terms(cone)
    if not p.size:
        return g, H
    Y = W @ V
    G = Y[p, :]
    T = V.T @ Y
    T *= W[np.ix_(p, p)]
    block = 256
    for i in range(0, G.shape[0], block):
        T[i:i + block] += G[i:i + block] * np.ascontiguousarray(G[:, i:i + block].T)
    T *= 2.0
    g[variables] = np.add.reduceat(2.0 * np.diag(G), starts)
    H[np.ix_(variables, variables)] = np.add.reduceat(np.add.reduceat(T, starts, axis=0), starts, axis=1)
    return g, H


def _previous_add(cone, W, g, H):
    gc, Hc = previous_grad_hess(cone, W)
    g += gc
    H += Hc


def main():
    import scipy.linalg as sla
    import torch
    from contraction import barrier
    from verify._cli import ArgumentParser
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="timed calls of each (at least 3)")
    ap.add_argument("--probes", type=int, default=2, help="rounds of the whole first probe with each form "
                                                         "(about half a minute each; 0: none)")
    args = ap.parse_args()
    if args.repeat < 3 or args.probes < 0:
        ap.error("--repeat must be at least 3 and --probes at least 0")
    torch.set_num_threads(1)
    seen, verified = _probe_point()
    c, A, b, nonneg, psd = seen["data"]
    plain = barrier._Conic(c, A, b, nonneg, psd)
    # phase I's problem, which a rate probe (a feasibility problem) solves to its end: the column of t has F = I,
    # one term per diagonal entry, a run of k terms
    A1, b1, c1 = barrier._phase_one_data(plain, A, b, seen["x"], 1.0, barrier.PHASE1_WARM_TRACE_FACTOR)
    phase1 = barrier._Conic(c1, A1, b1, nonneg + 2, psd)
    points = {"phase I": (phase1, np.concatenate([seen["x"], [-1.0]])), "phase II": (plain, seen["x"])}
    out = {"probe_verified": verified, "probe_newton_steps": seen["newton"], "probe_s": round(seen["solve_s"], 2),
           "repeat": args.repeat, "problems": {}}
    for label, (prob, x) in points.items():
        cone = max(prob.cones, key=lambda cc: cc.k)
        _, cache = prob.value(x)
        L = cache[1][prob.cones.index(cone)]
        W = sla.cho_solve((L, True), np.eye(cone.k))
        W = 0.5 * (W + W.T)
        times = {"previous": [], "shipped": []}
        for rnd in range(args.repeat):
            forms = (("previous", lambda: previous_grad_hess(cone, W)), ("shipped", lambda: cone.grad_hess(W)))
            for name, fn in forms[::1 if rnd % 2 == 0 else -1]:
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        (g0, H0), (g1, H1) = previous_grad_hess(cone, W), cone.grad_hess(W)
        runs = np.diff(np.append(cone.starts, cone.p.size))
        unit = int(cone._n_unit)
        row = {"lmi_size": cone.k, "terms": int(cone.p.size), "previous_terms": int(_previous_terms(cone)[0].size),
               "identity_variables": len(cone.identity), "single_entry_terms": unit,
               "rows_of_the_others": int(cone._spread_rows.size), "variables": int(prob.m),
               "longest_run": int(runs.max()), "median_s": med, "ratio": med["shipped"] / med["previous"],
               "hessian_relative_difference": float(np.abs(H1 - H0).max() / np.abs(H0).max()),
               "gradient_relative_difference": float(np.abs(g1 - g0).max() / np.abs(g0).max())}
        out["problems"][label] = row
        print(label, row, flush=True)
    # the whole first probe with each form, interleaved: the same Newton steps, the time per step
    shipped_add = barrier._PsdCone.add_grad_hess
    probes, points_seen = [], {}
    try:
        for rnd in range(args.probes):
            for label, add in (("previous", _previous_add), ("shipped", shipped_add))[::1 if rnd % 2 == 0 else -1]:
                barrier._PsdCone.add_grad_hess = add
                again, ok = _probe_point()
                points_seen[label] = again["x"]
                probes.append({"form": label, "newton_steps": again["newton"], "solve_s": round(again["solve_s"], 2),
                               "per_step_s": again["solve_s"] / again["newton"], "verified": ok})
                print(probes[-1], flush=True)
    finally:
        barrier._PsdCone.add_grad_hess = shipped_add
    out["whole_probe"] = probes
    if probes:
        per = {k: statistics.median(p["per_step_s"] for p in probes if p["form"] == k) for k in ("previous", "shipped")}
        out["whole_probe_per_step_ratio"] = per["shipped"] / per["previous"]
        x0, x1 = points_seen["previous"], points_seen["shipped"]
        out["probe_point_relative_difference"] = float(np.abs(x1 - x0).max() / np.abs(x0).max())
    write("barrier_hessian", out)


if __name__ == "__main__":
    main()
