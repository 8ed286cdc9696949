"""NGTC wiring, distributed training smoke test, and certification of its checkpoint."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from quad import DFBC, TRAJECTORIES, QuadDynamics, QuadParams
from quad.ngtc import FEATURE_DIM, DeployedNGTC, NGTCController, load_q, make_q, reference_features

P = QuadParams()
ROOT = Path(__file__).resolve().parents[1]


def _random_q(seed=0):
    q = make_q(seed, dtype=torch.float64)
    with torch.no_grad():
        for p in q.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return q


def test_operator_has_the_paper_sizes_and_bounded_features():
    q = make_q(0)
    assert (q.input_dim, q.state_dim, q.hidden_dim, q.output_dim) == (96, 32, 256, 3) and FEATURE_DIM == 96
    f = reference_features(TRAJECTORIES["hor_loop_inf"], np.linspace(0, 10, 200))
    assert f.shape == (200, 79) and np.abs(f).max() < 5


def test_surprise_is_exactly_zero_when_the_plant_is_the_nominal_model():
    ctrl = NGTCController(_random_q(), P)
    plant = ctrl.nominal  # no drag, motor lag: the controller's own model
    traj = TRAJECTORIES["hor_loop"]
    step = ctrl.youla.step_fn(torch.float64)
    st = ctrl.youla.initial_state(1, torch.float64)
    x = torch.as_tensor(traj.initial_state(P))[None]
    with torch.no_grad():
        for k in range(100):
            t = k * P.dt
            r = np.concatenate([traj.reference(np.array(t)), reference_features(traj, np.array(t))])
            prev = st
            st, u = step(st, x, torch.as_tensor(r)[None])
            if prev.x_prev is not None:
                assert torch.equal(x, plant.step(prev.x_prev, prev.u_prev))
            x = plant.step(x, u)


@pytest.mark.parametrize("compiled", [False, True])
def test_zero_output_operator_reduces_ngtc_to_dfbc_exactly(compiled):
    # against the harness's DFBC, which reads its reference rows from the same table as NGTC. A reference sampled at
    # a 0-d time differs from the table in the last bit on some hosts (numpy raises a scalar to a power, t1 ** 3, by
    # another routine than an array; seen on 2026-12-23), which is not NGTC's doing
    from quad.controllers import make_controller
    ngtc = DeployedNGTC(make_q(0, dtype=torch.float64), P, compiled=compiled)
    ngtc.reset()
    dfbc = make_controller("dfbc", P, compiled=compiled)
    traj = TRAJECTORIES["lemniscate"]
    dyn = QuadDynamics(P)
    x = traj.initial_state(P)
    for k in range(300):
        u = ngtc.control(x, k * P.dt, traj)
        assert np.array_equal(u, dfbc.control(x, k * P.dt, traj))
        x = dyn.step_numpy(x, u)


def test_training_runs_under_torchrun_with_two_processes_and_its_checkpoint_certifies(tmp_path):
    from quad.train import load_config, make_validation
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"iterations": 2, "batch": 2, "horizon": 5, "dataset": 2, "duration": 2.0,
                               "validation": 3, "validate_every": 1,
                               "checkpoint_dir": str(tmp_path / "ck"), "checkpoint_every": 1}))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}

    def two_processes(*extra):
        # --standalone: a free rendezvous port, so two suites on one machine (CI beside a local run) do not collide
        proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                               "-m", "quad.train", "--config", str(cfg), *extra], capture_output=True, text=True,
                              env=env, cwd=ROOT, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return torch.load(tmp_path / "ck" / "latest.pt", weights_only=True)

    first = two_processes("--iterations", "1")
    # resumed, each process continues its own batch stream (restoring rank 0's everywhere would make them equal)
    states = two_processes()["rng_per_process"]
    assert len(first["rng_per_process"]) == 2 and len(states) == 2 and not torch.equal(states[0], states[1])
    ck = tmp_path / "ck" / "latest.pt"
    history = json.loads((tmp_path / "ck" / "history.json").read_text())
    assert [h["iteration"] for h in history if "loss" in h] == [1, 2]
    # each process validated its shard of the three references; the score logged is the mean over all three
    train_cfg = load_config(str(cfg), json.loads(cfg.read_text()))
    alone = make_validation(train_cfg, NGTCController(load_q(str(ck))[0], P, train_cfg.output_scale), P)
    with torch.no_grad():
        assert history[-1]["validation"] == pytest.approx(alone(), rel=1e-9)
    cert = subprocess.run([sys.executable, "-m", "verify.certify", str(ck), "--quiet"], capture_output=True,
                          text=True, env=env, cwd=ROOT)
    assert cert.returncode == 0 and cert.stdout.startswith("certified")


@pytest.mark.parametrize("text", ['{"batch": "x"}', '{"batch": 0}', '[1]', '{"horizon": 5000}', '{"typo": 1}', "not json",
                                  '{"lost_rule": "ignore"}', '{"lost_error": 0}', '{"on_policy_fraction": 1.5}', '{"loss_scale": 0}', '{"infeasible_loss_scale": -1}', '{"gamma": 0}', '{"output_scale": -1}', '{"gamma": NaN}', '{"on_policy_refresh": 0}', '{"infeasible_fraction": 0.3, "infeasible_max_ratio": 1.1}', '{"eight_heading": "north"}', '{"infeasible_max_speed": 2}', '{"infeasible_max_speed": Infinity}',
                                  '{"duration": 0.5}', '{"duration": NaN}', '{"duration": 1.0, "horizon": 150}',
                                  '{"lr": 1e400}', '{"method": "distill", "lr": Infinity}',
                                  '{"method": "distill", "copy_scales": [0.5, NaN]}', "binary"])
def test_bad_training_configs_get_one_line_and_exit_2(tmp_path, capsys, text):
    from quad.train import main as train_main
    cfg = tmp_path / "cfg.json"
    cfg.write_text(text) if text != "binary" else cfg.write_bytes(b"PK\x03\x04\x80\xff\xfe binary")
    assert train_main(["--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")
    if text in ("binary", "not json"):   # a file that is not a JSON text: the line names it
        assert str(cfg) in err[0], err
    if "1e400" in text or "Infinity" in text or "NaN]" in text:   # JSON's non-finite numbers, named by place
        assert "not a finite number" in err[0] and ("copy_scales[1]" in err[0]) == ("NaN]" in text), err


@pytest.mark.parametrize("method", ["apg", "distill"])
def test_a_training_run_that_diverges_ends_in_one_line_and_exit_1(tmp_path, capsys, monkeypatch, method):
    import youla
    import quad.distill
    import quad.train

    def diverges(*args, **kwargs):
        raise youla.TrainingDiverged(7)
    monkeypatch.setattr(quad.train, "train", diverges)
    monkeypatch.setattr(quad.distill, "distill", diverges)
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"checkpoint_dir": str(tmp_path / "run")} if method == "apg" else
                              {"method": "distill", "teachers": ["zero"], "init_from": "models/ngtc.pt", "symmetric": True,
                               "checkpoint_dir": str(tmp_path / "run")}))
    assert quad.train.main(["--config", str(cfg)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: training stopped: non-finite loss or gradient at iteration 7")
    assert str(tmp_path / "run") in err[0]


def test_shipped_configs_load_and_the_model_config_is_the_make_train_config(tmp_path, monkeypatch):
    from dataclasses import asdict
    monkeypatch.chdir(ROOT)   # configs name their files relative to the repository root, as `make` runs them

    from quad.distill import DistillConfig, load_distill_config
    from quad.train import NGTCTrainConfig, load_config
    for path in sorted((ROOT / "configs").glob("*.json")):
        raw = json.loads(path.read_text())
        if raw.get("method") == "distill":   # quad.train hands these to quad.distill
            load_distill_config(raw, str(path))
        else:
            load_config(str(path))
    # configs/chained/ start from a checkpoint another run writes under runs/: valid apart from that file
    for path in sorted((ROOT / "configs" / "chained").glob("*.json")):
        cfg = json.loads(path.read_text())
        if cfg.get("method") == "distill":   # teachers or start from runs/: swapped for a file that is always there
            assert any(t.startswith("runs/") for t in cfg["teachers"] + [cfg.get("init_from", "")])
            cfg["teachers"] = [t if not t.startswith("runs/") else "models/ngtc_apg.pt" for t in cfg["teachers"]]
            if cfg.get("init_from", "").startswith("runs/"):
                cfg["init_from"] = "models/ngtc_apg.pt"
            if cfg.get("infeasible_teacher", "").startswith("runs/"):
                cfg["infeasible_teacher"] = "models/ngtc_apg.pt"
            load_distill_config(cfg, str(path))
            continue
        assert cfg["init_from"].startswith("runs/")
        cfg["init_from"] = str(ROOT / "models" / "ngtc_apg.pt")
        (tmp_path / path.name).write_text(json.dumps(cfg))
        load_config(str(tmp_path / path.name))
    # the shipped model (make train) distils teachers, among them the APG model (make train-apg), which
    # fine-tunes stage 1 (make train-stage1); each file's recorded config is its make target's config — fields
    # added after a run started take their defaults
    # (split_OV18 fine-tunes split_OV10, split_OV10 fine-tunes split_OV2, split_OV2 fine-tunes V, V fine-tunes R, R fine-tunes J, which distils;
    # split_OV2's, V's, R's and J's files have no config beside them: theirs are in configs/). The runs named the
    # model shipped at the time by its name then, models/ngtc.pt: for split_OV18 split_OV10, for split_OV2 V (its start and a teacher), for R
    # its start J, for J the APG model (a teacher)
    was_shipped = "models/ngtc.pt"
    for model, config, own, then in (
            ("ngtc.pt", "ngtc_distill_split_OV18.json", "models/ngtc_config.json",
             {"teachers": "models/ngtc_distill_split_OV10_it100.pt", "init_from": "models/ngtc_distill_split_OV10_it100.pt"}),
            ("ngtc_distill_split_OV10_it100.pt", "ngtc_distill_split_OV10.json", "configs/ngtc_distill_split_OV10.json",
             {}),
            ("ngtc_distill_split_OV7_it100.pt", "ngtc_distill_split_OV7.json", "configs/ngtc_distill_split_OV7.json", {}),
            ("ngtc_distill_split_OV2_it200.pt", "ngtc_distill_split_OV2.json", "configs/ngtc_distill_split_OV2.json",
             {"teachers": "models/ngtc_distill_V_it200.pt", "init_from": "models/ngtc_distill_V_it200.pt"}),
            ("ngtc_distill_V_it200.pt", "ngtc_distill_V.json", "configs/ngtc_distill_V.json", {}),
            ("ngtc_distill_R_it500.pt", "ngtc_distill_R.json", "configs/ngtc_distill_R.json",
             {"init_from": "models/ngtc_distill_J_it1400.pt"}),
            ("ngtc_distill_J_it1400.pt", "ngtc_distill_J.json", "configs/ngtc_distill_J.json",
             {"teachers": "models/ngtc_apg.pt"}),
            ("ngtc_apg.pt", "ngtc.json", "models/ngtc_apg_config.json", {}),
            ("ngtc_stage1.pt", "ngtc_drag_lr1.json", "models/ngtc_stage1_config.json", {})):
        shipped = json.loads((ROOT / own).read_text())
        assert shipped == json.loads((ROOT / "configs" / config).read_text())
        meta = torch.load(ROOT / "models" / model, weights_only=True)["metadata"]["config"]
        if shipped.get("method") == "distill":
            def now(path, key):
                return then.get(key, path) if path == was_shipped else path
            meta = {**asdict(DistillConfig()), **meta, "teachers": [now(t, "teachers") for t in meta["teachers"]],
                    "init_from": now(meta["init_from"], "init_from")}
            want = asdict(load_distill_config(shipped, own))
            assert {k: v for k, v in meta.items() if k != "checkpoint_dir"} == \
                {k: v for k, v in want.items() if k != "checkpoint_dir"}
            continue
        meta = {**asdict(NGTCTrainConfig()), **meta}
        want = load_config(str(ROOT / "configs" / config)).__dict__
        # checkpoint_dir differs by design; init_from named the stage-1 file by its former name (models/ngtc.pt)
        assert {k: v for k, v in meta.items() if k not in ("checkpoint_dir", "init_from")} == \
            {k: v for k, v in want.items() if k not in ("checkpoint_dir", "init_from")}
        assert bool(meta["init_from"]) == bool(want["init_from"])


@pytest.mark.parametrize("name, tau", [("ver_loop_inf", 0.0), ("lemniscate", 0.0), ("lemniscate_inf", 0.05)])
def test_the_staged_deployment_of_the_shipped_model_flies_as_its_numpy_path(name, tau):
    # the shipped (symmetrised) Q: the staged deployment (compiled q_input and command around the REN core) and
    # the plain numpy one, each in its own closed loop: the flights agree to rounding. (Fed one state sequence
    # instead, two deployments part at about 2x per step: a command's rounding re-enters through the next
    # surprise, which the plant's response would have cancelled — measured, so the comparison is closed-loop.)
    # With a low-pass on the surprise (tau [s]) the filter runs inside the staged core
    q, meta = load_q(str(ROOT / "models" / "ngtc.pt"))
    from quad.ngtc import checkpoint_wiring
    ctrl = NGTCController(q.to(torch.float64), P, *checkpoint_wiring(meta)[:3], surprise_time_constant=tau)
    assert ctrl.symmetric
    slow, fast = ctrl.deploy(compiled=False), ctrl.deploy(compiled=True)
    assert type(fast).__name__ == "StagedDeployedController"
    traj, dyn = TRAJECTORIES[name], QuadDynamics(P)
    xs = xf = traj.initial_state(P)
    for k in range(300):
        t = np.array(k * P.dt)
        r = np.concatenate([traj.reference(t), reference_features(traj, t)])
        xs, xf = dyn.step_numpy(xs, slow(xs, r)), dyn.step_numpy(xf, fast(xf, r))
    assert np.abs(xs - xf).max() < 1e-9
    assert np.linalg.norm(xf[:3] - traj.sample(np.array(300 * P.dt))["p"]) < 5.0   # it flew


def test_compiled_deployment_matches_the_numpy_youla_path():
    q = _random_q(3)
    ctrl = NGTCController(q, P)
    slow, fast = ctrl.deploy(compiled=False), ctrl.deploy(compiled=True)
    traj = TRAJECTORIES["ver_loop"]
    dyn = QuadDynamics(P)
    x = traj.initial_state(P)
    for k in range(120):
        t = k * P.dt
        r = np.concatenate([traj.reference(np.array(t)), reference_features(traj, np.array(t))])
        u_s, u_f = slow(x, r), fast(x, r)
        assert np.allclose(u_f, u_s, rtol=0, atol=1e-9), k
        x = dyn.step_numpy(x, u_s)
    assert np.linalg.norm(x[:3] - traj.sample(np.array(120 * P.dt))["p"]) < 1.0  # it flew


def test_training_keeps_the_best_validated_checkpoint_and_it_certifies_and_resumes_only_its_own_config(
        tmp_path, capsys):
    cfg = {"iterations": 4, "batch": 2, "horizon": 10, "dataset": 4, "checkpoint_dir": str(tmp_path / "run"),
           "checkpoint_every": 2, "validation": 2, "validate_every": 2, "loop_fraction": 0.5, "log_every": 1,
           "duration": 2.0}
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(cfg))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-m", "quad.train", "--config", str(path)], capture_output=True, text=True,
                         env=env, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    vals = {h["iteration"]: h["validation"] for h in hist if "validation" in h}
    assert set(vals) == {2, 4} and all(np.isfinite(v) and v >= 0 for v in vals.values())
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert best["iteration"] == min(vals, key=vals.get) and best["best_validation"] == min(vals.values())
    rc = subprocess.run([sys.executable, "-m", "verify.certify", str(tmp_path / "run" / "best.pt"), "--quiet"],
                        env=env, cwd=ROOT, capture_output=True, text=True).returncode
    assert rc == 0
    # the same folder under another recipe: one line, exit 2, the checkpoint untouched; a longer budget resumes
    from quad.train import main as train_main
    latest = (tmp_path / "run" / "latest.pt").read_bytes()
    path.write_text(json.dumps(dict(cfg, iterations=6, dataset=6)))
    capsys.readouterr()
    assert train_main(["--config", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "(dataset 4 → 6)" in err[0], err
    assert (tmp_path / "run" / "latest.pt").read_bytes() == latest
    path.write_text(json.dumps(cfg))
    (tmp_path / "run" / "latest.pt").write_bytes(latest[: len(latest) // 3])   # damaged: one line, exit 2 too
    assert train_main(["--config", str(path), "--iterations", "6"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "latest.pt" in err[0], err
    (tmp_path / "run" / "latest.pt").write_bytes(latest)
    assert train_main(["--config", str(path), "--iterations", "6"]) == 0
    assert torch.load(tmp_path / "run" / "latest.pt", weights_only=True)["iteration"] == 6


def test_learning_with_prior_trains_all_three_learners_on_one_loss():
    from quad.experiments import learning_with_prior
    res = learning_with_prior(iterations=5, batch=2, horizon=10, dataset=3)
    assert set(res) == {"end_to_end", "end_to_end_curriculum", "ngtc"}
    for v in res.values():
        assert v["loss"] and all(np.isfinite(l) for _, l in v["loss"])
        assert 0.0 <= v["diverged_fraction_last20"] <= 1.0
        assert v["final_loss"] == pytest.approx(np.mean([l for _, l in v["loss"][-10:]]))


def test_prior_saves_each_trained_learner_as_the_file_it_flies_and_certifies(tmp_path):
    """The saved files are the trained learners (not their initialisations): each end-to-end file loads to a map
    that differs from a fresh policy's; NGTC's to a REN whose explicit step differs from its seed's, and that
    ``verify.certify`` certifies. The flights are the files' (DFBC beside them) and the summary counts those runs."""
    import ren
    from quad.baselines import EndToEndPolicy, load_policy
    from quad.experiments import _prior_markdown, learning_with_prior
    from quad.ngtc import make_q
    from verify.certify import certify
    res = learning_with_prior(iterations=5, batch=2, horizon=10, dataset=3, save_dir=tmp_path, flights=("hor_loop",))
    g = torch.Generator().manual_seed(0)
    x, r = torch.randn(8, 17, generator=g, dtype=torch.float64), torch.randn(8, 14, generator=g, dtype=torch.float64)
    fresh = EndToEndPolicy(P, seed=0).double()
    for name in ("end_to_end", "end_to_end_curriculum"):
        with torch.no_grad():
            assert not torch.allclose(load_policy(res[name]["file"])(x, r), fresh(x, r), rtol=0, atol=1e-9), name
    q = ren.load(res["ngtc"]["file"])
    seed_q = make_q(0, 3.0, torch.float64)
    u = torch.randn(4, 5, q.input_dim, generator=g, dtype=torch.float64)
    with torch.no_grad():
        (y, xf), (y0, xf0) = q.double()(u), seed_q(u)
    assert not torch.allclose(xf, xf0, rtol=0, atol=1e-9)
    assert float(y.abs().max()) > 1e-9 and float(y0.abs().max()) == 0.0   # Q starts with a zero output
    assert certify(res["ngtc"]["file"])["verdict"] == "certified"
    fl = res["flights"]
    assert fl["trajectories"] == ["hor_loop"] and len(fl["runs"]) == 4
    assert {r["controller"] for r in fl["runs"]} == set(fl["controllers"].values())
    for name, spec in fl["controllers"].items():
        mine = [r for r in fl["runs"] if r["controller"] == spec]
        assert fl["summary"][name]["crashed"] == sum(r["crashed"] for r in mine) and fl["summary"][name]["runs"] == 1
    dfbc = fl["summary"]["dfbc"]
    assert dfbc["crashed"] == 0 and dfbc["rmse_mean"] == pytest.approx(0.200, abs=1e-3)
    md = _prior_markdown(res)
    assert "| dfbc | 0 / 1 |" in md and "`hor_loop`" in md
    with pytest.raises(ValueError):
        learning_with_prior(iterations=5, batch=2, horizon=10, dataset=3, flights=("hor_loop",))


