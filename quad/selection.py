"""The model-selection rule for the shipped NGTC checkpoint, as a command.

``python -m quad.selection CANDIDATE.pt ... [--incumbent models/ngtc.pt]`` says whether one of the candidates
replaces the incumbent, and why. The rule, fixed before any candidate flies Table II or III:

1. **Held out.** Every model flies the selection draws (:data:`SELECTION_DRAWS`: 64 references from seed 50 000,
   the distillation runs' own validation draw, and 128 from seed 70 000, which no run sees) in the evaluation plant
   (drag, motor lag, no disturbance, 10 s from hover). Its score is the geometric mean of the 192 position RMSEs
   (each step's error capped at ``quad.distill.RMSE_CAP_M``).
2. **By a margin the draw can resolve.** A candidate qualifies only if its score is lower than the incumbent's by
   more than ``margin`` (default 1 %) *and* the paired comparison on the same 192 references resolves the gain:
   with ``d_i = ln RMSE_cand,i − ln RMSE_inc,i`` (mean d̄ = the log of the ratio of the two scores, standard
   error s/√192), ``d̄ + z·se < 0`` (default z = 2). Why: successive fine-tunings of one model differ by fractions
   of a per cent, while seeds of one recipe spread by 3–5 % (docs/ngtc_experiments.md, *The split once more*);
   without a margin the rule swaps models on draws, and every swap moves Table II both ways. With
   ``--fresh-draw COUNT,OFFSET`` a qualifier must pass this step again, against the incumbent, on references
   nothing has flown (:func:`fresh_draw`): the selection draws have judged every model since 2026-12-18, so a
   recipe tuned by their numbers can pass them by chance.
3. **Certified, and no crash.** The best-scoring qualifier whose Q ``verify.certify`` certifies and which crashes
   in no Table III row (30 Lissajous × :data:`TABLE3_MISMATCHES`, crash: error > 5 m) replaces the incumbent; the
   expensive checks run in score order, only for qualifiers, until one passes. None: the incumbent stays.

The draws are :data:`SELECTION_DRAW` (the distillation recipe's: ``configs/ngtc_distill_V.json``), not each
candidate's own training draw, so models trained on other draws are compared on one set of references.

Writes ``--out`` (JSON, every model's per-reference RMSEs included) and a markdown table beside it; prints the
table and one verdict line. Exit 0 whatever the verdict; 2 with one line for a file that is not a usable NGTC
checkpoint or a bad option.

Examples
--------
>>> from quad.selection import paired_gain
>>> incumbent = torch.tensor([1.0, 2.0, 4.0], dtype=torch.float64)
>>> g = paired_gain(0.9 * incumbent, incumbent)     # 10 % lower on every reference
>>> round(g["ratio"], 3), g["standard_error"] < 1e-9
(0.9, True)
"""
from __future__ import annotations

import json
import math
import sys
import time

import numpy as np
import torch

from verify._cli import ArgumentParser
from ._paths import check_writable

__all__ = ["SELECTION_DRAW", "SELECTION_DRAWS", "TABLE3_MISMATCHES", "TABLE3_LISSAJOUS", "selection_trajectories",
           "selection_draws", "fresh_draw", "parse_draw", "held_out", "paired_gain", "rule_verdict", "select", "main",
           "markdown"]

# The reference distribution of the selection draws: the distillation recipe's (configs/ngtc_distill_V.json), i.e.
# quad.train.NGTCTrainConfig fields. A test checks that the config still says so.
SELECTION_DRAW = {"seed": 0, "infeasible_fraction": 0.25, "loop_fraction": 0.5, "max_ratio": 1.1,
                  "infeasible_max_ratio": 1.3, "eight_heading": "fixed", "infeasible_max_speed": 18.0,
                  "duration": 10.0}
SELECTION_DRAWS = (("validation", 64, 50_000), ("second", 128, 70_000))   # (name, references, seed offset)
TABLE3_MISMATCHES = ("none", "drag_x1.5", "tau_x1.3", "mass_x0.7", "mass_x1.3", "force_10N", "force_15N")
TABLE3_LISSAJOUS = 30


def selection_trajectories(params):
    """The selection draws' references as :class:`quad.trajectories.Trajectory` lists: [(name, trajectories)]."""
    from .distill import VALIDATION_SEED_OFFSET
    from .train import NGTCTrainConfig, _draw_references
    assert SELECTION_DRAWS[0][2] == VALIDATION_SEED_OFFSET   # the first draw is the runs' validation draw
    cfg = NGTCTrainConfig(**SELECTION_DRAW)
    return [(name, _draw_references(cfg, params, count, offset=offset)) for name, count, offset in SELECTION_DRAWS]


