"""The barrier method with and without its step extension (``contraction.barrier.EXTEND_MAX``).

An accepted full Newton step is doubled while the objective keeps falling. This measures what that buys on the
searches ``verify.certify --sdp`` runs: for each model, :func:`contraction.search_lipschitz` (``gamma``) and
:func:`contraction.best_contraction_rate` (``rate``, the method of centres) with ``solver="BARRIER"``, once with
``EXTEND_MAX = 1`` (no extension: plain damped Newton) and once as shipped, in one process, interleaved, the
order alternated by model (this machine is shared and noisy: compare ratios). Counted: wall time, Newton steps
(Hessians formed and factored) and extended steps, summed over every barrier solve of the search, and the
verified γ / ᾱ (the two must agree: extension changes the path, not the problem).

Models: random contracting RENs as in ``bench_sdp_solvers.py`` (``--sizes``, ``--models``), and with
``--shipped`` the shipped Q, ``models/ngtc.pt`` (LMI sizes 320 / 419; about 10 minutes in all).

Run: ``python benchmarks/bench_barrier_extend.py [--sizes 48,80] [--models 4] [--tasks rate,gamma] [--shipped]
[--out FILE]``; writes ``benchmarks/results/barrier_extend.json``.
"""
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from benchmarks._common import RESULTS, machine  # noqa: E402
from benchmarks.bench_sdp_solvers import IO, _model  # noqa: E402

SETTINGS = ("plain", "extended")
# the barrier's module constants each setting changes (none: as shipped)
CONSTANTS = {"plain": {"EXTEND_MAX": 1.0}, "extended": {}}


def _shipped():
    from verify.loading import load_model
    return load_model(ROOT / "models" / "ngtc.pt").matrices   # as verify.certify reads it


def _models(ap, sizes, count: int, shipped: bool) -> list:
    """The benchmark's models, checked (a bad choice ends the command in one line): (name, index, explicit matrices)
    of ``count`` random RENs per size and, with ``shipped``, the shipped Q; sets one torch thread."""
    if any(s < 8 for s in sizes) or count < 1:
        ap.error("sizes must be at least 8 and --models at least 1")
    if not sizes and not shipped:
        ap.error("nothing to run: give --sizes or --shipped")
    import torch
    torch.set_num_threads(1)
    models = [(f"random size {s} #{i}", s, i) for s in sizes for i in range(count)]
    if shipped:
        models.append(("shipped Q", None, len(models)))
    return [(name, index, _shipped() if size is None else _model(size, index)[0]) for name, size, index in models]


@contextlib.contextmanager
def barrier_solves(constants=None):
    """Within it, every ``contraction.barrier.solve_conic`` call is recorded — ``(arguments, result)`` appended to
    the list it yields — and the barrier's module ``constants`` (name → value) are set; both restored after."""
    from contraction import barrier
    calls = []
    solve_conic = barrier.solve_conic
    constants = constants or {}

    def recorded(*args, **kwargs):
        res = solve_conic(*args, **kwargs)
        calls.append((args, res))
        return res
    saved = {name: getattr(barrier, name) for name in constants}
    barrier.solve_conic = recorded
    for name, setting_value in constants.items():
        setattr(barrier, name, setting_value)
    try:
        yield calls
    finally:
        barrier.solve_conic = solve_conic
        for name, shipped_value in saved.items():
            setattr(barrier, name, shipped_value)


def _run(task: str, M, setting: str, constants: dict) -> dict:
    """One search with ``solver="BARRIER"`` and the barrier's module ``constants`` set for its duration: wall time,
    barrier solves, Newton and extended steps summed over them, the verified value."""
    from contraction.sdp import best_contraction_rate, search_lipschitz
    with barrier_solves(constants) as calls:
        t0 = time.perf_counter()
        if task == "rate":
            res = best_contraction_rate(M, solver="BARRIER")
            value = res.alpha_bar if res.verified else None
        else:
            res = search_lipschitz(M, solver="BARRIER")
            value = res.gamma if res.verified else None
        wall = time.perf_counter() - t0
    counts = {"newton": sum(r.newton_steps for _, r in calls),
              "extended": sum(h.get("extended", 0) for _, r in calls for h in r.history), "solves": len(calls)}
    return {"setting": setting, "constants": constants, "wall_s": round(wall, 3), "verified": bool(res.verified),
            "value": value, "fallback": res.extra.get("fallback"), **counts}


def main() -> None:
    from verify._cli import ArgumentParser
    ap = ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="48,80", help="contraction-LMI sizes 2n + q of random RENs, comma separated "
                                                    "(empty: none)")
    ap.add_argument("--models", type=int, default=4, help="random models per size (half of them perturbed)")
    ap.add_argument("--tasks", default="rate,gamma", help="rate, gamma or both, comma separated")
    ap.add_argument("--shipped", action="store_true", help="also the shipped Q, models/ngtc.pt (about 10 min)")
    ap.add_argument("--out", default=str(RESULTS / "barrier_extend.json"))
    args = ap.parse_args()
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--sizes must be integers separated by commas, got {args.sizes!r}")
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    if not tasks or any(t not in ("rate", "gamma") for t in tasks):
        ap.error(f"--tasks must name rate and/or gamma, got {args.tasks!r}")
    rows = []
    for name, index, M in _models(ap, sizes, args.models, args.shipped):
        n, q = M["A"].shape[0], M["D11"].shape[0]
        for task in tasks:
            order = SETTINGS if index % 2 == 0 else SETTINGS[::-1]
            by = {r["setting"]: r for r in (_run(task, M, s, CONSTANTS[s]) for s in order)}
            a, b = by["plain"], by["extended"]
            agree = (a["value"] is not None and b["value"] is not None
                     and abs(a["value"] - b["value"]) <= 1e-6 * abs(a["value"]))
            k = 2 * n + q + (M["B2"].shape[1] + M["C2"].shape[0] if task == "gamma" else 0)
            rows.append({"model": name, "task": task, "lmi_size": k, "plain": a, "extended": b,
                         "values_agree": bool(agree),
                         "wall_ratio": b["wall_s"] / a["wall_s"], "newton_ratio": b["newton"] / max(1, a["newton"])})
            print(f"{task:5s} {name:22s} (size {k:3d}): plain {a['wall_s']:7.2f} s {a['newton']:4d} steps, "
                  f"extended {b['wall_s']:7.2f} s {b['newton']:4d} steps ({b['extended']} extended); "
                  f"values {a['value']} / {b['value']}", flush=True)
    summary = []
    for task in tasks:
        for k in sorted({r["lmi_size"] for r in rows if r["task"] == task}):
            here = [r for r in rows if r["task"] == task and r["lmi_size"] == k]
            summary.append({"task": task, "lmi_size": k, "models": len(here),
                            "wall_ratio_median": float(np.median([r["wall_ratio"] for r in here])),
                            "newton_ratio_median": float(np.median([r["newton_ratio"] for r in here])),
                            "values_agree": all(r["values_agree"] for r in here),
                            "all_verified": all(r[s]["verified"] for r in here for s in SETTINGS)})
    for s in summary:
        print(f"{s['task']:5s} size {s['lmi_size']:3d} ({s['models']} models): extended/plain wall "
              f"{s['wall_ratio_median']:.2f}, Newton steps {s['newton_ratio_median']:.2f}, "
              f"values agree {s['values_agree']}, all verified {s['all_verified']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "barrier_extend", "date": time.strftime("%Y-%m-%d %H:%M"),
                               "machine": machine(), "io": IO, "summary": summary, "runs": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