def test_thrust_aware_attenuation_scales_a_q_by_the_reference_thrust_only():
    from quad.ngtc import _SplitReference
    dfbc = DFBC(P)
    base = _SplitReference(dfbc, P.gravity)
    x = np.tile(TRAJECTORIES["ver_loop"].initial_state(P), (3, 1))
    r = np.zeros((3, 93))
    r[:, 6:9] = [[0, 0, 0], [0, 0, -0.75 * P.gravity], [3.0, 0, 5.0]]  # ‖a + g‖/g = 1, 0.25, > 1
    a = np.array([[1.0, -2.0, 0.5]] * 3)
    u = base(x, r, a)
    for i, factor in enumerate([1.0, 0.25, 1.0]):
        assert np.allclose(u[i], dfbc(x[i:i + 1], r[i:i + 1, :14], factor * a[i:i + 1])[0], atol=1e-12)
    fast = _SplitReference(dfbc.compiled(), P.gravity)
    assert np.allclose(fast(x[1:2], r[1:2], a[1:2]), u[1:2], atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(radius=st.floats(0.05, 30.0), sizes=st.lists(st.floats(0.0, 60.0), min_size=1, max_size=6),
       seed=st.integers(0, 2 ** 31 - 1), attenuate=st.booleans())
def test_the_output_bound_hands_dfbc_a_q_projected_onto_the_ball_and_leaves_it_alone_inside(radius, sizes, seed,
                                                                                            attenuate):
    """What enters DFBC is a_Q · min(1, r/‖a_Q‖) (after the attenuation, when on), written out by hand here; rows
    at ‖a_Q‖ = 0, just inside and just outside r included. numpy, torch (with a finite gradient at a_Q = 0, where
    1/‖a_Q‖ is not) and generated C agree."""
    from quad.ngtc import _SplitReference
    rng = np.random.default_rng(seed)
    dfbc = DFBC(P)
    g = P.gravity if attenuate else None
    sizes = sizes + [0.0, radius * (1 - 1e-9), radius * (1 + 1e-9)]
    direction = rng.normal(size=(len(sizes), 3))
    a = direction / np.linalg.norm(direction, axis=1, keepdims=True) * np.array(sizes)[:, None]
    x = np.tile(TRAJECTORIES["ver_loop"].initial_state(P), (len(sizes), 1))
    r = np.zeros((len(sizes), 93))
    r[:, 6:9] = rng.normal(scale=4.0, size=(len(sizes), 3))
    factor = np.minimum(1.0, np.linalg.norm(r[:, 6:9] + [0, 0, P.gravity], axis=1) / P.gravity) if attenuate else 1.0
    a_in = a * np.atleast_1d(factor)[:, None]
    size_in = np.linalg.norm(a_in, axis=1)
    want = a_in * np.where(size_in > radius, radius / np.where(size_in > 0, size_in, 1.0), 1.0)[:, None]
    assert np.all(np.linalg.norm(want, axis=1) <= radius * (1 + 1e-12))
    bounded = _SplitReference(dfbc, g, radius)
    u = bounded(x, r, a)
    assert np.allclose(u, dfbc(x, r[:, :14], want), rtol=0, atol=1e-12)
    inside = size_in <= radius
    assert np.array_equal(u[inside], _SplitReference(dfbc, g)(x, r, a)[inside])   # no bound acts inside the ball
    a_t = torch.tensor(a, requires_grad=True)
    u_t = bounded(torch.tensor(x), torch.tensor(r), a_t)
    assert np.allclose(u_t.detach().numpy(), u, rtol=0, atol=1e-9)
    u_t.sum().backward()
    assert torch.isfinite(a_t.grad).all()
    fast = _SplitReference(dfbc.compiled(), g, radius)
    assert np.allclose(fast(x[:1], r[:1], a[:1]), u[:1], atol=1e-9)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("nan"), float("inf"), "five", [5.0]])
