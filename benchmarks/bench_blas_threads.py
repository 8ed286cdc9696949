"""The checks with every BLAS at one thread (``contraction._blas.one_blas_thread``) and as the process starts.

numpy and scipy each bring their own OpenBLAS with its own thread pool; where small calls of the two alternate, each
waits for the other pool's spinning threads (``contraction/_blas.py``). Measured here, in the conditions of
``python -m verify.certify`` (torch's and the BLAS libraries' thread counts as the process starts), interleaved,
``ROUNDS`` rounds, the order alternated (medians; the machine is shared: compare ratios):

1. ``contraction.certificate_limits`` on the shipped Q (``models/ngtc.pt``): as shipped (one BLAS thread) and
   unwrapped (``certificate_limits.__wrapped__``); the two results must agree.
2. ``contraction.fixed_point_test`` on a paper-size random REN (``bench_certify.py``'s, seed 0) and the shipped Q:
   as shipped, unwrapped, and unwrapped with the Newton step also forming ∂v/∂x (as until 2026-12-25: the q × q
   product that woke numpy's pool between scipy's solves).
3. The barrier method's first rate probe on the shipped Q (``bench_barrier_hessian.py``'s): as shipped
   (``barrier.solve_conic`` wrapped) and unwrapped, one round each (about 15 s each).

Run: ``python benchmarks/bench_blas_threads.py``; writes benchmarks/results/blas_threads.json.
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._common import write  # noqa: E402

ROUNDS = 3


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def _interleaved(variants: dict, rounds: int) -> dict:
    """Each variant (name → function) ``rounds`` times, the order reversed every other round; medians and results."""
    times, results = {k: [] for k in variants}, {}
    names = list(variants)
    for rnd in range(rounds):
        for name in (names if rnd % 2 == 0 else names[::-1]):
            dt, results[name] = _timed(variants[name])
            times[name].append(dt)
    return {"median_s": {k: statistics.median(v) for k, v in times.items()},
            "all_s": {k: [round(x, 4) for x in v] for k, v in times.items()}}, results


def main():
    import torch
    from threadpoolctl import threadpool_info
    import ren
    from contraction import empirical
    from contraction.empirical import fixed_point_test
    from contraction.limits import certificate_limits
    from verify._cli import ArgumentParser
    from verify.certify import _compiled_equilibrium
    from verify.loading import load_model
    ArgumentParser(description=__doc__.splitlines()[0]).parse_args()
    pools = [{"api": i["user_api"], "library": Path(i["filepath"]).name, "threads": i["num_threads"]}
             for i in threadpool_info()]
    out = {"torch_threads": torch.get_num_threads(), "pools_at_start": pools, "rounds": ROUNDS}
    print(out, flush=True)
    shipped = load_model(ROOT / "models" / "ngtc.pt").matrices

    row, res = _interleaved({"one_blas_thread": lambda: certificate_limits(shipped),
                             "unwrapped": lambda: certificate_limits.__wrapped__(shipped)}, ROUNDS)
    a, b = res["one_blas_thread"], res["unwrapped"]
    row.update(ratio=row["median_s"]["one_blas_thread"] / row["median_s"]["unwrapped"],
               rate_lower=[a.rate_lower, b.rate_lower], gain_lower=[a.gain_lower, b.gain_lower],
               agree=bool(a.rate_lower == b.rate_lower and a.gain_lower == b.gain_lower))
    out["certificate_limits_shipped"] = row
    print("certificate_limits", row, flush=True)

    model = ren.LipschitzREN(96, 32, 256, 3, gamma=1.0, seed=0)
    paper = model.explicit(torch.float64).detach().numpy()
    jacobian = empirical._ExplicitMap.jacobian

    def with_pre_activation(self, s, pre_activation=False):   # the Newton step as it was until 2026-12-25
        both = jacobian(self, s, pre_activation=True)
        return both if pre_activation else both[0]
    for label, M in (("paper_size_random", paper), ("shipped", {k: np.asarray(v) for k, v in shipped.items()})):
        kernel = _compiled_equilibrium(M["D11"], "tanh")

        def before():
            empirical._ExplicitMap.jacobian = with_pre_activation
            try:
                return fixed_point_test.__wrapped__(M, "tanh", equilibrium=kernel)
            finally:
                empirical._ExplicitMap.jacobian = jacobian
        row, res = _interleaved({"one_blas_thread": lambda: fixed_point_test(M, "tanh", equilibrium=kernel),
                                 "unwrapped": lambda: fixed_point_test.__wrapped__(M, "tanh", equilibrium=kernel),
                                 "unwrapped_with_dv": before}, max(ROUNDS, 5))
        radii = {k: r.max_spectral_radius for k, r in res.items()}
        row.update(points={k: len(r.points) for k, r in res.items()}, max_spectral_radius=radii,
                   ratio_to_before=row["median_s"]["one_blas_thread"] / row["median_s"]["unwrapped_with_dv"],
                   agree=len(set(radii.values())) == 1)
        out[f"fixed_point_test_{label}"] = row
        print("fixed_point_test", label, row, flush=True)

    from benchmarks.bench_barrier_hessian import _probe_point
    from contraction import barrier
    shipped_solve = barrier.solve_conic

    def unwrapped_probe():
        barrier.solve_conic = shipped_solve.__wrapped__
        try:
            return _probe_point()
        finally:
            barrier.solve_conic = shipped_solve
    probe = {}
    for name, fn in (("one_blas_thread", _probe_point), ("unwrapped", unwrapped_probe)):
        dt, (seen, ok) = _timed(fn)
        probe[name] = {"wall_s": round(dt, 2), "solve_s": round(seen["solve_s"], 2), "newton": seen["newton"],
                       "verified": ok}
        print("barrier probe", name, probe[name], flush=True)
    probe["ratio"] = probe["one_blas_thread"]["solve_s"] / probe["unwrapped"]["solve_s"]
    out["barrier_first_rate_probe_shipped"] = probe
    write("blas_threads", out)


if __name__ == "__main__":
    main()
