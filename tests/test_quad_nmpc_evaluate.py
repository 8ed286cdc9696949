"""NMPC baseline and the evaluation harness."""
import json
from pathlib import Path

import numpy as np
import pytest

from quad import TRAJECTORIES, QuadDynamics, QuadParams, hover_state
from quad.evaluate import main as evaluate_main, run_one
from quad.nmpc import NMPC

P = QuadParams()


@pytest.fixture(scope="module")
def nmpc():
    return NMPC(P)


def test_nmpc_holds_hover(nmpc):
    class Hover:
        def sample(self, t):
            t = np.atleast_1d(t)
            z = np.zeros(t.shape + (3,))
            p = z.copy()
            p[..., 2] = 2.0
            return {"p": p, "v": z, "a": z, "j": z, "s": z, "yaw": np.zeros(t.shape), "yaw_rate": np.zeros(t.shape)}

    nmpc.reset()
    dyn = QuadDynamics(P)
    x = hover_state(P, (0.0, 0.0, 2.0))
    for k in range(50):
        u = nmpc.control(x, k * P.dt, Hover())
        x = dyn.step_numpy(x, u)
    assert np.allclose(u, P.mass * P.gravity / 4, atol=1e-3)
    assert np.linalg.norm(x[:3] - [0, 0, 2]) < 1e-3


def test_nmpc_tracks_a_feasible_loop(nmpc):
    nmpc.reset()
    traj = TRAJECTORIES["hor_loop"]
    dyn = QuadDynamics(P)
    x = traj.initial_state(P)
    errs = []
    for k in range(300):
        u = nmpc.control(x, k * P.dt, traj)
        assert np.all(u >= 0) and np.all(u <= P.u_max)
        x = dyn.step_numpy(x, u)
        errs.append(np.linalg.norm(x[:3] - traj.sample(np.array((k + 1) * P.dt))["p"]))
    assert np.sqrt(np.mean(np.square(errs))) < 0.3


def test_run_record_has_the_promised_fields():
    rec = run_one("dfbc", "hor_loop", "mass_x1.3")
    assert set(rec) >= {"controller", "trajectory", "mismatch", "rmse", "crashed", "step_time_median_us",
                        "step_time_max_us"}
    assert rec["crashed"] is False and 0 < rec["rmse"] < 1.0


def test_evaluate_command_writes_json_markdown_and_plots(tmp_path, capsys):
    out = tmp_path / "r.json"
    code = evaluate_main(["--controllers", "dfbc", "--trajectories", "hor_loop,lissajous", "--lissajous-count", "2",
                          "--mismatch", "none,force_10N", "--out", str(out), "--workers", "1", "--quiet"])
    assert code == 0
    data = json.loads(out.read_text())
    assert len(data["runs"]) == 6
    assert out.with_suffix(".md").exists()
    assert (tmp_path / "hor_loop_none.png").exists()


def test_parallel_workers_finish_when_the_parent_has_started_torch_threads(tmp_path):
    # regression: forked workers deadlocked in OpenMP barriers once the parent had run torch with
    # several threads (OMP_NUM_THREADS unset, as outside the Makefile)
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    out = tmp_path / "p.json"
    code = ("import torch, sys; torch.set_num_threads(2); torch.linalg.cholesky(torch.eye(300, dtype=torch.float64)); "
            "torch.tril(torch.ones(2000, 2000)); from quad.evaluate import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.run([sys.executable, "-c", code, "--controllers", "dfbc,ngtc", "--trajectories", "hor_loop,ver_loop",
                           "--out", str(out), "--workers", "2", "--quiet", "--no-plots"],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-500:]
    assert len(json.loads(out.read_text())["runs"]) == 4


def test_ngtc_with_a_path_flies_that_checkpoint_beside_the_shipped_one(tmp_path):
    """``ngtc:PATH`` must fly PATH's Q, not the shipped one: its run equals ``--ngtc-model PATH``'s to the bit and
    differs from the shipped model's on a trajectory where the two Qs differ; the same holds for a name with a
    low-pass suffix (``PATH@surprise_tau=T``), which flies otherwise than PATH."""
    other = "models/ngtc_distill_split_OV7_it100.pt"
    filtered = other + "@surprise_tau=0.05"
    out = tmp_path / "a.json"
    assert evaluate_main(["--controllers", f"ngtc,ngtc:{other},ngtc:{filtered}", "--trajectories", "ver_loop_inf",
                          "--out", str(out), "--workers", "1", "--quiet", "--no-plots"]) == 0
    rmse = {r["controller"]: r["rmse"] for r in json.loads(out.read_text())["runs"]}
    for name in (other, filtered):
        assert evaluate_main(["--controllers", "ngtc", "--ngtc-model", name, "--trajectories", "ver_loop_inf",
                              "--out", str(out), "--workers", "1", "--quiet", "--no-plots"]) == 0
        assert rmse[f"ngtc:{name}"] == json.loads(out.read_text())["runs"][0]["rmse"] != rmse["ngtc"]
    assert rmse[f"ngtc:{filtered}"] != rmse[f"ngtc:{other}"]