def test_an_output_bound_that_is_not_a_finite_positive_radius_is_refused(radius):
    with pytest.raises(ValueError, match="a_q_radius"):
        NGTCController(_random_q(), P, a_q_radius=radius)


def test_low_thrust_windows_are_sampled_where_the_reference_nears_free_fall():
    from quad.train import NGTCTrainConfig, build_dataset, window_sampler
    cfg = NGTCTrainConfig(batch=16, horizon=50, dataset=8, loop_fraction=0.5, max_ratio=1.1, low_thrust_fraction=0.5)
    trajs, refs = build_dataset(cfg, P)
    specific = np.linalg.norm(refs[:, :, 6:9].numpy() + [0, 0, P.gravity], axis=2)
    assert (specific < cfg.low_thrust_level).any()  # else the test says nothing
    idx, start = window_sampler(cfg, refs, P)(torch.Generator().manual_seed(0))
    for k, (i, s) in enumerate(zip(idx.tolist(), start.tolist())):
        assert 0 <= s and s + cfg.horizon + 1 <= refs.shape[1]
        if k < 8:
            assert specific[i, s:s + cfg.horizon + 1].min() < cfg.low_thrust_level


def test_fine_tuning_starts_from_the_given_checkpoint(tmp_path):
    from quad.train import load_config, train
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"iterations": 1, "batch": 2, "horizon": 10, "dataset": 2, "lr": 1e-12,
                                "checkpoint_dir": str(tmp_path / "run"), "init_from": str(ROOT / "models" / "ngtc_apg.pt")}))
    trainer, _ = train(load_config(str(path)), progress=False)
    shipped = torch.load(ROOT / "models" / "ngtc_apg.pt", weights_only=True)["model"]
    for k, v in trainer.module.state_dict().items():
        assert torch.allclose(v.double(), shipped[k].double(), atol=1e-6), k
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"init_from": str(tmp_path / "missing.pt")}))
    with pytest.raises(ValueError, match="init_from"):
        load_config(str(bad))
    # the shipped model is wired symmetric: quad.train's plain wiring would not start from its a_Q — refused in
    # one line, and so is a distillation that does not keep the wiring (one that does is valid)
    from quad.distill import load_distill_config
    bad.write_text(json.dumps({"init_from": str(ROOT / "models" / "ngtc.pt"), "gamma": 3.0}))
    with pytest.raises(ValueError, match="symmetric-wiring"):
        load_config(str(bad))
    raw = {"method": "distill", "teachers": ["models/ngtc_apg.pt"], "init_from": str(ROOT / "models" / "ngtc.pt")}
    with pytest.raises(ValueError, match="symmetric-wiring"):
        load_distill_config(raw)
    assert load_distill_config({**raw, "symmetric": True}).symmetric
    # so is a run that would drop a low-pass its start was trained behind (one with a filter, of any τ, is valid)
    from quad.distill import DistillConfig
    from quad.experiments import save_q_checkpoint
    q, _ = load_q(str(ROOT / "models" / "ngtc.pt"))
    cfg = DistillConfig(teachers=["zero"], init_from="models/ngtc.pt", gamma=float(q.gamma), symmetric=True,
                        surprise_time_constant=0.05)
    filtered = save_q_checkpoint(NGTCController(q, P, 10.0, symmetric=True, surprise_time_constant=0.05), cfg,
                                 tmp_path / "filtered.pt", 1, "test")
    raw = {**raw, "init_from": str(filtered), "symmetric": True}
    with pytest.raises(ValueError, match="low-pass"):
        load_distill_config(raw)
    assert load_distill_config({**raw, "surprise_time_constant": 0.02}).surprise_time_constant == 0.02


@pytest.mark.parametrize("gamma, output_scale", [(3.0, 10.0), (2.0, 20.0)])
def test_warm_start_in_a_wider_lipschitz_class_keeps_a_q(gamma, output_scale):
    """Fine-tuning with another γ or output scale starts from the checkpoint's own a_Q (re-parameterised,
    not re-interpreted: loading the γ = 1 direct parameters into a γ = 3 REN would change a_Q)."""
    from quad.train import NGTCTrainConfig, warm_start
    from quad.ngtc import load_q
    shipped, meta = load_q(str(ROOT / "models" / "ngtc_apg.pt"))
    cfg = NGTCTrainConfig(gamma=gamma, output_scale=output_scale, init_from=str(ROOT / "models" / "ngtc_apg.pt"))
    q = warm_start(cfg)
    assert q.gamma == gamma
    u = torch.randn(2, 60, shipped.input_dim, generator=torch.Generator().manual_seed(0)) * 0.5
    a_old = meta["output_scale"] * shipped.rollout(None, u)[0]
    a_new = output_scale * q.rollout(None, u)[0]
    assert a_old.abs().max() > 0.1  # else the comparison says nothing
    assert torch.allclose(a_new, a_old, atol=1e-4)
    reinterpreted = make_q(0, gamma)
    reinterpreted.load_state_dict(shipped.state_dict())
    assert not torch.allclose(output_scale * reinterpreted.rollout(None, u)[0], a_old, atol=1e-2)


def test_a_warm_start_that_does_not_fit_the_bound_is_refused(tmp_path):
    from quad.train import load_config
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"gamma": 0.5, "init_from": str(ROOT / "models" / "ngtc_apg.pt")}))
    with pytest.raises(ValueError, match="init_from"):
        load_config(str(cfg))


