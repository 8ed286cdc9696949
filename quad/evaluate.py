"""Evaluation harness: controllers × trajectories × mismatches → JSON, markdown and PNG plots.

    python -m quad.evaluate --controllers dfbc,nmpc --trajectories hor_loop,lissajous \
        --lissajous-count 30 --mismatch none,mass_x1.3 --out results/NAME.json

Per run: controller, trajectory, mismatch, position RMSE [m], crashed, median and max compute
time per control step [µs]. Crash rule: the run is declared crashed, and stopped, when the position
error exceeds 5 m or the state stops being finite; crashed runs are excluded from RMSE
aggregates and counted in the crash rate. The plant always simulates drag and the motor lag
(100 Hz RK4); controllers use the nominal parameters; a mismatch changes only the plant.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import List

import numpy as np

from ren.errors import RENFileError

from verify._cli import ArgumentParser
from ._paths import check_writable

__all__ = ["run_one", "fly", "evaluate", "main", "CRASH_ERROR_M", "markdown", "plots"]

CRASH_ERROR_M = 5.0


def fly(controller, traj, x0, forces, params) -> np.ndarray:
    """One closed loop on the evaluation plant (drag, motor lag; numpy float64) with no crash rule:
    ``controller.control(x, t, traj)`` for ``forces.shape[0]`` steps under the external force
    ``forces`` (steps, 3) [N]. Returns the states [p, v, q, Ω] (steps + 1, 13), the start first.
    Starts ``x0`` (B, 17) fly B loops together (a controller that takes rows; the plant steps each row as alone)
    and return (B, steps + 1, 13)."""
    from .dynamics import QuadDynamics
    plant = QuadDynamics(params, drag=True, motor_lag=True)
    controller.reset()
    x, xs = x0, [x0[..., :13]]
    for k in range(forces.shape[0]):
        x = plant.step_numpy(x, controller.control(x, k * params.dt, traj), f_ext=forces[k])
        xs.append(x[..., :13])
    return np.stack(xs, axis=-2)


def run_one(controller: str, trajectory: str, mismatch: str, keep_trace: bool = False,
            crash_error: float = CRASH_ERROR_M, a_q_radius: float = None) -> dict:
    """Simulate one combination; returns the run record (and the trace if asked). ``a_q_radius`` [m/s²] bounds
    the augmentation of an NGTC controller (``a_q_radius`` of :class:`quad.ngtc.NGTCController`; None: no bound)
    and is recorded in its run; other controllers have no a_Q and ignore it."""
    from .controllers import make_controller, parse_spec
    from .dynamics import QuadDynamics
    from .params import QuadParams, apply_mismatch
    from .trajectories import make_trajectory
    nominal = QuadParams()
    plant_params = apply_mismatch(nominal, mismatch)
    plant = QuadDynamics(plant_params, drag=True, motor_lag=True)
    window = plant_params.external_force_window
    zero = (0.0, 0.0, 0.0)
    traj = make_trajectory(trajectory, nominal)
    bounded = a_q_radius is not None and parse_spec(controller)[0] == "ngtc"
    ctl = make_controller(controller, nominal, **({"a_q_radius": a_q_radius} if bounded else {}))
    ctl.reset()
    dt = nominal.dt
    n = int(round(traj.duration / dt))
    x = traj.initial_state(nominal)
    ts = np.arange(n + 1) * dt
    p_ref = traj.sample(ts)["p"]
    pos, times, errs = [x[:3].copy()], [], []
    crashed = False
    for k in range(n):
        t0 = time.perf_counter()
        u = ctl.control(x, k * dt, traj)
        times.append(time.perf_counter() - t0)
        f_ext = None if not window or window[0] <= k * dt < window[1] else zero
        x = plant.step_numpy(x, u, f_ext=f_ext)
        e = float(np.linalg.norm(x[:3] - p_ref[k + 1]))
        if not (np.all(np.isfinite(x)) and e <= crash_error):
            crashed = True
            break
        errs.append(e)
        pos.append(x[:3].copy())
    rec = {"controller": controller, "trajectory": trajectory, "mismatch": mismatch,
           "rmse": float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan"),
           "crashed": crashed, "steps": len(errs),
           "step_time_median_us": float(np.median(times) * 1e6), "step_time_max_us": float(np.max(times) * 1e6)}
    if bounded:
        rec["a_q_radius"] = float(a_q_radius)
    if keep_trace:
        rec["_trace"] = {"t": ts[:len(pos)].tolist(), "p": np.array(pos).tolist(), "p_ref": p_ref[:len(pos)].tolist(),
                         "err": [0.0] + errs}
    return rec


def _run_star(args):
    return run_one(*args)


def _one_thread():
    # runs are independent and the pool already uses every worker: one thread each avoids oversubscription
    import torch
    torch.set_num_threads(1)


def evaluate(controllers: List[str], trajectories: List[str], mismatches: List[str], workers: int = 1,
             progress: bool = True, keep_traces: bool = False, crash_error: float = CRASH_ERROR_M,
             a_q_radius: float = None) -> list:
    """Fly every controller on every trajectory under every mismatch (:func:`run_one` each, ``workers`` processes).

    Parameters
    ----------
    controllers, trajectories, mismatches : list of str
        Names as ``python -m quad.evaluate`` takes them (``ngtc:PATH`` for a checkpoint; ``lissajous`` expanded by
        the caller into its numbered references).
    crash_error : float
        Position error [m] at which a run counts as a crash and stops (5 m, the paper's rule).
    a_q_radius : float, optional
        Bound [m/s²] on every NGTC controller's augmentation, ‖a_Q‖ ≤ r (:class:`quad.ngtc.NGTCController`); the
        certificate of Q holds with it. None (default): unbounded, the shipped deployment.

    Returns
    -------
    list of dict
        One record per run, in job order (mismatch, trajectory, controller): ``rmse`` [m], ``crashed``, ``steps``,
        compute times [µs] and, with ``keep_traces``, the trajectory.
    """
    jobs = [(c, tr, m, keep_traces, crash_error, a_q_radius) for m in mismatches for tr in trajectories for c in controllers]
    results = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), desc="runs", file=sys.stderr)
    if workers <= 1:
        for j in jobs:
            results.append(_run_star(j))
            if bar:
                bar.update(1)
    else:
        # spawn, not fork: a fork after torch has started its OpenMP pool in this process deadlocks
        # the children in gomp barriers (seen with OMP_NUM_THREADS unset)
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_one_thread) as pool:
            for rec in pool.map(_run_star, jobs, chunksize=1):
                results.append(rec)
                if bar:
                    bar.update(1)
    if bar:
        bar.close()
    return results


def _fmt_cell(rs):
    ok = [r["rmse"] for r in rs if not r["crashed"]]
    crash = sum(r["crashed"] for r in rs)
    if len(rs) == 1:
        return "crash" if crash else f"{ok[0]:.3f}"
    mean = f"{np.mean(ok):.2f} ± {np.std(ok):.2f}" if ok else "—"
    return f"{mean} ({100 * crash / len(rs):.0f} %)"


def markdown(runs: list) -> str:
    """Tables: one per mismatch, rows trajectory groups (Lissajous aggregated), columns controllers."""
    ctrls = list(dict.fromkeys(r["controller"] for r in runs))
    out = []
    for m in dict.fromkeys(r["mismatch"] for r in runs):
        rows = {}
        for r in runs:
            if r["mismatch"] != m:
                continue
            key = "lissajous (mean ± std, crash rate)" if r["trajectory"].startswith("lissajous_") else r["trajectory"]
            rows.setdefault(key, {}).setdefault(r["controller"], []).append(r)
        out.append(f"### mismatch: {m}\n")
        out.append("| trajectory | " + " | ".join(ctrls) + " |")
        out.append("|---|" + "---|" * len(ctrls))
        for key, cells in rows.items():
            out.append(f"| {key} | " + " | ".join(_fmt_cell(cells.get(c, [])) if cells.get(c) else "—" for c in ctrls) + " |")
        out.append("")
    out.append("compute time per control step, median / max over runs [µs]:\n")
    out.append("| controller | median | max |")
    out.append("|---|---|---|")
    for c in ctrls:
        rs = [r for r in runs if r["controller"] == c]
        out.append(f"| {c} | {np.median([r['step_time_median_us'] for r in rs]):.0f} | {max(r['step_time_max_us'] for r in rs):.0f} |")
    return "\n".join(out) + "\n"


def plots(runs: list, out_dir: Path) -> list:
    """Top and side views and error over time per named trajectory (controllers overlaid)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    files = []
    by_traj = {}
    for r in runs:
        if "_trace" in r and not r["trajectory"].startswith("lissajous_"):
            by_traj.setdefault((r["trajectory"], r["mismatch"]), []).append(r)
    for (tr, m), rs in by_traj.items():
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
        ref = np.array(rs[0]["_trace"]["p_ref"])
        ax[0].plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
        ax[1].plot(ref[:, 0], ref[:, 2], "k--", lw=1, label="reference")
        for r in rs:
            p = np.array(r["_trace"]["p"])
            lab = f"{r['controller']} (RMSE {r['rmse']:.2f} m{', crashed' if r['crashed'] else ''})"
            ax[0].plot(p[:, 0], p[:, 1], label=lab)
            ax[1].plot(p[:, 0], p[:, 2], label=lab)
            ax[2].plot(r["_trace"]["t"], r["_trace"]["err"], label=r["controller"])
        ax[0].set(xlabel="x [m]", ylabel="y [m]", title=f"{tr} ({m}): top view")
        ax[0].set_aspect("equal", adjustable="datalim")   # a vertical loop's top view keeps a full-size panel
        ax[1].set(xlabel="x [m]", ylabel="z [m]", title="side view")
        ax[2].set(xlabel="t [s]", ylabel="position error [m]", title="error over time")
        # one legend below the panels: inside the top view it covers the path on the large loops
        fig.legend(*ax[0].get_legend_handles_labels(), loc="lower center", ncol=len(rs) + 1, fontsize=8, frameon=False)
        ax[2].legend(fontsize=8)
        fig.tight_layout(rect=(0, 0.06, 1, 1))
        f = out_dir / f"{tr}_{m}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(str(f))
    return files


def _split(s: str) -> list:
    """The names of a comma-separated option, in order, each once (a name given twice would fly twice, and its
    second run overwrite the first in the results)."""
    return list(dict.fromkeys(a.strip() for a in s.split(",") if a.strip()))


def main(argv=None) -> int:
    """The command ``python -m quad.evaluate``; returns its exit status (0 done, 2 unusable input)."""
    # --ngtc-model reaches the workers through NGTC_MODEL; put the caller's value back afterwards
    previous = os.environ.get("NGTC_MODEL")
    try:
        return _main(argv)
    finally:
        if previous is None:
            os.environ.pop("NGTC_MODEL", None)
        else:
            os.environ["NGTC_MODEL"] = previous


def _main(argv=None) -> int:
    from .controllers import check_spec_file, parse_spec
    from .params import MISMATCHES
    from .trajectories import TRAJECTORIES
    ap = ArgumentParser(prog="python -m quad.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default="dfbc,nmpc",
                    help="names, ngtc:<checkpoint> or e2e:<policy file>, comma-separated")
    ap.add_argument("--trajectories", default="hor_loop,ver_loop,lemniscate,hor_loop_inf,ver_loop_inf,lemniscate_inf")
    ap.add_argument("--mismatch", default="none")
    ap.add_argument("--lissajous-count", type=int, default=30, help="trajectories drawn for 'lissajous'")
    ap.add_argument("--lissajous-seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="results JSON path; markdown and plots go beside it")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--crash-error", type=float, default=CRASH_ERROR_M, help="position error [m] that counts as a crash")
    ap.add_argument("--ngtc-model", help="NGTC checkpoint (default models/ngtc.pt); PATH@surprise_tau=T flies its Q "
                                         "with the surprise low-passed at T s")
    ap.add_argument("--a-q-radius", type=float, metavar="R",
                    help="bound every NGTC controller's augmentation to ‖a_Q‖ ≤ R [m/s²] (Q's certificate holds; "
                         "default: no bound)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        ctrls, mism = _split(args.controllers), _split(args.mismatch)
        trajs = []
        for t in _split(args.trajectories):
            if t == "lissajous":
                trajs += [f"lissajous_{args.lissajous_seed + i}" for i in range(args.lissajous_count)]
            elif t in TRAJECTORIES or (t.startswith("lissajous_") and t[10:].isdigit()):
                trajs.append(t)
            else:
                raise ValueError(f"unknown trajectory {t!r}; expected one of {', '.join(TRAJECTORIES)}, lissajous")
        # ngtc:PATH flies the Q of PATH, e2e:PATH the policy of PATH
        file_specs = [c for c in ctrls if "model" in parse_spec(c)[1]]
        for m in mism:
            if m not in MISMATCHES:
                raise ValueError(f"unknown mismatch {m!r}; expected one of {', '.join(MISMATCHES)}")
        if args.lissajous_count < 0:
            raise ValueError(f"--lissajous-count must be ≥ 0, got {args.lissajous_count}")
        from .ngtc import check_a_q_radius
        check_a_q_radius(args.a_q_radius)   # before any worker starts: one line, not a failure in each run
        if not (ctrls and trajs and mism) or args.workers < 1 or not args.crash_error > 0:
            raise ValueError("need at least one controller, trajectory and mismatch, --workers ≥ 1, --crash-error > 0")
        from .ngtc import split_low_pass
        if args.ngtc_model:   # the names ngtc:PATH takes, PATH@surprise_tau=T included; checked below
            os.environ["NGTC_MODEL"] = args.ngtc_model
            file_specs.append(f"ngtc:{args.ngtc_model}")
        elif "ngtc" in ctrls:
            model = os.environ.get("NGTC_MODEL", "models/ngtc.pt")
            if not Path(split_low_pass(model)[0]).is_file():
                raise ValueError("controller ngtc needs models/ngtc.pt (train it with python -m quad.train) or --ngtc-model")
            file_specs.append(f"ngtc:{model}")
        for spec in dict.fromkeys(file_specs):
            check_spec_file(spec)   # here, in one line, not inside a worker
    except (ValueError, RENFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:   # before the flights: a long run must not end in an unwritable path
        out = check_writable(args.out)
    except OSError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if "nmpc" in ctrls:  # build (and cache) the compiled NMPC once, before workers start
        from .nmpc import NMPC
        NMPC()
    t0 = time.perf_counter()
    runs = evaluate(ctrls, trajs, mism, workers=args.workers, progress=not args.quiet, keep_traces=not args.no_plots,
                    crash_error=args.crash_error, a_q_radius=args.a_q_radius)
    wall = time.perf_counter() - t0
    figs = [] if args.no_plots else plots(runs, out.parent)
    clean = [{k: v for k, v in r.items() if not k.startswith("_")} for r in runs]
    bound = {} if args.a_q_radius is None else {"a_q_radius_m_s2": args.a_q_radius}   # unbounded: the format as before
    out.write_text(json.dumps({"runs": clean, "wall_s": wall, "crash_rule": f"position error > {args.crash_error} m or non-finite state",
                               **bound, "figures": figs}, indent=2))
    md = markdown(clean)
    if args.a_q_radius is not None:
        md = f"NGTC with its augmentation bounded, ‖a_Q‖ ≤ {args.a_q_radius:g} m/s².\n\n" + md
    out.with_suffix(".md").write_text(md)
    if not args.quiet:
        print(md)
        print(f"{len(runs)} runs in {wall:.1f} s → {out}, {out.with_suffix('.md')}" + (f", {len(figs)} figures" if figs else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
