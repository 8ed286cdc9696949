"""The barrier's Hessian at paper size: summing its terms over each variable by gathers, tried and not adopted.

One Newton step of the barrier forms tr(S⁻¹F_iS⁻¹F_j) from the LMI's rank-2 terms (R × R entries, R ≈ 3 400 at paper
size) and sums them over each variable's run of terms by two ``numpy.add.reduceat`` passes
(``contraction.barrier._PsdCone.sum_runs``). The alternative measured here: gathers of the runs' i-th terms for runs
up to ``SHORT_RUN`` long (left to right: reduceat's bits where runs have one or two terms) and slice sums beyond
(phase I's t, F = I, has a run of k). On the shipped Q's first rate probe (ᾱ = 1, ``verify.certify --sdp``'s first;
about 30 s), in the probe's own problem (phase I) and without t (phase II's form): both sums and the whole cone
Hessian, interleaved, ``--repeat`` times each (medians; the machine is shared: compare ratios; the Hessian with
gathers is estimated: its time less reduceat's, plus the gathers'). Then the whole probe with each way of summing,
interleaved ``--probes`` rounds: Newton steps and the time per step.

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


SHORT_RUN = 8


def gathers(cone):
    """The tried alternative to ``cone.sum_runs``: a function of T summing by gathers and slices."""
    lengths = np.diff(np.append(cone.starts, cone.p.size))
    short = lengths <= SHORT_RUN
    later = [(runs, cone.starts[runs] + i) for i in range(1, SHORT_RUN)
             for runs in [np.flatnonzero(short & (lengths > i))] if runs.size]
    long_runs = [(int(r), int(cone.starts[r]), int(cone.starts[r] + lengths[r])) for r in np.flatnonzero(~short)]

    def summed(T):
        rows = T[cone.starts]
        for runs, terms in later:
            rows[runs] += T[terms]
        for run, lo, hi in long_runs:
            rows[run] += T[lo + 1:hi].sum(axis=0)
        Hs = rows[:, cone.starts]
        for runs, terms in later:
            Hs[:, runs] += rows[:, terms]
        for run, lo, hi in long_runs:
            Hs[:, run] += rows[:, lo + 1:hi].sum(axis=1)
        return Hs
    return summed


def main():
    import scipy.linalg as sla
    import torch
    from contraction import barrier
    from verify._cli import ArgumentParser
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="timed calls of each (at least 3)")
    ap.add_argument("--probes", type=int, default=2, help="rounds of the whole first probe with each way of summing "
                                                         "(about a minute each; 0: none)")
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
        Y = W @ cone.V
        T = cone.V.T @ Y       # any R × R matrix serves for the sums; this one is the Hessian's first product

        alternative = gathers(cone)
        times = {"cone_hessian": [], "sums_reduceat": [], "sums_gathers": []}
        for _ in range(args.repeat):
            for name, fn in (("cone_hessian", lambda: cone.grad_hess(W)), ("sums_reduceat", lambda: cone.sum_runs(T)),
                             ("sums_gathers", lambda: alternative(T))):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        runs = np.diff(np.append(cone.starts, cone.p.size))
        summed, reduced = alternative(T), cone.sum_runs(T)
        row = {"lmi_size": cone.k, "terms": int(cone.p.size), "variables": int(prob.m),
               "longest_run": int(runs.max()), "identical": bool(np.array_equal(summed, reduced)),
               "relative_difference": float(np.abs(summed - reduced).max() / np.abs(reduced).max()),
               "median_s": med, "sums_ratio": med["sums_gathers"] / med["sums_reduceat"],
               "cone_hessian_with_gathers_estimate_s": med["cone_hessian"] - med["sums_reduceat"]
               + med["sums_gathers"]}
        row["cone_hessian_ratio"] = row["cone_hessian_with_gathers_estimate_s"] / med["cone_hessian"]
        out["problems"][label] = row
        print(label, row, flush=True)
    # the whole first probe with each way of summing, interleaved: the same Newton steps, the time per step
    shipped_sums = barrier._PsdCone.sum_runs

    def gathered_sums(cone, T):   # the gathers' index lists made once per cone, as they would be in __init__
        if "_tried_gathers" not in cone.__dict__:
            cone._tried_gathers = gathers(cone)
        return cone._tried_gathers(T)
    probes = []
    try:
        for rnd in range(args.probes):
            for label, sums in (("reduceat", shipped_sums), ("gathers", gathered_sums))[::1 if rnd % 2 == 0 else -1]:
                barrier._PsdCone.sum_runs = sums
                again, ok = _probe_point()
                probes.append({"sums": label, "newton_steps": again["newton"], "solve_s": round(again["solve_s"], 2),
                               "per_step_s": again["solve_s"] / again["newton"], "verified": ok})
                print(probes[-1], flush=True)
    finally:
        barrier._PsdCone.sum_runs = shipped_sums
    out["whole_probe"] = probes
    if probes:
        per = {k: statistics.median(p["per_step_s"] for p in probes if p["sums"] == k) for k in ("reduceat", "gathers")}
        out["whole_probe_per_step_ratio"] = per["gathers"] / per["reduceat"]
    write("barrier_hessian", out)


if __name__ == "__main__":
    main()