@pytest.mark.parametrize("kind", ["wrong_size", "garbage", "missing"])
def test_unusable_q_files_get_one_line_and_exit_2_from_train_and_evaluate(tmp_path, capsys, kind):
    import ren
    from quad.evaluate import main as evaluate_main
    from quad.train import main as train_main
    path = tmp_path / "q.pt"
    if kind == "wrong_size":
        ren.save(ren.LipschitzREN(4, 3, 5, 2, gamma=1.0), path)
    elif kind == "garbage":
        path.write_text("not a model")
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"init_from": str(path)}))
    assert train_main(["--config", str(cfg)]) == 2
    assert evaluate_main(["--controllers", "ngtc", "--trajectories", "hor_loop", "--ngtc-model", str(path),
                          "--out", str(tmp_path / "out.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error:") for line in err)


def test_a_checked_checkpoint_name_gives_its_file_and_a_name_that_cannot_fly_is_refused_with_its_reason(tmp_path):
    """:func:`quad.ngtc.check_checkpoint`, which the harness and ``quad.selection`` run on every name before a
    flight: the file behind a low-pass suffix comes back; a bad time constant, a missing file, a folder, a REN of
    other sizes and a file that is no model each raise, naming the problem."""
    import ren
    from ren.errors import RENFileError
    from quad.ngtc import check_checkpoint
    shipped = str(ROOT / "models" / "ngtc.pt")
    assert check_checkpoint(shipped) == shipped == check_checkpoint(shipped + "@surprise_tau=0.05")
    wrong, junk = tmp_path / "wrong.pt", tmp_path / "junk.pt"
    ren.save(ren.LipschitzREN(4, 3, 5, 2, gamma=1.0), wrong)
    junk.write_text("not a model")
    for name, error, reason in ((shipped + "@surprise_tau=-1", ValueError, "0–10 s"),
                                (str(tmp_path / "none.pt") + "@surprise_tau=0.05", ValueError, "no such NGTC"),
                                (str(wrong), ValueError, "sizes"), (str(junk), RENFileError, "junk.pt"),
                                (str(tmp_path), ValueError, "not a file")):
        with pytest.raises(error, match=reason):
            check_checkpoint(name)
    # a checkpoint whose recorded wiring no controller can fly: each refused by name, before any flight (a flag
    # "false" would have been read as True, a NaN scale flown as NaN commands, and 10⁹ s of low-pass as no feedback)
    good = torch.load(shipped, weights_only=True)
    cases = (("output_scale", float("nan"), "output_scale"), ("output_scale", -10.0, "output_scale"),
             ("output_scale", True, "output_scale"), ("output_scale", "10", "output_scale"),
             ("symmetric", "false", "symmetric"), ("attenuate", 1, "attenuate"),
             ("surprise_time_constant", 1e9, "0–10 s"), ("surprise_time_constant", float("nan"), "0–10 s"),
             ("config", [1], "metadata"), ("metadata", None, "metadata"), ("ren", {"ren": 3}, "without its Q"))
    for key, value, reason in cases:
        bad = {**good, "metadata": {**good["metadata"], "config": dict(good["metadata"]["config"])}}
        if key == "output_scale":
            bad["metadata"]["output_scale"] = value
        elif key in ("metadata", "ren"):
            bad[key] = value
        elif key == "config":
            bad["metadata"]["config"] = value
        else:
            bad["metadata"]["config"][key] = value
        path = tmp_path / "wired.pt"
        torch.save(bad, path)
        with pytest.raises(RENFileError, match=reason) as caught:
            check_checkpoint(str(path))
        assert str(path) in str(caught.value) and "\n" not in str(caught.value), (key, value)


def test_truncated_rollouts_keep_exactly_the_gradient_of_their_in_control_prefix():
    from quad.train import LOSS_SCALE, LOST_COST, _reference_tensor, rollout
    from quad.trajectories import flat_state
    ctrl = NGTCController(_random_q(5), P)
    traj, T = TRAJECTORIES["hor_loop"], 60
    refs = _reference_tensor([traj], P)[:, 100:100 + T].repeat(2, 1, 1)
    x0 = torch.as_tensor(np.stack([flat_state(traj, 1.0, P)] * 2))
    f = torch.zeros(2, T, 3)
    f[1, :, 0] = 120.0  # row 1 is blown away: more than twice the vehicle's thrust
    tau = torch.zeros(2, T, 3)
    plant = QuadDynamics(P, drag=False, motor_lag=True)
    args = (ctrl, plant, x0, refs, f.double(), tau.double(), P, torch.float64)
    _, steps = rollout(*args, "truncate", per_rollout=True)
    k = [int(s) for s in steps]
    assert k[0] == T - 1 and 0 < k[1] < T - 1  # one row stays in control, the other is lost mid-window
    params = list(ctrl.operator.parameters())
    loss = rollout(*args, "truncate")
    grad = torch.autograd.grad(loss, params)
    # the same loss composed by hand: each row's cost over its in-control steps only, then LOST_COST per step
    composed = 0.0
    for row in range(2):
        sub = (ctrl, plant, x0[row:row + 1], refs[row:row + 1, :k[row] + 1], f[row:row + 1].double(),
               tau[row:row + 1].double(), P, torch.float64)
        prefix_mean, _ = rollout(*sub, "drop", per_rollout=True)
        total = prefix_mean * k[row] + (T - 1 - k[row]) * LOST_COST
        composed = composed + torch.log1p(total / (T - 1) / LOSS_SCALE).sum() / 2
    grad_ref = torch.autograd.grad(composed, params)
    assert torch.allclose(loss, composed, rtol=1e-12)
    assert all(torch.isfinite(g).all() for g in grad)
    assert sum(float(g.abs().sum()) for g in grad) > 0
    for g, h in zip(grad, grad_ref):
        assert torch.allclose(g, h, rtol=1e-9, atol=1e-12)
    # the drop rule gives the lost row no gradient at all; truncation keeps its prefix
    drop_lost = torch.autograd.grad(rollout(*(a[1:2] if torch.is_tensor(a) and a.dim() and a.shape[0] == 2 else a
                                              for a in args), "drop"), params, allow_unused=True)
    assert all(g is None or float(g.abs().max()) == 0.0 for g in drop_lost)


def test_infeasible_training_loops_really_exceed_the_rotor_limit():
    from quad.train import INFEASIBLE_RATIO, NGTCTrainConfig, _draw_references
    from quad.trajectories import feasibility_ratio
    cfg = NGTCTrainConfig(max_ratio=1.1, loop_fraction=0.5, infeasible_fraction=0.5, infeasible_max_ratio=1.3)
    trajs = _draw_references(cfg, P, 8, offset=0)
    ratios = [feasibility_ratio(t, P) for t in trajs]
    assert all(r <= 1.1 for r in ratios[:4]) and all(INFEASIBLE_RATIO <= r <= 1.3 for r in ratios[4:])
    assert [t.name.split("_")[0] for t in trajs] == ["lissajous"] * 2 + ["loop"] * 6
    held_out = _draw_references(cfg, P, 8, offset=50_000)
    assert not {t.description for t in trajs} & {t.description for t in held_out}


@settings(max_examples=6, deadline=None)
@given(world=st.integers(1, 4), count=st.integers(4, 9))
def test_the_shards_of_a_draw_are_the_whole_draw_dealt_out_in_turn(world, count):
    """Under torchrun each process draws every world-th reference: together the shards are the one-process draw,
    reference for reference (the same seeds, kinds and samples), and the dataset tensors are its rows."""
    from quad.train import NGTCTrainConfig, _draw_references, build_dataset
    cfg = NGTCTrainConfig(dataset=count, duration=2.0, loop_fraction=0.5, infeasible_fraction=0.25,
                          infeasible_max_ratio=1.3, eight_heading="fixed")
    whole = _draw_references(cfg, P, count, offset=0)
    _, refs = build_dataset(cfg, P, shard=(0, 1))
    t = np.linspace(0.0, 2.0, 7)
    for rank in range(world):
        trajs, part = build_dataset(cfg, P, shard=(rank, world))
        assert [tr.description for tr in trajs] == [tr.description for tr in whole[rank::world]]
        assert all(np.array_equal(a.reference(t), b.reference(t)) for a, b in zip(trajs, whole[rank::world]))
        assert torch.equal(part, refs[rank::world])


def test_a_draw_smaller_than_the_process_count_is_refused():
    from quad.train import DrawTooSmall, NGTCTrainConfig, build_dataset
    with pytest.raises(DrawTooSmall, match="3 processes need at least 3 training references"):
        build_dataset(NGTCTrainConfig(dataset=2, duration=2.0), P, shard=(0, 3))
    assert len(build_dataset(NGTCTrainConfig(dataset=3, duration=2.0), P, shard=(2, 3))[0]) == 1
    from quad.train import processes_sharing
    with pytest.raises(DrawTooSmall, match=r"2 processes need at least 2 sequences in a batch \(the config gives 1\)"):
        processes_sharing(1, "sequences in a batch", (1, 2))
    assert processes_sharing(2, "sequences in a batch", (1, 2)) == (1, 2)


def test_shipped_ngtc_holds_attitude_through_the_near_free_fall_phase_that_used_to_tumble_it():
    # lissajous_13 reaches a reference specific thrust of 1.5 m/s² near t = 5.75 s; with the former
    # 1e-3 N floor in DFBC's rate feed-forward the shipped NGTC spun up to 50 rad/s there and crashed
    from quad.evaluate import run_one
    rec = run_one("ngtc", "lissajous_13", "none")
    assert not rec["crashed"] and rec["rmse"] < 0.3


def test_on_policy_starts_resume_the_recorded_closed_loop_exactly_and_stop_before_control_is_lost():
    from quad.train import LOST_RATE, NGTCTrainConfig, OnPolicyStarts, _reference_tensor
    lost_error = 0.4  # tight enough that the infeasible vertical loop loses control within the 1.5 s kept here
    cfg = NGTCTrainConfig(horizon=20, on_policy_pool=3, lost_error=lost_error, dtype="float64", drag_scale_max=1.5,
                          force_max=2.0)
    trajs = [TRAJECTORIES["hor_loop"], TRAJECTORIES["hor_loop_inf"], TRAJECTORIES["ver_loop_inf"]]
    refs = _reference_tensor(trajs, P)[:, :151]
    torch.manual_seed(0)
    ctrl = NGTCController(_random_q(5), P)
    starts = OnPolicyStarts(cfg, ctrl, trajs, refs, P)
    gen = torch.Generator().manual_seed(0)
    starts.refresh(gen)
    pool = starts.pool
    last_possible = refs.shape[1] - cfg.horizon - 1
    assert 0 < pool["lost"] < 3 and (pool["last"] < last_possible).any() and (pool["last"] == last_possible).any()
    state, x0, r, goal, f, tau, plant, rows, steps = starts.sample(gen, 64)
    last = pool["last"][rows]
    assert (steps >= 1).all() and (steps <= last).all() and (steps < last).any()
    # every start is an in-control state on its own reference at its own step
    ref_rows = pool["idx"][rows]
    assert torch.equal(r[:, 0], refs[ref_rows, steps])
    assert (torch.linalg.norm(x0[:, :3] - r[:, 0, :3], dim=1) <= lost_error).all()
    # one closed-loop step from a sampled start lands on the pool's next recorded state: plant state,
    # controller memory (previous state, command, Q's state) and disturbance are aligned step by step
    step = ctrl.youla.step_fn(torch.float64)
    new_state, u = step(state, x0, r[:, 0])
    x1 = plant.step(x0, u, f_ext=f[:, 0], tau_ext=tau[:, 0])
    inside = steps < last
    assert torch.allclose(x1[inside], pool["x"][rows, steps + 1][inside], rtol=0, atol=1e-12)
    assert torch.allclose(new_state.q_state[inside], pool["q"][rows, steps + 1][inside], rtol=0, atol=1e-12)
    # from the last recorded state of a run that was lost, the next step is out of control
    import youla
    lost = (pool["last"] < last_possible).nonzero()[:, 0]
    k = pool["last"][lost]
    edge = youla.ControllerState(pool["x"][lost, k - 1], pool["u"][lost, k - 1], pool["q"][lost, k])
    _, u = step(edge, pool["x"][lost, k], refs[pool["idx"][lost], k])
    x1 = plant.step(pool["x"][lost, k], u, f_ext=pool["f"][lost, k], tau_ext=pool["tau"][lost, k])
    e = torch.linalg.norm(x1[:, :3] - refs[pool["idx"][lost], k + 1, :3], dim=1)
    assert ((e > lost_error) | (torch.linalg.norm(x1[:, 10:13], dim=1) > LOST_RATE)).all()


def test_cost_targets_replace_only_the_infeasible_references_and_the_cost_and_lost_test_use_them():
    from quad.train import (INFEASIBLE_RATIO, NGTCTrainConfig, TARGET_DIM, _draw_references, _reference_tensor,
                            cost_targets, rollout)
    from quad.trajectories import feasibility_ratio, feasible_copy, flat_state
    cfg = NGTCTrainConfig(max_ratio=1.1, loop_fraction=0.5, infeasible_fraction=0.5, infeasible_max_ratio=1.3,
                          feasible_target_ratio=1.0)
    trajs = _draw_references(cfg, P, 4, offset=0)
    refs = _reference_tensor(trajs, P)
    targets = cost_targets(cfg, trajs, refs, P)
    t = np.arange(refs.shape[1]) * P.dt
    for i, tr in enumerate(trajs):
        if feasibility_ratio(tr, P) > INFEASIBLE_RATIO:
            want = feasible_copy(tr, 1.0, P).reference(t)[:, :TARGET_DIM]
            assert np.allclose(targets[i].numpy(), want, atol=1e-12)
            assert float((targets[i] - refs[i, :, :TARGET_DIM]).abs().max()) > 0.1
        else:
            assert torch.equal(targets[i], refs[i, :, :TARGET_DIM])
    assert sum(feasibility_ratio(tr, P) > INFEASIBLE_RATIO for tr in trajs) == 2
    assert torch.equal(cost_targets(NGTCTrainConfig(), trajs, refs, P), refs[..., :TARGET_DIM])
    # the rollout's cost and its lost test read the targets, not the reference Q and DFBC see
    ctrl = NGTCController(_random_q(5), P)
    T = 30
    r = refs[:1, 100:100 + T]
    x0 = torch.as_tensor(flat_state(trajs[0], 1.0, P))[None]
    zero = torch.zeros(1, T, 3, dtype=torch.float64)
    plant = QuadDynamics(P, drag=False, motor_lag=True)
    args = (ctrl, plant, x0, r, zero, zero, P, torch.float64, "truncate")
    same, k_same = rollout(*args, per_rollout=True, targets=r[..., :TARGET_DIM].clone())
    default, k_default = rollout(*args, per_rollout=True)
    assert torch.equal(same, default) and torch.equal(k_same, k_default) and int(k_default) == T - 1
    away = r[..., :TARGET_DIM].clone()
    away[..., 0] += 3.0  # 3 m off: beyond the 2 m lost error from the first step
    far, k_far = rollout(*args, per_rollout=True, targets=away)
    assert int(k_far) == 1 and float(far.detach()) > float(default.detach())


def test_infeasible_loss_scale_weights_only_the_references_beyond_the_rotor_limit():
    from quad.train import INFEASIBLE_RATIO, NGTCTrainConfig, _draw_references, loss_scales, rollout_loss
    from quad.trajectories import feasibility_ratio
    cfg = NGTCTrainConfig(max_ratio=1.1, loop_fraction=0.5, infeasible_fraction=0.5, infeasible_max_ratio=1.3,
                          loss_scale=0.05, infeasible_loss_scale=0.5)
    trajs = _draw_references(cfg, P, 4, offset=0)
    scale = loss_scales(cfg, trajs, P)
    hard = [feasibility_ratio(tr, P) > INFEASIBLE_RATIO for tr in trajs]
    assert sum(hard) == 2
    assert scale.tolist() == [0.5 if h else 0.05 for h in hard]
    assert torch.all(loss_scales(NGTCTrainConfig(loss_scale=0.05), trajs, P) == 0.05)
    # per-rollout scales: each rollout's log term uses its own scale
    c = torch.tensor([0.01, 2.0, 0.02, 1.0], dtype=torch.float64, requires_grad=True)
    loss = rollout_loss(c, "truncate", scale)
    assert float(loss.detach()) == pytest.approx(float(torch.log1p(c.detach() / scale).mean()), rel=1e-15)
    loss.backward()
    assert torch.allclose(c.grad, 0.25 / (scale + c.detach()))


def test_inner_copy_scale_one_is_dfbc_itself_and_a_shrunk_copy_halves_its_error_on_the_infeasible_loop():
    from quad.evaluate import run_one
    from quad.experiments import inner_copy
    res = inner_copy(("hor_loop_inf",), scales=(1.0, 0.8))["hor_loop_inf"]
    same, shrunk = res["rows"]
    assert same["rmse"] == pytest.approx(run_one("dfbc", "hor_loop_inf", "none", crash_error=30.0)["rmse"], rel=1e-12)
    assert same["thrust_ratio"] > 1.1 and shrunk["thrust_ratio"] < 1.0
    assert not shrunk["crashed"] and shrunk["rmse"] < 0.5 * same["rmse"]
    assert res["best_scale"] == 0.8


def test_eights_experiment_separates_yaw_limited_from_thrust_limited_eights_and_refuses_bad_controllers(tmp_path, capsys):
    from quad.experiments import main as experiments_main, thrust_limited_eights
    res = thrust_limited_eights(count=2, controllers=("dfbc",))
    for r in res["yaw_limited"]:    # drawn beyond the limit along the velocity; well inside it at ψ ≡ 0
        assert r["heading"] == "velocity" and r["ratio"] >= 1.1 and r["ratio_fixed_heading"] < 0.9
    assert all(1.1 <= r["ratio"] <= 1.3 for r in res["thrust_limited"]["references"])
    dfbc = res["thrust_limited"]["controllers"]["dfbc"]
    assert len(dfbc["rmse"]) == 2 and 0.01 < dfbc["mean"] < 1.0    # flyable, not exact: the rotors saturate
    assert experiments_main(["eights", "--controllers", "dfbc,ngtc:" + str(tmp_path / "none.pt"),
                             "--out", str(tmp_path / "e.json")]) == 2
    assert experiments_main(["eights", "--controllers", "pid", "--out", str(tmp_path / "e.json")]) == 2
    assert experiments_main(["eights", "--controllers", ",", "--out", str(tmp_path / "e.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error:") for line in err) and not (tmp_path / "e.json").exists()


def test_the_mirror_experiment_finds_dfbc_symmetric_and_refuses_bad_controllers(tmp_path, capsys):
    from quad.experiments import main as experiments_main, mirror_symmetry
    res = mirror_symmetry(("dfbc",), ("lemniscate_inf", "hor_loop"))
    for row in res["dfbc"].values():   # the vehicle and DFBC are symmetric: the same RMSE, and not a trivial one
        assert abs(row["rmse"] - row["rmse_mirrored"]) < 1e-9 and row["rmse"] > 0.05
    assert experiments_main(["mirror", "--controllers", "ngtc:" + str(tmp_path / "none.pt"),
                             "--out", str(tmp_path / "m.json")]) == 2
    assert experiments_main(["mirror", "--controllers", ",", "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error:") for line in err) and not (tmp_path / "m.json").exists()


def test_q_sees_a_flight_only_through_the_surprise_the_reference_window_features_are_the_same_for_any_q(tmp_path,
                                                                                                      capsys):
    """The premise of ``nmpc_dagger: false`` and of the nmpc-labels experiment: two different closed loops on one
    reference give Q the same reference-window features, step for step, and differ in the surprise."""
    from quad.distill import _controller, fly
    from quad.experiments import SURPRISE_FEATURES, main as experiments_main
    from quad.train import _reference_tensor
    tr = TRAJECTORIES["hor_loop_inf"]
    refs = _reference_tensor([tr], P).to(torch.float64)[:, :151]   # 1.5 s
    x0 = torch.as_tensor(tr.initial_state(P))[None]
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    v_zero, _, _, x_zero = fly(_controller("zero", P), refs, x0, plant, states=True)
    v_q, _, _, x_q = fly(_controller("models/ngtc.pt", P), refs, x0, plant, states=True)
    assert torch.linalg.norm(x_q[0, -1, :3] - x_zero[0, -1, :3]) > 0.05          # the two flights differ
    assert torch.equal(v_q[..., SURPRISE_FEATURES:], v_zero[..., SURPRISE_FEATURES:])
    assert (v_q[..., :SURPRISE_FEATURES] - v_zero[..., :SURPRISE_FEATURES]).abs().max() > 1e-4
    assert experiments_main(["nmpc-labels", "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path / "n.json")]) == 2
    # nmpc-fit: an unusable model, a missing, unparsable or invalid config, a draw without infeasible loops
    (tmp_path / "junk.json").write_text("{")
    (tmp_path / "bad.json").write_text('{"method": "distill"}')
    feasible = json.loads(Path("models/ngtc_config.json").read_text()) | {"infeasible_fraction": 0.0, "references": 16}
    (tmp_path / "feasible.json").write_text(json.dumps(feasible))
    for extra in (["--model", str(tmp_path / "none.pt")], ["--config", str(tmp_path / "missing.json")],
                  ["--config", str(tmp_path / "junk.json")], ["--config", str(tmp_path / "bad.json")],
                  ["--config", str(tmp_path / "feasible.json")], ["--iterations", "-1"],
                  ["--save-dir", str(tmp_path / "junk.json" / "sub")]):   # below a file
        assert experiments_main(["nmpc-fit", *extra, "--out", str(tmp_path / "n.json")]) == 2, extra
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 8 and all(line.startswith("error:") for line in err) and not (tmp_path / "n.json").exists()
    assert "feasible.json: its draw has no reference beyond the rotor limit" in err[5]   # the draw was made


def test_training_fit_scores_a_teacher_against_itself_as_exact_and_the_zero_q_as_missing_every_label(tmp_path, capsys):
    # the two fixed points of the measure: a model that is the teacher carries its flights exactly (same RMSE,
    # relative error 0), a_Q ≡ 0 misses all of each label (relative error 1) and flies as DFBC does
    from quad.experiments import loop_group, main as experiments_main, training_fit
    small = json.loads(Path("models/ngtc_config.json").read_text()) | {"references": 8, "infeasible_fraction": 0.5}
    (tmp_path / "small.json").write_text(json.dumps(small))
    res = training_fit(str(tmp_path / "small.json"), "models/ngtc.pt", ["models/ngtc.pt", "zero"])
    groups = res["groups"]
    assert res["_settings"]["training_loops"] == 4
    assert sum(g["count"] for g in groups.values()) == 4 + 3
    assert {"hor_loop_inf", "ver_loop_inf", "lemniscate_inf"} <= set(groups)
    for name, g in groups.items():
        same, zero = g["models"]["models/ngtc.pt"], g["models"]["zero"]
        assert same["rmse"] == pytest.approx(g["teacher_rmse"], rel=1e-9, abs=1e-12), name
        assert same["relative_error"] < 1e-4, name
        assert zero["relative_error"] == pytest.approx(1.0, abs=1e-9), name
    # rows not swapped: DFBC alone flies the horizontal infeasible loop worse than the shipped Q (5.96 against 4.16 m)
    assert groups["hor_loop_inf"]["models"]["zero"]["rmse"] > groups["hor_loop_inf"]["teacher_rmse"]
    assert loop_group(TRAJECTORIES["lemniscate_inf"]) == "horizontal eight"
    assert loop_group(TRAJECTORIES["ver_loop"]) == "vertical circle"
    assert loop_group(TRAJECTORIES["circle_fig2"]) == "other"
    # bad input: no model, an unusable teacher or model, a missing config
    for extra in (["--models", ","], ["--teacher", str(tmp_path / "none.pt")], ["--models", str(tmp_path / "none.pt")],
                  ["--config", str(tmp_path / "missing.json")]):
        assert experiments_main(["training-fit", "--config", str(tmp_path / "small.json"), "--teacher", "models/ngtc.pt",
                                 *extra, "--out", str(tmp_path / "f.json")]) == 2, extra
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 4 and all(line.startswith("error:") for line in err) and not (tmp_path / "f.json").exists()


@pytest.mark.parametrize("cmd", ["inner-copy", "prior", "contraction", "feedforward-bound", "eights", "mirror", "nmpc-labels",
                                 "nmpc-fit", "training-fit"])
def test_experiments_refuse_an_unwritable_out_path_with_one_line_before_any_work(tmp_path, capsys, cmd):
    from quad.experiments import main as experiments_main
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert experiments_main([cmd, "--out", str(blocker / "sub" / "x.json")]) == 2  # parent is a file
    assert experiments_main([cmd, "--out", str(tmp_path)]) == 2                    # a directory
    assert experiments_main([cmd, "--out", "/proc/ngtc-test.json"]) == 2             # refused even to root
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: cannot write --out") for line in err)


@pytest.mark.parametrize("cmd", ["contraction", "eights", "mirror", "neighbours"])
def test_experiments_over_controllers_refuse_a_missing_or_damaged_checkpoint_with_one_line(tmp_path, capsys, cmd):
    from quad.experiments import main as experiments_main
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes((ROOT / "models" / "ngtc.pt").read_bytes()[:2000])
    for spec in (f"dfbc,ngtc:{tmp_path / 'none.pt'}", f"dfbc,ngtc:{damaged}"):
        assert experiments_main([cmd, "--controllers", spec, "--out", str(tmp_path / "x.json")]) == 2, spec
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error:") for line in err), err
    assert not (tmp_path / "x.json").exists()


def test_a_q_saved_by_nmpc_fit_loads_with_its_wiring_starts_a_distillation_where_it_was_and_certifies(tmp_path):
    # the saved file is the curriculum's hand-over: a config's init_from must get back the same a_Q, not the
    # plain wiring of a symmetric Q or another output scale
    import copy
    from quad.distill import DistillConfig
    from quad.experiments import save_q_checkpoint
    from quad.ngtc import checkpoint_wiring
    from quad.train import warm_start
    from verify.certify import main as certify_main
    q, meta = load_q("models/ngtc.pt")
    scale, _, symmetric, tau = checkpoint_wiring(meta)
    assert symmetric and tau == 0.0 and scale == 10.0
    moved = copy.deepcopy(q)
    with torch.no_grad():   # not the shipped Q: a file that saved the original would pass as well
        next(moved.parameters()).add_(0.01)
    cfg = DistillConfig(teachers=["zero"], init_from="models/ngtc.pt", gamma=float(q.gamma), output_scale=scale,
                        symmetric=True)
    path = save_q_checkpoint(NGTCController(moved, P, scale, symmetric=True), cfg, tmp_path / "it7.pt", 7, "test")
    back, back_meta = load_q(str(path))
    assert checkpoint_wiring(back_meta) == (scale, False, True, 0.0)
    assert all(torch.equal(back.state_dict()[k], w) for k, w in moved.state_dict().items())
    started = warm_start(DistillConfig(teachers=["zero"], init_from=str(path), gamma=float(q.gamma),
                                       output_scale=scale, symmetric=True))
    assert all(torch.allclose(started.state_dict()[k].double(), w.double()) for k, w in moved.state_dict().items())
    with pytest.raises(ValueError, match="symmetric"):   # a plain-wired run refuses it, as it refuses V
        warm_start(DistillConfig(teachers=["zero"], init_from=str(path), gamma=float(q.gamma), output_scale=scale))
    assert certify_main([str(path)]) == 0


def test_q_shown_the_reference_alone_answers_the_reference_only_and_shown_the_surprise_alone_answers_the_plant_only():
    """The ablation rows of ``python -m quad.experiments channels``. Reference alone: Q's output along the closed
    loop is the same step for step in two plants of different drag (the flights themselves differ). Surprise alone:
    in the drag-free plant, the controller's own model, the surprise is zero and so is a_Q, although the reference
    window is not; with drag a_Q is not zero. A mask on the wrong coordinates fails one of the two."""
    from dataclasses import replace

    from quad.distill import fly
    from quad.train import _reference_tensor
    tr = TRAJECTORIES["hor_loop"]
    refs = _reference_tensor([tr], P).to(torch.float64)[:, :121]   # 1.2 s
    x0 = torch.as_tensor(tr.initial_state(P))[None]
    drag = QuadDynamics(P, drag=True, motor_lag=True)
    more_drag = QuadDynamics(replace(P, drag=tuple(2 * d for d in P.drag), drag_h=2 * P.drag_h), drag=True,
                             motor_lag=True)
    no_drag = QuadDynamics(P, drag=False, motor_lag=True)
    q = _random_q(3)
    reference_only = NGTCController(q, P, q_inputs="reference")
    _, a1, r1 = fly(reference_only, refs, x0, drag)
    _, a2, r2 = fly(reference_only, refs, x0, more_drag)
    assert abs(float(r1) - float(r2)) > 1e-4 and a1.abs().max() > 1e-3
    assert torch.equal(a1, a2)
    _, a_full1, _ = fly(NGTCController(q, P), refs, x0, drag)
    _, a_full2, _ = fly(NGTCController(q, P), refs, x0, more_drag)
    assert (a_full1 - a_full2).abs().max() > 1e-4        # NGTC itself does answer the plant
    surprise_only = NGTCController(q, P, q_inputs="surprise")
    assert torch.equal(fly(surprise_only, refs, x0, no_drag)[1], torch.zeros_like(a1))
    assert fly(surprise_only, refs, x0, drag)[1].abs().max() > 1e-4
    assert torch.equal(fly(NGTCController(q, P, q_inputs="all"), refs, x0, drag)[1], a_full1)
    assert NGTCController(q, P, q_inputs="surprise").lipschitz_bound == NGTCController(q, P).lipschitz_bound
    with pytest.raises(ValueError, match="q_inputs"):
        NGTCController(q, P, q_inputs="window")


def test_channels_experiment_flies_dfbc_as_the_harness_does_and_refuses_an_unusable_model(tmp_path, capsys):
    """``channels`` on the shipped Q, one trajectory, no held-out draw: its DFBC row is the numpy harness's RMSE
    (two implementations of one flight), its NGTC row the shipped controller as every loader wires it, and in the
    drag-free plant NGTC and the reference-only row coincide
    exactly (the surprise is zero there). An unusable model is one line, exit 2, no output written."""
    from quad.controllers import make_controller
    from quad.experiments import _capped_rmse, main as experiments_main, q_channels
    res = q_channels("models/ngtc.pt", ("ver_loop_inf",), held_out=False)["trajectories"]["ver_loop_inf"]
    harness = _capped_rmse(make_controller("dfbc", P), TRAJECTORIES["ver_loop_inf"], P)
    assert res["DFBC"]["drag"] == pytest.approx(harness, rel=1e-6)
    assert res["NGTC"]["no drag"] == res["Q on the reference alone"]["no drag"]
    assert res["NGTC"]["drag"] < 0.6 * res["DFBC"]["drag"]   # the shipped model meets this loop's target (README)
    from quad.distill import _controller, fly
    from quad.train import _reference_tensor
    refs = _reference_tensor([TRAJECTORIES["ver_loop_inf"]], P).to(torch.float64)
    x0 = torch.as_tensor(TRAJECTORIES["ver_loop_inf"].initial_state(P))[None]
    assert res["NGTC"]["drag"] == float(fly(_controller("models/ngtc.pt", P), refs, x0,   # the shipped controller
                                            QuadDynamics(P, drag=True, motor_lag=True))[2][0])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert experiments_main(["channels", "--model", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "c.json").exists()


def test_surprise_filter_experiment_at_zero_is_the_shipped_controller_and_a_filter_changes_only_the_feedback(tmp_path,
                                                                                                         capsys):
    """``surprise-filter`` on the shipped Q, one trajectory, no held-out draw: τ = 0 flies as the shipped controller
    as every loader wires it (and DFBC's row as DFBC), a filter changes the flight, and in the drag-free plant — where
    the surprise is zero, so its filter has nothing to act on — every τ flies as τ = 0. An unusable model is one line,
    exit 2."""
    from quad.distill import _controller, fly
    from quad.experiments import main as experiments_main, surprise_filter
    from quad.ngtc import checkpoint_wiring
    from quad.train import _reference_tensor
    res = surprise_filter("models/ngtc.pt", (0.0, 0.05), ("ver_loop_inf",), held_out=False)["trajectories"]["ver_loop_inf"]
    traj = TRAJECTORIES["ver_loop_inf"]
    refs = _reference_tensor([traj], P).to(torch.float64)
    x0 = torch.as_tensor(traj.initial_state(P))[None]
    drag = QuadDynamics(P, drag=True, motor_lag=True)
    assert res["τ = 0 s"] == float(fly(_controller("models/ngtc.pt", P), refs, x0, drag)[2][0])
    assert res["DFBC"] == float(fly(_controller("zero", P), refs, x0, drag)[2][0])
    assert abs(res["τ = 0.05 s"] - res["τ = 0 s"]) > 1e-4
    q, meta = load_q("models/ngtc.pt")
    no_drag = QuadDynamics(P, drag=False, motor_lag=True)
    flown = [fly(NGTCController(q.to(torch.float64), P, *checkpoint_wiring(meta)[:3], surprise_time_constant=tau),
                 refs, x0, no_drag)[2] for tau in (0.0, 0.05)]
    assert torch.equal(flown[0], flown[1])
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert experiments_main(["surprise-filter", "--model", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "s.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "s.json").exists()


def test_output_bound_experiment_without_a_bound_is_the_shipped_controller_and_a_small_ball_changes_the_flight(
        tmp_path, capsys):
    """``output-bound`` on the shipped Q, one trajectory, no held-out draw: the unbounded row flies as
    ``surprise-filter``'s τ = 0 row (the same controller), a ball wider than any a_Q of the flight flies the same bits,
    one smaller than the flight's largest a_Q changes it, and the recorded sizes are the unbounded flight's.
    An unusable model is one line, exit 2."""
    from quad.experiments import main as experiments_main, output_bound, surprise_filter
    res = output_bound("models/ngtc.pt", (1e6, 1.0), ("ver_loop_inf",), held_out=False)
    rows = res["trajectories"]["ver_loop_inf"]
    plain = surprise_filter("models/ngtc.pt", (0.0,), ("ver_loop_inf",), held_out=False)["trajectories"]["ver_loop_inf"]
    assert rows["no bound"] == plain["τ = 0 s"] and rows["DFBC"] == plain["DFBC"]
    size = res["a_q_size"]["ver_loop_inf"]
    assert 1.0 < size["max"] < 1e6 and 0 < size["mean"] <= size["max"]
    assert rows["r = 1e+06 m/s²"] == rows["no bound"]
    assert abs(rows["r = 1 m/s²"] - rows["no bound"]) > 1e-3
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert experiments_main(["output-bound", "--model", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "o.json").exists()


def test_closed_loop_contraction_under_a_mismatch_flies_the_other_plant_with_the_same_controllers(tmp_path, capsys):
    """``contraction --mismatch``: the same controllers and pairs on another plant (here 30 % heavier) give other
    distances, each recorded with its mismatch; an unknown mismatch is one line, exit 2."""
    from quad.experiments import closed_loop_contraction, main as experiments_main
    same = dict(controllers=("dfbc",), pairs=2, seconds=0.3)
    nominal, heavier = closed_loop_contraction(**same), closed_loop_contraction(**same, mismatch="mass_x1.3")
    assert nominal["dfbc"]["mismatch"] == "none" and heavier["dfbc"]["mismatch"] == "mass_x1.3"
    assert nominal["dfbc"]["final_ratio_max"] != heavier["dfbc"]["final_ratio_max"]
    assert experiments_main(["contraction", "--mismatch", "mass_x9", "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown mismatch 'mass_x9'" in err[0] and not (tmp_path / "c.json").exists()


def test_small_gain_experiment_sees_no_channel_without_a_mismatch_and_a_conclusive_verdict_with_one(tmp_path, capsys):
    """``small-gain`` on the shipped Q: γ_Q = s_out · γ = 30, re-checked against Q's certificate through the mirror
    average; the channel a_Q ↦ Q's input through the quadrotor's own torch code is exactly zero when the true plant is
    the nominal model, and positive under a mismatch, with the verdict its product says. An unusable model is one
    line, exit 2."""
    import youla
    from quad.experiments import main as experiments_main, small_gain
    res = small_gain("models/ngtc.pt", ("none", "tau_x1.3"), references=1, seconds=0.1, power_iters=2, iters=1,
                     floor_iterations=10)
    for v in res["mismatches"].values():
        assert v["gamma_q"] == pytest.approx(30.0) and v["gamma_q_source"] == "checked"
        # no certificate proves less than the floor, and the model's own proves 30: the floor lies below it
        assert 10.0 < v["gamma_q_floor"] <= 30.0
        assert v["fails_for_any_certificate"] == (v["gamma_q_floor"] * v["gamma_delta_estimate"] >= 1)
        assert v["gamma_delta_estimate"] > 0 and v["product"] == pytest.approx(30.0 * v["gamma_delta_estimate"])
        assert (v["verdict"] == "fails") == (v["product"] >= 1) and v["gamma_q_max"] == 1 / v["gamma_delta_estimate"]
    q, _ = load_q("models/ngtc.pt")
    ngtc = NGTCController(q.to(torch.float64), QuadParams(), 10.0, symmetric=True)
    tr = TRAJECTORIES["hor_loop"]
    t = np.arange(10) * 0.01
    from quad.ngtc import ngtc_reference
    refs = torch.as_tensor(ngtc_reference(tr, t))[None]
    x0 = torch.as_tensor(tr.initial_state(QuadParams()))[None]
    perfect = youla.small_gain_check(ngtc.nominal, ngtc.youla, x0, 10, refs=refs, iters=1, power_iters=1,
                                     through_features=True)
    assert perfect.gamma_delta_estimate == 0.0 and perfect.holds
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert experiments_main(["small-gain", "--model", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "o.json").exists()


_SIGNAL_ROW = st.tuples(*[st.one_of(st.just(0.0), st.floats(-1e3, 1e3, allow_subnormal=False))] * 3)
_SIGNALS = st.lists(_SIGNAL_ROW, min_size=1, max_size=12).map(lambda rows: np.array(rows, dtype=np.float64))


@settings(max_examples=60, deadline=None)
@given(_SIGNALS, st.data())
def test_a_signal_given_another_signals_sizes_has_those_sizes_in_its_own_directions(direction, data):
    """``with_size_of(s, d)``: at each step the length of s and the direction of d; zero where d has no direction
    (zero rows, which the strategy draws often); a signal given its own sizes is itself; and the size of d never
    leaks in (d scaled by any c > 0 gives the same signal)."""
    from quad.experiments import with_size_of
    size = np.array(data.draw(st.lists(_SIGNAL_ROW, min_size=len(direction), max_size=len(direction))), dtype=np.float64)
    out = with_size_of(size, direction)
    has_direction = np.abs(direction).max(1) > 0
    # math.hypot does not square into subnormals: the reference stays exact for rows of 1e-160 (hypothesis draws them)
    length = lambda x: np.array([math.hypot(*row) for row in x])
    np.testing.assert_allclose(length(out)[has_direction], length(size)[has_direction], rtol=1e-12, atol=1e-300)
    assert np.all(out[~has_direction] == 0)
    both = has_direction & (np.linalg.norm(size, axis=1) > 0)
    d = direction[both] / np.abs(direction[both]).max(1, keepdims=True)   # cos is scale-free; tiny rows stay exact
    o = out[both] / np.abs(out[both]).max(1, keepdims=True)
    cos = (o * d).sum(1) / (np.linalg.norm(o, axis=1) * np.linalg.norm(d, axis=1))
    np.testing.assert_allclose(cos, 1.0, rtol=1e-12)
    np.testing.assert_allclose(with_size_of(direction, direction), direction, rtol=1e-12, atol=1e-12)
    c = data.draw(st.floats(1e-3, 1e3))
    np.testing.assert_allclose(with_size_of(size, c * direction), out, rtol=1e-12, atol=1e-9)


def test_direction_agreement_reads_parallel_opposite_and_orthogonal_pushes():
    from quad.experiments import direction_agreement
    rng = np.random.default_rng(3)
    a = rng.normal(size=(200, 3))
    same = direction_agreement(a, 2 * a)
    assert same["mean_cos"] == pytest.approx(1.0) and same["whole_cos"] == pytest.approx(1.0)
    assert same["size_ratio"] == pytest.approx(0.5) and same["relative_distance"] == pytest.approx(0.5)
    assert direction_agreement(a, -a)["mean_cos"] == pytest.approx(-1.0)
    ortho = np.cross(a, rng.normal(size=(200, 3)))   # perpendicular to a at every step
    assert direction_agreement(a, ortho)["mean_cos"] == pytest.approx(0.0, abs=1e-12)
    # a step where one signal is zero has no angle: it is left out of the mean cosine, not counted as 0
    b = 3 * a
    b[:100] = 0.0
    assert direction_agreement(a, b)["mean_cos"] == pytest.approx(1.0)


@settings(max_examples=80, deadline=None)
@given(_SIGNALS, st.data())
def test_direction_agreement_does_not_depend_on_the_signals_scale_down_to_subnormal_squares(a, data):
    """Cosines are scale-free and the size ratio scales with the signal: scaling ``a`` by c from 10⁻¹⁸⁰ to 10¹⁸⁰
    (where a plain norm's squares become subnormal or overflow) moves the cosines by rounding only and the size
    ratio by exactly c, up to rounding; every cosine lies in [−1, 1]."""
    from quad.experiments import direction_agreement
    b = np.array(data.draw(st.lists(_SIGNAL_ROW, min_size=len(a), max_size=len(a))), dtype=np.float64)
    c = 10.0 ** data.draw(st.sampled_from([-180, -160, -100, 0, 100, 160, 180]))
    # c·a itself must be a normal float: a product that is subnormal (or 0) has lost digits before the function runs
    nonzero = np.abs(c * a[a != 0])
    assume(np.all(nonzero >= np.finfo(float).tiny) and np.all(np.isfinite(nonzero)))
    base, scaled = direction_agreement(a, b), direction_agreement(c * a, b)
    for key in ("mean_cos", "whole_cos"):
        if np.isnan(base[key]):
            assert np.isnan(scaled[key])
            continue
        assert -1 - 1e-12 <= base[key] <= 1 + 1e-12
        assert scaled[key] == pytest.approx(base[key], rel=1e-12, abs=1e-12)
    # a ratio to a 1e-308 row overflows; so may one row's ratio where the mean of them would not (every row's ratio is
    # at most len(a) times the mean), and the function gives inf there, as documented
    if np.isfinite(base["size_ratio"]) and np.isfinite(c * base["size_ratio"] * len(a)):
        assert scaled["size_ratio"] == pytest.approx(c * base["size_ratio"], rel=1e-12)
    swapped = direction_agreement(b, c * a)
    assert np.isnan(swapped["mean_cos"]) == np.isnan(scaled["mean_cos"])
    if not np.isnan(swapped["mean_cos"]):
        assert swapped["mean_cos"] == pytest.approx(scaled["mean_cos"], rel=1e-12, abs=1e-12)


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(sorted(TRAJECTORIES)), st.integers(0, 2 ** 31 - 1))
def test_the_reference_frame_is_orthonormal_along_the_track_and_splits_a_push_without_loss(name, seed):
    """Where the frame is defined its rows are orthonormal, the first along the reference velocity, the second in the
    plane of velocity and reference thrust on the thrust's side; the three components of any push carry its whole
    energy; a push correlates +1 with itself and −1 with its opposite on each axis it has energy on."""
    from quad.experiments import PUSH_FRAME_AXES, axis_parts, frame_components, reference_frame
    params, steps = QuadParams(), 400
    traj = TRAJECTORIES[name]
    frame, defined = reference_frame(traj, steps, params.dt, params.gravity)
    s = traj.sample(np.arange(steps) * params.dt)
    assert defined.any()
    assert not defined[np.linalg.norm(s["v"], axis=1) < 0.1].any()
    f = frame[defined]
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", f, f), np.broadcast_to(np.eye(3), f.shape), atol=1e-12)
    v = s["v"][defined]
    np.testing.assert_allclose(f[:, 0] * np.linalg.norm(v, axis=1, keepdims=True), v, atol=1e-9)
    thrust = s["a"][defined] + np.array([0.0, 0.0, params.gravity])
    assert np.all((f[:, 1] * thrust).sum(1) > 0) and np.allclose((f[:, 2] * thrust).sum(1), 0.0, atol=1e-9)
    a = np.random.default_rng(seed).normal(size=(steps, 3))
    same, opposite = frame_components(a, a, frame, defined), frame_components(a, -a, frame, defined)
    energy = sum(same[axis]["a_rms"] ** 2 for axis in PUSH_FRAME_AXES)
    assert energy == pytest.approx(float(np.mean(np.sum(a[defined] ** 2, axis=1))), rel=1e-12)
    for axis in PUSH_FRAME_AXES:
        assert same[axis]["correlation"] == pytest.approx(1.0) and opposite[axis]["correlation"] == pytest.approx(-1.0)
        assert opposite[axis]["b_mean"] == -same[axis]["a_mean"] and opposite[axis]["b_rms"] == same[axis]["a_rms"]
    parts = axis_parts(a, frame, defined)   # the parts add up to the push where the frame is defined, else to 0
    np.testing.assert_allclose(parts.sum(0)[defined], a[defined], atol=1e-12)
    assert np.all(parts[:, ~defined] == 0)
    for i in range(3):   # part i lies along axis i
        others = [j for j in range(3) if j != i]
        np.testing.assert_allclose(np.einsum("nj,nkj->nk", parts[i], frame[:, others]), 0.0, atol=1e-12)
    # a constant push along the reference thrust has its whole size as that component's mean, nothing laterally
    push = 2.5 * frame[:, 1]
    along = frame_components(push, push, frame, defined)
    assert along["along_thrust"]["a_mean"] == pytest.approx(2.5) and along["lateral"]["a_rms"] == pytest.approx(0, abs=1e-12)


def test_push_direction_replays_ngtc_as_a_feedforward_and_flies_the_signals_it_stores(tmp_path, capsys):
    """``push-direction`` on the shipped Q, the lemniscate, one search iteration: Q's a_Q replayed in DFBC flies as
    NGTC did (the premise of the comparison); every RMSE in the result is the flight of the signal stored beside it
    (re-flown here, the swapped ones rebuilt from the stored signals); a search from the reference itself is never
    worse than DFBC (its first iterate is DFBC); the NMPC witness flies as `nmpc-labels`' committed replay."""
    from quad.experiments import main as experiments_main, push_direction, with_size_of
    from quad.feedforward import fly_feedforward
    res, signals = push_direction("models/ngtc.pt", {"lemniscate_inf": (1.0, 5e-4)}, iterations=1)
    row, traj = res["lemniscate_inf"], TRAJECTORIES["lemniscate_inf"]
    assert row["a_q_replayed_rmse"] == pytest.approx(row["ngtc_rmse"], rel=1e-5)
    assert row["ngtc_rmse"] > row["dfbc_rmse"]    # the shipped Q loses this trajectory (README, Targets)
    a_q = signals["lemniscate_inf/a_q"]
    from quad.experiments import PUSH_FRAME_AXES, _push_direction_markdown, axis_parts, plot_push_direction, reference_frame
    lateral = axis_parts(signals["lemniscate_inf/nmpc"], *reference_frame(traj, a_q.shape[0], 0.01, 9.81))[2]
    expected, replays = [row["a_q_replayed_rmse"]], [a_q]   # re-flown here in one batch, in another order
    for label in ("searched", "nmpc"):
        w, v = signals[f"lemniscate_inf/{label}"], row["witnesses"][label]
        assert w.shape == a_q.shape and w.dtype == np.float64
        expected += [v["witness_size_q_direction_rmse"], v["rmse"], v["q_size_witness_direction_rmse"]]
        replays += [with_size_of(w, a_q), w, with_size_of(a_q, w)]
    expected += [row["axes"]["nmpc"]["lateral"]["without"], row["axes"]["nmpc"]["lateral"]["only"]]
    replays += [signals["lemniscate_inf/nmpc"] - lateral, lateral]
    assert [f["rmse"] for f in fly_feedforward(traj, np.stack(replays))] == expected
    assert row["witnesses"]["searched"]["rmse"] <= row["dfbc_rmse"] + 1e-12
    assert set(row["witnesses"]["nmpc"]["frame"]) == set(PUSH_FRAME_AXES)
    assert set(row["axes"]) == {"a_q", "searched", "nmpc"}
    assert _push_direction_markdown(res).count("| lemniscate_inf |") == 7   # 2 witnesses × 2 tables, 3 pushes × 1
    plot_push_direction(signals, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000
    committed = json.loads(Path("results/nmpc_labels/nmpc_labels.json").read_text())["lemniscate_inf"]["replay"]["1"]
    assert row["witnesses"]["nmpc"]["rmse"] == pytest.approx(committed, rel=1e-4)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for args in (["--model", str(tmp_path / "junk.pt")], ["--iterations", "-1"]):
        assert experiments_main(["push-direction", *args, "--out", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error:") for line in err)
    assert not (tmp_path / "p.json").exists() and not list(tmp_path.glob("*.npz"))
    with pytest.raises(ValueError, match="named trajectories"):
        push_direction("models/ngtc.pt", {"spiral": (1.0, 5e-4)})


def test_every_training_style_reference_falls_in_one_of_the_three_families_the_channels_table_groups_by():
    from quad.experiments import _reference_kind
    from quad.trajectories import lissajous, random_loop
    kinds = [_reference_kind(lissajous(i)) for i in range(3)] + [_reference_kind(random_loop(i, eight_heading="fixed"))
                                                                   for i in range(12)]
    assert kinds[:3] == ["Lissajous"] * 3
    assert set(kinds[3:]) == {"circle", "figure-eight"}      # both kinds are drawn in 12 loops
    assert [_reference_kind(TRAJECTORIES[n]) for n in ("hor_loop", "ver_loop_inf", "lemniscate_inf")] == \
        ["circle", "circle", "figure-eight"]


def test_the_specialist_pair_flies_q_a_within_the_rotor_limit_q_b_beyond_it_and_judges_it_by_the_rule(
        monkeypatch, tmp_path, capsys):
    """``specialist-pair`` on small draws: Q_B is the candidate with the lowest score on the choice draw; the pair's
    RMSE on each selection reference is Q_A's own held-out flight within the rotor limit and Q_B's beyond it (the
    split recomputed here from the thrust ratio); Q_A as its own Q_B changes nothing and does not qualify; DFBC
    flies Table II's infeasible loops as Table II says. Bad input is one line, exit 2."""
    import quad.selection as sel
    from quad.experiments import _specialist_pair_markdown, main as experiments_main, specialist_pair
    from quad.train import INFEASIBLE_RATIO
    from quad.trajectories import feasibility_ratio
    monkeypatch.setattr(sel, "SELECTION_DRAWS", (("validation", 8, 50_000), ("second", 8, 70_000)))
    monkeypatch.setattr(sel, "SELECTION_DRAW", {**sel.SELECTION_DRAW, "duration": 4.0})   # shorter flights, same split
    copy_o = "models/ngtc_distill_copy_O_it100.pt"
    res = specialist_pair("models/ngtc.pt", ["zero", copy_o], choice_draw=(8, 90_000), fresh_draw=(8, 110_000))
    q_b = res["q_b"]
    assert q_b == min(res["choice"], key=lambda p: res["choice"][p]["geo"]) and set(res["choice"]) == {"zero", copy_o}
    trajs = [t for _, ts in sel.selection_trajectories(P) for t in ts]
    beyond = [feasibility_ratio(t, P) >= INFEASIBLE_RATIO - 1e-9 for t in trajs]
    rule = res["rule"]
    assert rule["beyond_rotor_limit"] == beyond and 0 < sum(beyond) < len(beyond)
    draws = sel.selection_draws(P)
    own = {p: [r for d in sel.held_out(p, draws, P)["draws"].values() for r in d["rmse"]] for p in ("models/ngtc.pt", q_b)}
    # a second flight of the same batch agrees to ~1e-8, not bit for bit (torch's kernels)
    assert rule["rmse_pair"] == pytest.approx([own[q_b if b else "models/ngtc.pt"][i] for i, b in enumerate(beyond)],
                                              rel=1e-6)
    differ = [abs(a - b) > 1e-3 * b for a, b in zip(own[q_b], own["models/ngtc.pt"])]
    # the two fly some references on each side of the split differently: a swapped assignment could not pass
    assert any(d and b for d, b in zip(differ, beyond)) and any(d and not b for d, b in zip(differ, beyond))
    # the fresh draw: its own references and split, judged alike; the pair qualifies only where both steps pass
    from quad.train import NGTCTrainConfig, _draw_references
    fresh_trajs = _draw_references(NGTCTrainConfig(**sel.SELECTION_DRAW), P, 8, offset=110_000)
    fresh = res["fresh_rule"]
    assert fresh["beyond_rotor_limit"] == [feasibility_ratio(t, P) >= INFEASIBLE_RATIO - 1e-9 for t in fresh_trajs]
    assert fresh["rmse_pair"] != rule["rmse_pair"] and fresh["references"] == 8
    assert res["qualifies"] == (rule["qualifies"] and fresh["qualifies"])
    # Q_A as its own Q_B changes nothing, so it cannot qualify; with the first step forced to pass, the fresh
    # draw's failure alone must still keep the pair out
    real, verdicts = sel.rule_verdict, []
    monkeypatch.setattr(sel, "rule_verdict", lambda *a: verdicts.append(real(*a)) or (None if len(verdicts) == 1
                                                                                        else verdicts[-1]))
    alone = specialist_pair("models/ngtc.pt", ["models/ngtc.pt"], choice_draw=(8, 90_000), fresh_draw=(4, 110_000),
                            diagnostic=())
    assert alone["table2_infeasible"] == {} and "does not qualify." in _specialist_pair_markdown(alone)
    assert (f"| Q_B: `{q_b}` |" if q_b != "zero" else "| DFBC: `zero` |") in _specialist_pair_markdown(res)
    assert verdicts == ["not lower by the margin"] * 2 and alone["rule"]["ratio"] == alone["fresh_rule"]["ratio"] == 1.0
    assert alone["rule"]["qualifies"] and not alone["fresh_rule"]["qualifies"] and not alone["qualifies"]
    dfbc = res["table2_infeasible"]["zero"]
    assert [round(dfbc[n], 2) for n in ("hor_loop_inf", "ver_loop_inf", "lemniscate_inf")] == [5.96, 2.82, 0.71]
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for args in ([str(tmp_path / "junk.pt")], [","], ["zero", "--fresh-draw", "192"], ["zero", "--fresh-draw", "1,5"],
                 ["models/ngtc.pt@surprise_tau=-1"]):
        assert experiments_main(["specialist-pair", "--candidates", *args, "--out", str(tmp_path / "s.json")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "s.json").exists()