def test_a_q_radius_bounds_the_ngtc_runs_only_and_flies_as_the_output_bound_experiment(tmp_path):
    """``--a-q-radius R`` must reach the NGTC controllers in the workers (a silently dropped option would fly the
    unbounded Q): r = 2 m/s² flies the feasible horizontal loop as ``output-bound``'s committed row does, and
    unlike the unbounded Q; DFBC is untouched, and only the NGTC run records the radius."""
    committed = json.loads(Path("results/output_bound/output_bound.json").read_text())["trajectories"]["hor_loop"]
    runs = {}
    for radius in ("2", None):
        out = tmp_path / f"r{radius}.json"
        assert evaluate_main(["--controllers", "ngtc,dfbc", "--trajectories", "hor_loop", "--crash-error", "30",
                              "--out", str(out), "--workers", "2", "--quiet", "--no-plots"]
                             + (["--a-q-radius", radius] if radius else [])) == 0
        data = json.loads(out.read_text())
        assert data.get("a_q_radius_m_s2") == (float(radius) if radius else None)
        if not radius:   # an unbounded run writes the committed results' format (make compare reads no new key)
            assert set(data) == set(json.loads(Path("results/table2/table2.json").read_text()))
        runs[radius] = {r["controller"]: r for r in data["runs"]}
    bounded, free = runs["2"], runs[None]
    assert bounded["ngtc"]["rmse"] == pytest.approx(committed["r = 2 m/s²"], rel=1e-6)
    assert free["ngtc"]["rmse"] == pytest.approx(committed["no bound"], rel=1e-6)
    assert bounded["ngtc"]["rmse"] > 2 * free["ngtc"]["rmse"]
    assert bounded["ngtc"]["a_q_radius"] == 2.0 and "a_q_radius" not in free["ngtc"]
    assert bounded["dfbc"]["rmse"] == free["dfbc"]["rmse"] and "a_q_radius" not in bounded["dfbc"]
    assert "‖a_Q‖ ≤ 2 m/s²" in (tmp_path / "r2.md").read_text()


def test_evaluate_refuses_an_unwritable_out_path_with_one_line_before_any_flight(tmp_path, capsys, monkeypatch):
    import quad.evaluate as ev
    flown = []
    monkeypatch.setattr(ev, "evaluate", lambda *a, **k: flown.append(a) or [])
    blocker = tmp_path / "file"
    blocker.write_text("")
    for out in (blocker / "sub" / "x.json", tmp_path, "/proc/ngtc-evaluate.json"):
        assert evaluate_main(["--controllers", "dfbc", "--trajectories", "hor_loop", "--out", str(out)]) == 2, out
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: cannot write --out") for line in err), err
    assert not flown


@pytest.mark.parametrize("args", [["--controllers", "pid"], ["--trajectories", "spiral"], ["--mismatch", "wind"],
                                  ["--workers", "0"], ["--controllers", "dfbc:models/ngtc.pt"],
                                  ["--controllers", "ngtc:"], ["--controllers", "ngtc:no/such.pt"],
                                  ["--controllers", "ngtc:README.md"],
                                  ["--controllers", "ngtc:models/ngtc.pt@surprise_tau=-0.1"],
                                  ["--controllers", "ngtc:no/such.pt@surprise_tau=0.05"],
                                  ["--controllers", "ngtc", "--ngtc-model", "models/ngtc.pt@surprise_tau=-0.1"],
                                  ["--controllers", "ngtc", "--ngtc-model", "no/such.pt"],
                                  ["--controllers", "ngtc", "--ngtc-model", "README.md"],
                                  ["--trajectories", "lissajous", "--lissajous-count", "-3"],
                                  ["--a-q-radius", "0"], ["--a-q-radius", "-1"], ["--a-q-radius", "nan"],
                                  ["--a-q-radius", "inf"]])
def test_evaluate_rejects_bad_names_with_one_line(tmp_path, capsys, args):
    code = evaluate_main(args + ["--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:")


def test_a_name_given_twice_in_a_list_option_flies_once_in_the_order_first_given():
    from quad.evaluate import _split
    assert _split(" mass_x1.3, none ,mass_x1.3,,dfbc ") == ["mass_x1.3", "none", "dfbc"]