def selection_draws(params, trajectories=None):
    """The selection draws (:data:`SELECTION_DRAWS`) as [(name, references (B, T + 1, 93) float64, starts (B, 17),
    beyond the rotor limit (B,) bool)], what :func:`held_out` flies; ``trajectories``: those of
    :func:`selection_trajectories`, if already drawn."""
    from .train import _reference_tensor, beyond_rotor_limit
    out = []
    for name, trajs in (trajectories or selection_trajectories(params)):
        out.append((name, _reference_tensor(trajs, params).to(torch.float64),
                    torch.as_tensor(np.stack([t.initial_state(params) for t in trajs])),
                    torch.tensor(beyond_rotor_limit(trajs, params), dtype=torch.bool)))
    return out


def fresh_draw(count: int, offset: int, params, name: str = "fresh"):
    """``count`` references drawn as the selection draws are (:data:`SELECTION_DRAW`) from seed offset ``offset``,
    in :func:`selection_draws`' form (one draw named ``name``). Why: the selection draws have judged every model
    since 2026-12-18, so a model shaped by their numbers can pass them by chance; a draw nothing has flown cannot
    have shaped it."""
    from .train import NGTCTrainConfig, _draw_references
    return selection_draws(params, [(name, _draw_references(NGTCTrainConfig(**SELECTION_DRAW), params, count,
                                                             offset=offset))])


def parse_draw(text: str) -> tuple[int, int]:
    """``"COUNT,OFFSET"`` → (COUNT, OFFSET), two whole numbers, COUNT ≥ 2; ValueError with one line otherwise.

    Examples
    --------
    >>> parse_draw("192,110000")
    (192, 110000)
    """
    fields = text.split(",")
    if len(fields) != 2 or not all(f.strip().isdigit() for f in fields) or int(fields[0]) < 2:
        raise ValueError(f"draw {text!r}: give COUNT,OFFSET, two whole numbers, COUNT ≥ 2")
    return int(fields[0]), int(fields[1])


def _geo(r: torch.Tensor) -> float:
    return float(torch.exp(torch.log(r.clamp(min=1e-6)).mean())) if r.numel() else float("nan")


def held_out(path: str, draws, params) -> dict:
    """The model's per-reference RMSEs [m] on each draw and their geometric means (all, feasible, beyond the
    rotor limit), and over all draws together (``"score"``)."""
    from .distill import _controller, fly
    from .dynamics import QuadDynamics
    ctrl = _controller(path, params)
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    row, every = {"draws": {}}, []
    for name, refs, x0, hard in draws:
        r = fly(ctrl, refs, x0, plant)[2]
        every.append(r)
        row["draws"][name] = {"geo": _geo(r), "feasible": _geo(r[~hard]), "beyond_rotor_limit": _geo(r[hard]),
                              "rmse": r.tolist()}
    row["score"] = _geo(torch.cat(every))
    return row


def paired_gain(candidate: torch.Tensor, incumbent: torch.Tensor) -> dict:
    """The candidate's score over the incumbent's on the same references, ``ratio`` = exp(d̄), with the standard
    error of d̄ (``d_i = ln candidate_i − ln incumbent_i``)."""
    d = torch.log(candidate.clamp(min=1e-6)) - torch.log(incumbent.clamp(min=1e-6))
    n = d.numel()
    se = float(d.std(unbiased=True) / math.sqrt(n)) if n > 1 else math.inf
    return {"ratio": float(torch.exp(d.mean())), "mean_log_ratio": float(d.mean()), "standard_error": se,
            "references": n, "better_on": int((d < 0).sum())}


def rule_verdict(gain: dict, margin: float, z: float):
    """None where a :func:`paired_gain` passes the rule's held-out step (lower by more than ``margin``, resolved
    at ``z`` standard errors), else why not (one phrase).

    Examples
    --------
    >>> rule_verdict({"ratio": 0.97, "mean_log_ratio": math.log(0.97), "standard_error": 0.005}, 0.01, 2.0) is None
    True
    >>> rule_verdict({"ratio": 0.995, "mean_log_ratio": math.log(0.995), "standard_error": 0.001}, 0.01, 2.0)
    'not lower by the margin'
    """
    if gain["ratio"] >= 1 - margin:
        return "not lower by the margin"
    if gain["mean_log_ratio"] + z * gain["standard_error"] >= 0:
        return f"gain within {z:g} standard errors"
    return None


