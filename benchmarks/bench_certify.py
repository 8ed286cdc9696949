"""Certification cost at paper size (input 96, state 32, hidden 256, output 3).

1. Closed-form certificate check (rebuild P = Eᵀ𝒫⁻¹E, Λ; rigorous explicit LMIs).
2. SDP contraction search (implicit form, solver chosen automatically).
3. SDP minimum-γ search.
4. The sharpest rate the closed-form certificate proves (``contraction.sharpest_rate``).
5. The whole command a user runs, ``verify.certify`` on a saved file (load, hash, checks, rate, fixed points).
6. The fixed-point search (``contraction.fixed_point_test``) with its default row-by-row numpy equilibrium against
   the REN kernel that ``verify.certify`` hands it, interleaved in one process, and the largest difference found.
Peak memory is the process's max RSS after each part (ru_maxrss is monotone, so parts run in
separate processes). Run: ``python benchmarks/bench_certify.py [--parts closed,rate,command,fixed,sdp,gamma]``.
"""
import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from verify._cli import ArgumentParser


PARTS = ("closed", "rate", "command", "fixed", "sdp", "gamma")


def _part(name: str) -> dict:
    import torch
    import ren
    from contraction.lmi import check_certificate, sharpest_rate
    from contraction.sdp import search_contraction, search_lipschitz
    torch.set_num_threads(1)
    model = ren.LipschitzREN(96, 32, 256, 3, gamma=1.0, seed=0)
    E = model.explicit(torch.float64).detach()
    t0 = time.perf_counter()
    if name == "closed":
        cert = model.certificate()
        chk = check_certificate(model.explicit(torch.float64).detach(), cert.P, cert.multiplier, cert.alpha_bar,
                                gamma=cert.gamma)
        out = {"verified": chk.verified, "contraction_lambda_min": chk.contraction.lambda_min,
               "lipschitz_lambda_min": chk.supply.lambda_min, "target_s": 2.0}
    elif name == "rate":
        cert = model.certificate()
        r = sharpest_rate(E, cert.P, cert.multiplier, cert.alpha_bar)
        out = {"verified": r.check.verified, "alpha_bar": r.alpha_bar, "prescribed": r.prescribed,
               "lambda_min": r.check.lambda_min, "tau": r.check.tau}
    elif name == "command":
        import tempfile
        from verify.certify import certify
        with tempfile.TemporaryDirectory() as d:
            ren.save(model, Path(d) / "m.pt")
            t0 = time.perf_counter()
            rep = certify(str(Path(d) / "m.pt"))
        out = {"verdict": rep["verdict"], "contraction_rate": rep["contraction_rate"],
               "certified_bound": {k: rep["certified_bound"][k] for k in ("alpha", "beta")},
               "timings": rep["timings"], "target_s": 5.0}
    elif name == "fixed":
        from contraction.empirical import fixed_point_test
        from verify.certify import _compiled_equilibrium
        M = E.numpy()
        kernel = _compiled_equilibrium(M["D11"], "tanh")
        times = {"numpy": [], "kernel": []}
        for _ in range(3):   # interleaved, so both see the same machine
            for label, solver in (("numpy", None), ("kernel", kernel)):
                t1 = time.perf_counter()
                res = fixed_point_test(M, "tanh", equilibrium=solver)
                times[label].append(time.perf_counter() - t1)
                if label == "numpy":
                    plain = res
                else:
                    fast = res
        out = {"numpy_s": min(times["numpy"]), "kernel_s": min(times["kernel"]),
               "ratio": min(times["kernel"]) / min(times["numpy"]), "points": len(fast.points),
               "max_spectral_radius": fast.max_spectral_radius,
               "max_spectral_radius_difference": abs(fast.max_spectral_radius - plain.max_spectral_radius)}
    elif name == "sdp":
        res = search_contraction(E, 1.0)
        out = {**res.summary(), "target_s": 60.0, "target_peak_gb": 4.0}
    else:
        res = search_lipschitz(E)
        out = {**res.summary(), "prescribed_gamma": 1.0, "target_s": 120.0}
    out["wall_s"] = time.perf_counter() - t0
    out["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return out


def main():
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default=",".join(PARTS))
    ap.add_argument("--part", help=argparse.SUPPRESS)
    args = ap.parse_args()
    unknown = [x for x in args.parts.split(",") + ([args.part] if args.part else []) if x not in PARTS]
    if unknown:
        ap.exit(2, f"error: unknown part(s) {', '.join(unknown)}; choose from {','.join(PARTS)}\n")
    if args.part:
        print(json.dumps(_part(args.part)))
        return
    from benchmarks._common import write
    results = {}
    for part in args.parts.split(","):
        proc = subprocess.run([sys.executable, __file__, "--part", part], capture_output=True, text=True)
        line = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else "{}"
        results[part] = json.loads(line) if proc.returncode == 0 else {"error": proc.stderr[-500:]}
        print(part, results[part], flush=True)
    write("bench_certify", {"sizes": {"input": 96, "state": 32, "hidden": 256, "output": 3}, "parts": results})


if __name__ == "__main__":
    main()