def _certified(path: str) -> dict:
    # a low-pass on the surprise keeps Q's certificate (it contracts and has gain ≤ 1): the file's Q is what to certify
    from verify.certify import certify
    from .ngtc import split_low_pass
    rep = certify(split_low_pass(path)[0])
    return {"verdict": rep["verdict"], "lipschitz_bound": rep.get("lipschitz_bound"),
            "margin": rep.get("margin")}


def _table3_crashes(path: str, workers: int, progress: bool) -> dict:
    from .evaluate import evaluate
    runs = evaluate([f"ngtc:{path}"], [f"lissajous_{i}" for i in range(TABLE3_LISSAJOUS)], list(TABLE3_MISMATCHES),
                    workers=workers, progress=progress)
    return {m: {"crashes": sum(r["crashed"] for r in runs if r["mismatch"] == m),
                "rmse_mean": float(np.mean([r["rmse"] for r in runs if r["mismatch"] == m and not r["crashed"]] or
                                           [math.nan]))}
            for m in TABLE3_MISMATCHES}


def select(candidates, incumbent: str = "models/ngtc.pt", margin: float = 0.01, z: float = 2.0, workers: int = 1,
           checks: bool = True, progress: bool = False, say=print, fresh=None) -> dict:
    """Apply the rule of the module docstring; returns the report (``"choice"``: the path that should ship).

    ``checks=False`` skips step 3 (certificate and Table III) and says so: the choice is then only the held-out
    one, marked ``"checked": false``. ``fresh`` ((count, seed offset), or None): a candidate that passes step 2
    must pass it again, against the incumbent, on :func:`fresh_draw` (row ``"fresh"``); one that does not is
    out, ``why_not`` saying so.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)   # as every recorded score was flown: reductions may differ in the last bits by threads
    try:
        return _select(candidates, incumbent, margin, z, workers, checks, progress, say, fresh)
    finally:
        torch.set_num_threads(threads)


def _select(candidates, incumbent, margin, z, workers, checks, progress, say, fresh=None) -> dict:
    from .params import QuadParams
    params = QuadParams()
    t0 = time.perf_counter()
    draws = selection_draws(params)
    models = {}
    for path in [incumbent, *candidates]:
        if path not in models:
            models[path] = held_out(path, draws, params)
            say(f"held out {path}: {models[path]['score']:.4f} m")
    inc_r = torch.cat([torch.tensor(d["rmse"]) for d in models[incumbent]["draws"].values()])
    rows, fresh_models = [], {}
    fresh_draws = fresh_draw(*fresh, params) if fresh is not None else None
    for path in dict.fromkeys(candidates):
        if path == incumbent:
            continue
        r = torch.cat([torch.tensor(d["rmse"]) for d in models[path]["draws"].values()])
        gain = paired_gain(r, inc_r)
        why_not = rule_verdict(gain, margin, z)
        row = {"model": path, "score": models[path]["score"], **gain, "qualifies": why_not is None,
               "why_not": why_not}
        if fresh is not None and row["qualifies"]:
            if not fresh_models:
                fresh_models[incumbent] = held_out(incumbent, fresh_draws, params)
            fresh_models[path] = held_out(path, fresh_draws, params)
            fresh_gain = paired_gain(torch.tensor(fresh_models[path]["draws"]["fresh"]["rmse"]),
                                     torch.tensor(fresh_models[incumbent]["draws"]["fresh"]["rmse"]))
            row["fresh"] = {**fresh_gain, "why_not": rule_verdict(fresh_gain, margin, z)}
            say(f"fresh draw, {path}: ratio {fresh_gain['ratio']:.4f} ± {fresh_gain['standard_error']:.4f}")
            if row["fresh"]["why_not"]:
                row["qualifies"], row["why_not"] = False, f"on the fresh draw: {row['fresh']['why_not']}"
        rows.append(row)
    rows.sort(key=lambda row: row["score"])
    choice, reason = incumbent, "no candidate qualifies on the held-out draws"
    for row in rows:
        if not row["qualifies"]:
            continue
        if not checks:
            choice, reason = row["model"], "held out only (certificate and Table III not run)"
            break
        row["certificate"] = _certified(row["model"])
        if row["certificate"]["verdict"] != "certified":
            row["why_not"] = "not certified"
            continue
        say(f"Table III for {row['model']} …")
        row["table3"] = _table3_crashes(row["model"], workers, progress)
        crashed = [m for m, v in row["table3"].items() if v["crashes"]]
        if crashed:
            row["why_not"] = f"crashes in Table III ({', '.join(crashed)})"
            continue
        choice, reason = row["model"], "qualifies, certified, no Table III crash"
        break
    return {"incumbent": incumbent, "incumbent_score": models[incumbent]["score"], "margin": margin, "z": z,
            "draws": [{"name": n, "references": c, "seed_offset": o} for n, c, o in SELECTION_DRAWS],
            "draw": SELECTION_DRAW, "candidates": rows, "choice": choice, "reason": reason, "checked": checks,
            "models": models, **({"fresh_draw": {"references": fresh[0], "seed_offset": fresh[1]},
                                  "fresh_models": fresh_models} if fresh is not None else {}),
            "wall_s": time.perf_counter() - t0}


def markdown(report: dict) -> str:
    inc = report["models"][report["incumbent"]]
    names = [n for n, _, _ in SELECTION_DRAWS]
    lines = [f"Selection: incumbent `{report['incumbent']}`; margin {100 * report['margin']:g} %, "
             f"z = {report['z']:g} (geometric-mean RMSE [m] over {' + '.join(str(c) for _, c, _ in SELECTION_DRAWS)}"
             " held-out references)\n",
             "| model | " + " | ".join(names) + " | score | ratio | ± se | better on | qualifies |",
             "|---|" + "---|" * (len(names) + 5),
             f"| `{report['incumbent']}` (incumbent) | " + " | ".join(f"{inc['draws'][n]['geo']:.4f}" for n in names)
             + f" | {inc['score']:.4f} | 1 | | | |"]
    for row in report["candidates"]:
        m = report["models"][row["model"]]
        lines.append(f"| `{row['model']}` | " + " | ".join(f"{m['draws'][n]['geo']:.4f}" for n in names)
                     + f" | {row['score']:.4f} | {row['ratio']:.4f} | {row['standard_error']:.4f}"
                     f" | {row['better_on']}/{row['references']} | "
                     + ("yes" if row["qualifies"] and not row["why_not"] else f"no: {row['why_not']}") + " |")
    if "fresh_draw" in report:
        fd = report["fresh_draw"]
        lines.append(f"\nFresh draw ({fd['references']} references from seed offset {fd['seed_offset']}), for the "
                     "candidates that passed the selection draws:")
        judged = [row for row in report["candidates"] if "fresh" in row]
        lines += [f"- `{row['model']}`: ratio {row['fresh']['ratio']:.4f} ± {row['fresh']['standard_error']:.4f}, "
                  f"better on {row['fresh']['better_on']}/{row['fresh']['references']}: "
                  + (f"fails ({row['fresh']['why_not']})" if row["fresh"]["why_not"] else "passes")
                  for row in judged] or ["- none passed them"]
    lines.append(f"\n**Choice: `{report['choice']}`** — {report['reason']}.")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """The command ``python -m quad.selection``; returns its exit status (0 done, 2 unusable input)."""
    ap = ArgumentParser(prog="python -m quad.selection", description=__doc__.splitlines()[0])
    ap.add_argument("candidates", nargs="+", help="NGTC checkpoints (e.g. runs/X/best.pt)")
    ap.add_argument("--incumbent", default="models/ngtc.pt", help="the model in service (default models/ngtc.pt)")
    ap.add_argument("--margin", type=float, default=0.01, help="relative score gain a candidate must exceed (0.01)")
    ap.add_argument("--z", type=float, default=2.0, help="standard errors the paired gain must exceed (2)")
    ap.add_argument("--no-checks", action="store_true", help="held out only: skip the certificate and Table III")
    ap.add_argument("--workers", type=int, default=1, help="processes for Table III's flights")
    ap.add_argument("--fresh-draw", default=None, metavar="COUNT,OFFSET",
                    help="a qualifier must pass again on COUNT references drawn from seed OFFSET, one nothing has "
                         "flown (e.g. 192,130000)")
    ap.add_argument("--out", default="results/selection/selection.json")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    from ren.errors import RENFileError
    from .ngtc import check_checkpoint
    try:
        if not (0 <= args.margin < 1) or not (0 <= args.z < math.inf) or args.workers < 1:
            raise ValueError("need 0 ≤ --margin < 1, 0 ≤ --z < inf and --workers ≥ 1")
        fresh = parse_draw(args.fresh_draw) if args.fresh_draw is not None else None
        for name in [args.incumbent, *args.candidates]:
            check_checkpoint(name)
    except (ValueError, RENFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:   # before the flights
        out = check_writable(args.out)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    say = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    report = select(args.candidates, args.incumbent, args.margin, args.z, args.workers, not args.no_checks,
                    progress=not args.quiet, say=say, fresh=fresh)
    out.write_text(json.dumps(report, indent=1))
    md = markdown(report)
    out.with_suffix(".md").write_text(md)
    if not args.quiet:
        print(md)
    print(f"choice: {report['choice']} ({report['reason']}) → {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
