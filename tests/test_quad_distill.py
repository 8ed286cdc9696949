"""quad.distill: teacher choice, the relabelling identity DAgger relies on, config errors, a run that certifies."""
import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import youla
from quad import QuadDynamics, QuadParams, TRAJECTORIES
from quad.distill import choose_teachers, fly, load_distill_config
from quad.ngtc import NGTCController, load_q, make_q
from quad.train import _reference_tensor

P = QuadParams()
# The distillation runs below check properties that hold for references of any length; 2 s (200 steps, the
# copy teacher's and the NMPC's too) keeps each run a few seconds where the 10 s of training took a minute.
SHORT_S = 2.0


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5), st.integers(1, 8), st.floats(0.05, 1.0), st.integers(0, 10_000))
def test_teacher_choice_keeps_teacher_0_unless_another_beats_it_by_the_margin(k, n, margin, seed):
    g = torch.Generator().manual_seed(seed)
    rmse = torch.rand(k, n, generator=g, dtype=torch.float64) * 3
    if k > 1:   # ties and near-ties at the margin are where a rule breaks
        rmse[1, : n // 2] = margin * rmse[0, : n // 2]
    pick = choose_teachers(rmse, margin)
    for j in range(n):
        others = rmse[:, j].min()
        if others < margin * rmse[0, j]:
            assert rmse[pick[j], j] == others
        else:
            assert pick[j] == 0


def test_a_teacher_relabelling_its_own_flight_gives_back_its_own_a_q():
    """DAgger labels the student's features with a teacher run open loop on them; on the teacher's own
    closed loop that must reproduce the a_Q it flew with (Q sees only features, never the plant state)."""
    q, meta = load_q("models/ngtc.pt")
    ctrl = NGTCController(q.to(torch.float64), P, float(meta["output_scale"]))
    trajs = [TRAJECTORIES["hor_loop"], TRAJECTORIES["ver_loop_inf"]]
    refs = _reference_tensor(trajs, P)[:, :151].to(torch.float64)   # 1.5 s
    x0 = torch.as_tensor(np.stack([t.initial_state(P) for t in trajs]))
    v, a, rmse = fly(ctrl, refs, x0, QuadDynamics(P, drag=True, motor_lag=True))
    assert v.shape == (2, 150, 96) and a.shape == (2, 150, 3) and torch.isfinite(rmse).all()
    assert a.abs().max() > 0.1     # Q acts: the identity below is not 0 = 0
    again = ctrl.operator.rollout(v.double())
    assert torch.allclose(again.float(), a, atol=1e-4)
    # another Q labels the same features differently — the labels are the teacher's, not the recording's
    other = NGTCController(make_q(1, 3.0, torch.float64), P, 10.0)
    with torch.no_grad():
        for p in other.operator.parameters():
            p.add_(0.1 * torch.randn_like(p))
    assert (other.operator.rollout(v.double()).float() - a).abs().max() > 0.1


@pytest.mark.parametrize("patch, words", [({"typo": 1}, "unknown"), ({"margin": 1.5}, "margin"),
                                          ({"teachers": []}, "teachers"), ({"teachers": ["nope.pt"]}, "unusable"),
                                          ({"batch": 0}, "batch"), ({"gamma": "3"}, "gamma"), ({"dtype": "half"}, "dtype"),
                                          ({"start": "x"}, "unknown"),
                                          # a γ = 3 start does not fit the class γ = 1: refused before any flight
                                          ({"init_from": "models/ngtc_long_L1_it80.pt", "gamma": 1.0}, "init_from"),
                                          # the zero teacher labels, it is no checkpoint to start a student from
                                          ({"teachers": ["models/ngtc.pt", "zero"]}, "is a teacher, not a checkpoint"),
                                          # nor is a mirror image, whose file must exist as any teacher's
                                          ({"teachers": ["models/ngtc.pt", "mirror:models/ngtc.pt"]}, "is a teacher, not"),
                                          ({"teachers": ["mirror:nope.pt"]}, "unusable teacher"),
                                          # the NMPC labels clean flights only: never teacher 0, once at most,
                                          # and no checkpoint to start from
                                          ({"teachers": ["nmpc", "models/ngtc_apg.pt"],
                                            "init_from": "models/ngtc_apg.pt"}, "not first"),
                                          ({"teachers": ["models/ngtc_apg.pt", "nmpc", "nmpc"],
                                            "init_from": "models/ngtc_apg.pt"}, "may appear once"),
                                          ({"teachers": ["models/ngtc_apg.pt", "nmpc"]}, "is a teacher, not"),
                                          # the copy teacher borrows teacher 0's surprise response: never first
                                          ({"teachers": ["copy", "models/ngtc_apg.pt"],
                                            "init_from": "models/ngtc_apg.pt"}, "not first"),
                                          ({"teachers": ["models/ngtc_apg.pt", "copy", "copy"],
                                            "init_from": "models/ngtc_apg.pt"}, "may appear once"),
                                          ({"teachers": ["models/ngtc_apg.pt", "copy"]}, "is a teacher, not"),
                                          ({"copy_scales": []}, "copy_scales"), ({"copy_scales": [0.9, 1.5]}, "copy_scales"),
                                          ({"copy_scales": [0.0]}, "copy_scales"), ({"copy_scales": [True]}, "copy_scales"),
                                          ({"copy_refine": -1}, "copy_refine"), ({"copy_refine": 2.5}, "copy_refine"),
                                          ({"copy_refine": True}, "copy_refine"),
                                          ({"copy_refine_knot_dt": 0.0}, "copy_refine_knot_dt"),
                                          ({"surprise_time_constant": -0.01}, "surprise_time_constant"),
                                          ({"surprise_time_constant": float("nan")}, "surprise_time_constant"),
                                          ({"surprise_time_constant": "0.05"}, "surprise_time_constant"),
                                          ({"weight_average": 1.0}, "weight_average"),
                                          ({"weight_average": -0.1}, "weight_average"),
                                          ({"weight_average": True}, "weight_average"),
                                          ({"weight_average_start": -1}, "weight_average_start"),
                                          ({"weight_average_start": 2.5}, "weight_average_start"),
                                          ({"nmpc_rows": "all"}, "nmpc_rows"),
                                          ({"nmpc_rows": "infeasible"}, "needs 'nmpc' among the teachers"),
                                          ({"nmpc_dagger": "no"}, "nmpc_dagger"),
                                          ({"infeasible_teacher": "zero"}, "is not among the teachers"),
                                          ({"infeasible_fallback": "zero"}, "infeasible_fallback"),
                                          ({"eight_heading": "north"}, "eight_heading"),
                                          ({"infeasible_max_speed": 3.0}, "infeasible_max_speed"),
                                          ({"infeasible_max_speed": float("nan")}, "infeasible_max_speed"),
                                          ({"row_weighting": "max"}, "row_weighting"),
                                          ({"label_scale_floor": 0.0}, "label_scale_floor"),
                                          ({"label_scale_floor": float("inf")}, "label_scale_floor"),
                                          ({"infeasible_weight": 0.0}, "infeasible_weight"),
                                          ({"infeasible_weight": -2.0}, "infeasible_weight"),
                                          ({"shortfall_weight": 0.5}, "shortfall_weight"),
                                          ({"duration": 0.5}, "duration"), ({"duration": 600.0}, "duration"),
                                          ({"shortfall_weight": float("inf")}, "shortfall_weight"),
                                          ({"apg_weight": -1.0}, "apg_weight"),
                                          ({"apg_references": "some"}, "apg_references"),
                                          # the draw, bound and scale are the student's, not the APG term's
                                          ({"apg": {"gamma": 1.0}}, "apg"), ({"apg": {"horizon": 0}}, "apg"),
                                          ({"apg": {"lost_rule": "ignore"}}, "apg"), ({"apg": [1]}, "apg"),
                                          ({"apg_weight": 1.0, "infeasible_fraction": 0.0}, "no reference beyond")])
def test_bad_distill_configs_get_one_line_and_exit_2(tmp_path, capsys, patch, words):
    from quad.train import main as train_main
    raw = {"method": "distill", "teachers": ["models/ngtc_apg.pt"], **patch}
    with pytest.raises(ValueError, match=words):
        load_distill_config(raw)
    cfg = tmp_path / "d.json"
    cfg.write_text(json.dumps(raw))
    assert train_main(["--config", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")


def test_a_student_started_at_its_only_teacher_has_nothing_to_learn_certifies_and_resumes(tmp_path, capsys):
    from quad.distill import DistillConfig, distill
    from verify.certify import main as certify_main
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt"], references=2, validation=1, infeasible_fraction=0.0,
                        iterations=2, batch=2, dagger_every=1, validate_every=2, checkpoint_every=2, log_every=1,
                        gamma=1.0, checkpoint_dir=str(tmp_path / "run"))
    trainer, history = distill(cfg, P, progress=False, say=lambda s: None)
    losses = [h["loss"] for h in history if "loss" in h]
    assert len(losses) == 2 and losses[0] < 1e-6   # float32 rollout of the same REN: no error to speak of
    assert trainer.best_iteration == 2 and (tmp_path / "run" / "best.pt").exists()
    assert certify_main([str(tmp_path / "run" / "best.pt")]) == 0
    # resume: the aggregate is not in the checkpoint, so the resumed run relabels a flight of the resumed student
    said = []
    cfg.iterations = 3
    trainer, history = distill(cfg, P, progress=False, say=said.append)
    assert trainer.iteration == 3 and [h["iteration"] for h in history if "loss" in h] == [1, 2, 3]
    assert sum(s.startswith("DAgger at iteration 2") for s in said) == 1
    # another recipe in the same folder is refused before a teacher flies, and the checkpoint is left as it was
    latest = (tmp_path / "run" / "latest.pt").read_bytes()
    said.clear()
    with pytest.raises(youla.ResumeMismatch, match=r"\(lr 0\.001 → 0\.0005; dagger_every 1 → 50\)"):
        distill(replace(cfg, iterations=4, dagger_every=50, lr=5e-4), P, progress=False, say=said.append)
    assert said == [] and (tmp_path / "run" / "latest.pt").read_bytes() == latest


def test_the_shortfall_weight_reaches_the_loss_on_the_rows_of_references_beyond_the_rotor_limit(tmp_path, monkeypatch):
    import quad.distill as qd
    from quad.distill import DistillConfig, distill
    seen_refs, calls = [], []
    reference = qd._Data.reference
    monkeypatch.setattr(qd._Data, "reference", lambda self, idx: seen_refs.append(reference(self, idx)) or seen_refs[-1])
    loss = qd.sequence_loss
    monkeypatch.setattr(qd, "sequence_loss", lambda *a, **kw: calls.append((a, seen_refs[-1])) or loss(*a, **kw))
    # two references: a Lissajous (feasible, 0) and an infeasible loop (1), the draw's order
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt"], references=2, validation=1, infeasible_fraction=0.5,
                        iterations=2, batch=8, dagger_every=0, validate_every=2, checkpoint_every=2, log_every=1,
                        gamma=1.0, shortfall_weight=4.0, checkpoint_dir=str(tmp_path / "run"))
    distill(cfg, P, progress=False, say=lambda s: None)
    assert len(calls) == 2
    for args, refs in calls:
        assert args[7] == 4.0 and torch.equal(args[8], refs == 1)
    assert any(bool((refs == 1).any() and (refs == 0).any()) for _, refs in calls)   # both kinds were drawn


def test_the_weighting_by_reference_energy_runs_in_a_distillation(tmp_path):
    """The disturbed flags and reference energies come from the distillation set itself (rows in reference
    order, clean and disturbed flights alternating): a student at its only teacher still has nothing to learn."""
    from quad.distill import DistillConfig, distill
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt"], references=2, validation=1, infeasible_fraction=0.0,
                        iterations=2, batch=4, dagger_every=1, validate_every=2, checkpoint_every=2, log_every=1,
                        gamma=1.0, row_weighting="label_scale_reference", checkpoint_dir=str(tmp_path / "run"))
    _, history = distill(cfg, P, progress=False, say=lambda s: None)
    losses = [h["loss"] for h in history if "loss" in h]
    # step 1: the student is its teacher; step 2 (after an Adam step and a DAgger round): finite
    assert len(losses) == 2 and 0 <= losses[0] < 1e-6 and np.isfinite(losses[1])


def test_the_apg_term_adds_its_weight_times_quad_trains_closed_loop_loss(tmp_path):
    """A student at its only teacher has no regression error, so the first loss is the APG term alone:
    positive (a closed loop under disturbance costs something) and proportional to its weight (the same draws)."""
    from quad.distill import DistillConfig, distill
    first = {}
    for w in (1.0, 2.5):
        cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt"], references=2, validation=1, infeasible_fraction=0.0,
                            iterations=1, batch=2, dagger_every=0, validate_every=1, checkpoint_every=1, log_every=1,
                            gamma=1.0, apg_weight=w, apg_references="all", apg={"batch": 2, "horizon": 20},
                            checkpoint_dir=str(tmp_path / f"run{w}"))
        _, history = distill(cfg, P, progress=False, say=lambda s: None)
        first[w] = [h["loss"] for h in history if "loss" in h][0]
    assert first[1.0] > 1e-4 and abs(first[2.5] / first[1.0] - 2.5) < 1e-3
    # only the references beyond the rotor limit, and the draw has none: refused before training, by the
    # config check (one line, exit 2: test_bad_distill_configs_…) and by distill itself
    cfg.apg_references, cfg.checkpoint_dir = "infeasible", str(tmp_path / "none")
    with pytest.raises(ValueError, match="no reference beyond the rotor limit"):
        distill(cfg, P, progress=False, say=lambda s: None)
    with pytest.raises(ValueError, match="no reference beyond the rotor limit"):
        load_distill_config({"method": "distill", "teachers": ["models/ngtc_apg.pt"], "gamma": 1.0, "apg_weight": 1.0,
                             "references": 2, "infeasible_fraction": 0.0})


def test_mirror_adds_every_training_references_mirror_image_to_the_distillation_set(tmp_path):
    from quad.distill import DistillConfig, distill
    said = []
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt"], references=2, validation=1, infeasible_fraction=0.0,
                        iterations=2, batch=2, dagger_every=1, validate_every=2, checkpoint_every=2, log_every=1,
                        gamma=1.0, mirror=True, checkpoint_dir=str(tmp_path / "run"))
    distill(cfg, P, progress=False, say=said.append)
    # 2 references and their 2 mirror images, a clean and a disturbed flight each, then one DAgger round as many
    assert any(s.startswith("DAgger at iteration 1") and s.endswith("16 sequences") for s in said), said


def test_the_distillation_set_knows_each_rows_reference_and_whether_it_was_disturbed():
    from quad.distill import _Data
    data, n = _Data(3), 3
    for block in range(4):
        labels = torch.arange(n, dtype=torch.float32)[:, None, None].expand(n, 2, 3)   # row i: reference i
        data.add(torch.full((n, 2, 96), float(block)), labels, disturbed=block % 2 == 1)
    idx = torch.arange(len(data))
    assert len(data) == 12 and torch.equal(data.v[idx, 0, 0], (idx // n).float())   # rows in blocks, in order
    assert torch.equal(data.reference(idx), idx % n) and torch.equal(data.a[idx, 0, 0], (idx % n).float())
    assert data.disturbed(idx).tolist() == [False] * 3 + [True] * 3 + [False] * 3 + [True] * 3
    with pytest.raises(AssertionError, match="blocks"):
        data.add(data.v[:n], data.a[:n], disturbed=True)    # two disturbed blocks in a row
    with pytest.raises(AssertionError, match="blocks"):
        data.add(data.v[:2], data.a[:2], disturbed=False)   # not every reference


def test_infeasible_max_speed_changes_only_the_draw_of_references_beyond_the_rotor_limit():
    """The distillation config hands ``infeasible_max_speed`` to quad.train's draw: the feasible references stay
    those of the 18 m/s draw (so held-out feasible numbers compare like for like), the infeasible ones change."""
    from quad.train import _draw_references
    base = {"method": "distill", "teachers": ["models/ngtc_apg.pt", "zero"], "init_from": "models/ngtc_apg.pt",
            "infeasible_fraction": 0.5, "loop_fraction": 0.5}
    old = load_distill_config(base).train_config()
    wide = load_distill_config({**base, "infeasible_max_speed": 22.0}).train_config()
    assert old.infeasible_max_speed == 18.0 and wide.infeasible_max_speed == 22.0
    a, b = (_draw_references(c, P, 8, offset=0) for c in (old, wide))
    assert a[:4] == b[:4]                                   # Lissajous and feasible loops
    assert sum(x != y for x, y in zip(a[4:], b[4:])) >= 3   # the loops beyond the limit: a new draw


def test_a_duration_sets_every_drawn_references_length_and_the_filter_looks_at_that_span():
    """``duration`` reaches quad.train's draw: every training and validation reference is that long, the
    tensors have one row per 10 ms step of it, and the thrust filter holds over the shortened span (a loop drawn as
    beyond the rotor limit passes it within those seconds, a feasible one never does)."""
    from quad.train import INFEASIBLE_RATIO, _draw_references, beyond_rotor_limit
    from quad.trajectories import feasibility_ratio
    cfg = load_distill_config({"method": "distill", "teachers": ["models/ngtc_apg.pt"], "infeasible_fraction": 0.5,
                               "loop_fraction": 0.5, "max_ratio": 1.1, "infeasible_max_ratio": 1.3, "duration": 2.5})
    tcfg = cfg.train_config()
    assert tcfg.duration == 2.5
    for offset in (0, 50_000):
        trajs = _draw_references(tcfg, P, 8, offset=offset)
        assert all(t.duration == 2.5 for t in trajs)
        assert _reference_tensor(trajs, P).shape[:2] == (8, 251)
        ratios = [feasibility_ratio(t, P) for t in trajs]
        assert beyond_rotor_limit(trajs, P) == [False] * 4 + [True] * 4
        assert all(r <= 1.1 for r in ratios[:4]) and all(INFEASIBLE_RATIO <= r <= 1.3 for r in ratios[4:])
    # the default is the evaluation's 10 s
    assert load_distill_config({"method": "distill", "teachers": ["models/ngtc_apg.pt"]}).train_config().duration == 10.0


def test_the_zero_teacher_is_dfbc_alone_flown_on_the_plant():
    """"zero" labels a_Q ≡ 0: its flight is DFBC's own (numpy path, drag and motor lag) to round-off."""
    from quad import DFBC
    from quad.distill import _controller
    cfg = load_distill_config({"method": "distill", "teachers": ["models/ngtc_apg.pt", "zero"], "init_from": "models/ngtc_apg.pt",
                               "eight_heading": "fixed"})
    assert cfg.teachers[1] == "zero" and cfg.train_config().eight_heading == "fixed"
    traj = TRAJECTORIES["lemniscate_inf"]
    refs = _reference_tensor([traj], P)[:, :301].to(torch.float64)   # 3 s, into the first lobe
    x0 = torch.as_tensor(traj.initial_state(P))[None]
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    v, a, rmse = fly(_controller("zero", P), refs, x0, plant)
    assert torch.equal(a, torch.zeros_like(a)) and v.abs().max() > 0.1   # features flow, nothing comes out
    dfbc, x, sq = DFBC(P), traj.initial_state(P), 0.0
    for k in range(300):
        x = plant.step_numpy(x, dfbc.control(x, traj.reference(np.array(k * P.dt))))
        sq += float(np.sum((x[:3] - traj.reference(np.array((k + 1) * P.dt))[:3]) ** 2))
    assert abs(float(rmse[0]) - (sq / 300) ** 0.5) < 1e-9 and float(rmse[0]) > 0.01


def test_a_low_pass_suffix_flies_the_checkpoints_q_behind_that_filter_and_a_bad_one_is_refused():
    """``PATH@surprise_tau=T`` is PATH's Q, wired as its checkpoint says, with the surprise low-passed at T: its
    flight is that of an NGTCController built so by hand, and not the unfiltered one."""
    from quad.distill import _controller
    from quad.ngtc import split_low_pass
    from quad.ngtc import checkpoint_wiring
    traj = TRAJECTORIES["lemniscate_inf"]
    refs = _reference_tensor([traj], P)[:, :101].to(torch.float64)
    x0 = torch.as_tensor(traj.initial_state(P))[None]
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    q, meta = load_q("models/ngtc.pt")
    scale, attenuate, symmetric, recorded = checkpoint_wiring(meta)
    assert recorded == 0.0
    by_hand = NGTCController(q.to(torch.float64), P, scale, attenuate, symmetric, 0.05)
    named = _controller("models/ngtc.pt@surprise_tau=0.05", P)
    assert named.surprise_time_constant == 0.05 and named.symmetric == symmetric
    a_named, a_hand = fly(named, refs, x0, plant)[1], fly(by_hand, refs, x0, plant)[1]
    a_plain = fly(_controller("models/ngtc.pt", P), refs, x0, plant)[1]
    assert torch.equal(a_named, a_hand) and (a_named - a_plain).abs().max() > 1e-3
    assert split_low_pass("mirror:a.pt@surprise_tau=0") == ("mirror:a.pt", 0.0)
    # the harness's ngtc:PATH and the selection's certificate read the suffix too; the certificate is the file's Q's
    from quad.ngtc import load_ngtc
    from quad.selection import _certified
    deployed = load_ngtc("models/ngtc.pt@surprise_tau=0.05", P, compiled=False)
    plain = load_ngtc("models/ngtc.pt", P, compiled=False)
    assert deployed.ctrl.surprise_time_constant == 0.05 and plain.ctrl.surprise_time_constant == 0
    assert _certified("models/ngtc.pt@surprise_tau=0.05")["verdict"] == "certified"
    for bad in ("a.pt@surprise_tau=", "a.pt@surprise_tau=fast", "a.pt@surprise_tau=-1", "a.pt@surprise_tau=nan",
                "a.pt@surprise_tau=11"):
        with pytest.raises(ValueError, match="surprise time constant"):
            split_low_pass(bad)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["hor_loop_inf", "ver_loop_inf", "lemniscate_inf", "hor_loop"]), st.floats(0.0, 9.9),
       st.floats(0.3, 1.0), st.integers(0, 10_000))
def test_the_copy_feed_forward_makes_dfbc_ask_for_the_copys_thrust_from_any_state(name, t, scale, seed):
    """DFBC on the reference plus the copy's a_Q asks for the wrench it asks for on the copy (with the original's
    jerk and heading, which the copy's a_Q does not reach), whatever the state: the state must cancel."""
    from quad import DFBC
    from quad.distill import copy_feedforward
    from quad.trajectories import scaled_copy
    traj = TRAJECTORIES[name]
    r = torch.as_tensor(traj.reference(np.array([t])))
    r_copy = torch.as_tensor(scaled_copy(traj, scale).reference(np.array([t])))
    g = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(traj.initial_state(P))[None] + 0.5 * torch.randn(1, 17, generator=g, dtype=torch.float64)
    x[:, 6:10] /= torch.linalg.norm(x[:, 6:10])
    mixed = torch.cat([r_copy[:, :9], r[:, 9:]], 1)
    dfbc = DFBC(P)
    want, got = dfbc.wrench(x, mixed), dfbc.wrench(x, r, copy_feedforward(r, r_copy, P))
    assert torch.allclose(got, want, rtol=1e-12, atol=1e-9)
    if scale < 0.99 and name != "hor_loop":   # a real shrink moves the position loop's demand
        assert float(torch.linalg.norm(copy_feedforward(r, r_copy, P))) > 1e-3


def test_a_feed_forward_flight_of_zero_sees_the_features_and_flies_the_rmse_of_dfbc_alone():
    """fly_feedforward rebuilds Q's features from the states and commands after the flight: with a_Q ≡ 0 they must
    be those the zero teacher's NGTC computed online, and the RMSE its."""
    from quad.distill import _controller, fly_feedforward
    traj = TRAJECTORIES["ver_loop_inf"]
    refs = _reference_tensor([traj], P)[:, :201].to(torch.float64)
    x0 = torch.as_tensor(traj.initial_state(P))[None]
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    ctrl = _controller("zero", P)
    v, a, rmse = fly(ctrl, refs, x0, plant)
    v2, a2, rmse2 = fly_feedforward(ctrl, refs, torch.zeros(1, 200, 3, dtype=torch.float64), x0, plant)
    assert torch.equal(a2, a) and abs(float(rmse2[0] - rmse[0])) < 1e-12
    assert float((v2 - v).abs().max()) < 1e-5 and float(v.abs().max()) > 0.1   # float32 features


def test_the_copy_teacher_shrinks_the_loops_beyond_the_rotor_limit_and_leaves_the_others_to_dfbc():
    """On ``hor_loop_inf`` (DFBC 5.96 m) and ``ver_loop_inf`` (2.82) a shrunk copy flies far closer (the
    inner-copy yardstick: 1.11 at ×0.85, 0.44 at ×0.95); a reference not flagged is DFBC alone, label 0."""
    from quad.distill import _controller, copy_teacher
    names = ["hor_loop_inf", "ver_loop_inf", "hor_loop"]
    trajs = [TRAJECTORIES[n] for n in names]
    refs = _reference_tensor(trajs, P).to(torch.float64)
    x0 = torch.as_tensor(np.stack([t.initial_state(P) for t in trajs]))
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    ctrl = _controller("zero", P)
    v, a, rmse, scale = copy_teacher(trajs, refs, x0, plant, ctrl, P, [0.95, 0.85, 0.7], torch.tensor([True, True, False]))
    dfbc = fly(ctrl, refs, x0, plant)[2]
    assert scale.tolist() == [0.85, 0.95, 1.0]
    assert float(rmse[0]) < 0.25 * float(dfbc[0]) and float(rmse[1]) < 0.25 * float(dfbc[1])
    assert float(rmse[2]) == float(dfbc[2]) and torch.equal(a[2], torch.zeros_like(a[2]))
    # the label is the feed-forward alone, and it flies the RMSE reported
    from quad.distill import fly_feedforward
    again = fly_feedforward(ctrl, refs[:1], a[:1].double(), x0[:1], plant)[2]
    assert abs(float(again[0]) - float(rmse[0])) < 1e-4   # float32 labels


def test_the_copy_teachers_search_flies_closer_than_its_copy_and_its_label_flies_the_rmse_it_reports():
    """``refine``: the feed-forward search from the chosen copy and from the reference. Its signal replaces the copy's
    only where the re-flight is closer (2 s references, 2 iterations: both rows improve), and that signal, re-flown
    as a label, gives the RMSE reported."""
    from quad.distill import _controller, copy_teacher, fly_feedforward
    from quad.trajectories import _circle
    trajs = [_circle("short_ver", 4.0, 14.0, "xz", duration=2.0, ramp=0.5),
             _circle("short_hor", 3.0, 12.0, "xy", duration=2.0, ramp=0.5)]
    refs = _reference_tensor(trajs, P).to(torch.float64)
    x0 = torch.as_tensor(np.stack([t.initial_state(P) for t in trajs]))
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    ctrl = _controller("zero", P)
    rows = torch.tensor([True, True])
    _, _, plain, _ = copy_teacher(trajs, refs, x0, plant, ctrl, P, [0.95, 0.85], rows)
    said = []
    v, a, rmse, scale = copy_teacher(trajs, refs, x0, plant, ctrl, P, [0.95, 0.85], rows, refine=2, log=said.append)
    assert (rmse < plain - 1e-3).all() and scale.tolist() == [0.0, 0.0]
    assert len(said) == 1 and "search" in said[0]
    again = fly_feedforward(ctrl, refs, a.double(), x0, plant)[2]
    assert torch.allclose(again, rmse, atol=1e-4)   # float32 labels
    assert float(a.abs().max()) > 0.1


def test_a_distillation_with_the_copy_teacher_labels_the_loops_it_shrinks_clean_disturbed_and_relabelled(tmp_path):
    """The copy's label is its feed-forward plus teacher 0's a_Q on the features minus teacher 0's a_Q along the
    copy's clean flight: on that flight itself exactly the feed-forward (checked on the first block of labels)."""
    import quad.distill as distill_module
    from quad.distill import DistillConfig, distill
    seen = {}
    real_add = distill_module._Data.add

    def spy(self, v, a, disturbed):
        seen.setdefault("blocks", []).append((v.clone(), a.clone(), disturbed))
        return real_add(self, v, a, disturbed)

    said = []
    # 3 s: within 2 s from hover no shrunk copy of these loops flies closer than the loop itself
    cfg = DistillConfig(duration=3.0, teachers=["models/ngtc_apg.pt", "copy"], init_from="models/ngtc_apg.pt", references=4,
                        validation=1, infeasible_fraction=1.0, margin=0.9, iterations=2, batch=2, dagger_every=1,
                        validate_every=2, checkpoint_every=2, log_every=1, gamma=1.0, copy_scales=[0.9, 0.8],
                        checkpoint_dir=str(tmp_path / "run"))
    import unittest.mock
    with unittest.mock.patch.object(distill_module._Data, "add", spy):
        trainer, history = distill(cfg, P, progress=False, say=said.append)
    apg, copy = trainer.metadata["teachers"]
    assert copy["labels_infeasible"] >= 1 and sum(copy["scales"].values()) == copy["labels_infeasible"]
    assert copy["rmse_infeasible"] < apg["rmse_infeasible"]
    blocks = seen["blocks"]
    assert [b[2] for b in blocks] == [False, True, False, True]   # teachers' two flights, one DAgger round
    # rebuild the copy's flights and the choice, then read the labels the run stored
    from quad.distill import _controller, choose_teachers, copy_teacher
    from quad.train import _draw_references, beyond_rotor_limit
    trajs = _draw_references(cfg.train_config(), P, 4, offset=0)
    refs = _reference_tensor(trajs, P).to(torch.float64)
    x0 = torch.as_tensor(np.stack([t.initial_state(P) for t in trajs]))
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    teacher0 = _controller("models/ngtc_apg.pt", P)
    hard = torch.tensor(beyond_rotor_limit(trajs, P))
    v_c, ff, r_c, _ = copy_teacher(trajs, refs, x0, plant, teacher0, P, cfg.copy_scales, hard)
    rows = choose_teachers(torch.stack([fly(teacher0, refs, x0, plant)[2], r_c]), cfg.margin) == 1
    assert int(rows.sum()) == copy["labels_infeasible"]
    clean, disturbed = blocks[0][1], blocks[1]
    assert torch.allclose(clean[rows], ff[rows]) and torch.allclose(blocks[0][0][rows], v_c[rows])
    op0 = teacher0.operator
    with torch.no_grad():   # disturbed: feed-forward + teacher 0 on those features − teacher 0 on the copy's flight
        want = ff[rows] + op0.rollout(disturbed[0][rows].double()).float() - op0.rollout(v_c[rows].double()).float()
    assert torch.allclose(disturbed[1][rows], want, atol=1e-4)
    assert float((disturbed[1][rows] - ff[rows]).abs().max()) > 1e-3   # the surprise response is there
    assert all(np.isfinite(h["loss"]) for h in history if "loss" in h)
    assert any(s.startswith("DAgger at iteration 1") and s.endswith("16 sequences") for s in said), said


def test_a_teacher_cache_hit_gives_the_same_run_and_a_changed_teacher_setting_misses(tmp_path):
    """The cache must give back what flying gives (the same losses, DAgger rounds included: the disturbance
    generator resumes where the flights left it), and a setting the flights depend on must change the key."""
    from dataclasses import replace
    from quad.distill import DistillConfig, _teacher_cache_file, distill
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt", "zero"], init_from="models/ngtc_apg.pt", references=2,
                        validation=1, infeasible_fraction=0.5,
                        iterations=2, batch=2, dagger_every=1, validate_every=2, checkpoint_every=2, log_every=1,
                        gamma=1.0, teacher_cache=str(tmp_path / "cache"), checkpoint_dir=str(tmp_path / "a"))
    said_a, said_b = [], []
    _, first = distill(cfg, P, progress=False, say=said_a.append)
    assert _teacher_cache_file(cfg, P).exists() and not any("read from" in s for s in said_a)
    _, second = distill(replace(cfg, checkpoint_dir=str(tmp_path / "b"), lr=cfg.lr), P, progress=False,
                        say=said_b.append)
    assert any("read from" in s for s in said_b), said_b
    assert [h["loss"] for h in first if "loss" in h] == [h["loss"] for h in second if "loss" in h]
    assert [h.get("validation") for h in first] == [h.get("validation") for h in second]
    # the student's settings share the key, the teachers' do not
    assert _teacher_cache_file(replace(cfg, lr=1e-4, iterations=9, surprise_time_constant=0.05), P) == \
        _teacher_cache_file(cfg, P)
    for change in ({"margin": 0.5}, {"teachers": ["models/ngtc_apg.pt"]}, {"seed": 1}, {"drag_scale_max": 1.0},
                   {"copy_scales": [0.9]}, {"copy_refine": 3},
                   {"copy_refine_knot_dt": 0.3}):
        assert _teacher_cache_file(replace(cfg, **change), P) != _teacher_cache_file(cfg, P), change
    # a torn file is flown again, not trusted
    _teacher_cache_file(cfg, P).write_bytes(b"not a cache")
    said_c = []
    distill(replace(cfg, checkpoint_dir=str(tmp_path / "c")), P, progress=False, say=said_c.append)
    assert any("unusable" in s for s in said_c) and not any("read from" in s for s in said_c)
    # a cache that cannot be written is said once and the run goes on
    (tmp_path / "a_file").write_text("")
    said_d = []
    _, fourth = distill(replace(cfg, teacher_cache=str(tmp_path / "a_file"), checkpoint_dir=str(tmp_path / "d")), P,
                        progress=False, say=said_d.append)
    assert sum("not written" in s for s in said_d) == 1
    assert [h["loss"] for h in fourth if "loss" in h] == [h["loss"] for h in first if "loss" in h]


def test_two_runs_writing_one_teacher_cache_key_at_once_both_write_it_and_leave_nothing_aside(tmp_path, monkeypatch):
    # the chain runs steps side by side, and configs that differ in the student only share a key: while one run
    # saves its file aside, the other writes the key whole. With one name aside for both, the first run's rename
    # then found its file gone and the run went on uncached (seen on two runs side by side, 2026-12-19)
    import quad.distill as distill_module
    cache, said, nested = tmp_path / "cache" / "teachers-x.pt", [], []
    real_save = torch.save

    def save_while_another_run_writes(obj, path):
        real_save(obj, path)
        if not nested:
            nested.append(path)
            distill_module._write_teacher_cache(cache, {"run": "B"}, said.append)

    monkeypatch.setattr(torch, "save", save_while_another_run_writes)
    distill_module._write_teacher_cache(cache, {"run": "A"}, said.append)
    assert said == [] and nested
    assert torch.load(cache) == {"run": "A"}   # the later rename wins; either is a whole file
    assert [p.name for p in cache.parent.iterdir()] == ["teachers-x.pt"]


def _predictions_and_labels(batch, steps, scale, seed):
    """A seeded generator, (B, T, 3) standard-normal predictions and labels of size ``scale`` [m/s²]."""
    g = torch.Generator().manual_seed(seed)
    pred = torch.randn(batch, steps, 3, generator=g, dtype=torch.float64)
    return g, pred, scale * torch.randn(batch, steps, 3, generator=g, dtype=torch.float64)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 20), st.floats(0.0, 30.0), st.floats(1e-3, 1e3), st.integers(0, 10_000))
def test_the_label_scale_floor_interpolates_between_label_weighting_and_the_plain_mean(batch, steps, scale, floor,
                                                                                      seed):
    from quad.distill import sequence_loss
    g, pred, label = _predictions_and_labels(batch, steps, scale, seed)
    energy = (label ** 2).sum(-1).mean(-1)
    err = ((pred - label) ** 2).sum(-1).mean(-1)
    assert torch.isclose(sequence_loss(pred, label, "label_scale", floor), (err / (energy + floor)).mean())
    # a floor far above every label energy: the plain mean over the floor, to the ratio energy / floor
    huge = 1e6 * (float(energy.max()) + 1.0)
    rel = float(sequence_loss(pred, label, "label_scale", huge) * huge / sequence_loss(pred, label)) - 1.0
    assert -2e-6 < rel <= 1e-12
    # the same error on a zero-label sequence and on this one: the zero-label one's extra weight shrinks as the
    # floor grows (towards 1, the plain mean's)
    if float(energy[0]) > 1e-9:
        err0 = pred[:1] - label[:1]
        def share(f):
            return float(sequence_loss(err0, torch.zeros_like(err0), "label_scale", f)
                         / sequence_loss(pred[:1], label[:1], "label_scale", f))
        assert share(floor) > share(2 * floor) >= 1.0 - 1e-12


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 20), st.floats(0.0, 30.0), st.floats(1e-3, 1e3), st.integers(0, 10_000))
def test_label_scale_clean_weighs_disturbed_flights_by_the_floor_alone(batch, steps, scale, floor, seed):
    from quad.distill import sequence_loss
    g, pred, label = _predictions_and_labels(batch, steps, scale, seed)
    flags = torch.rand(batch, generator=g) < 0.5
    energy = (label ** 2).sum(-1).mean(-1)
    err = ((pred - label) ** 2).sum(-1).mean(-1)
    want = torch.where(flags, err / floor, err / (energy + floor)).mean()
    assert torch.isclose(sequence_loss(pred, label, "label_scale_clean", floor, flags), want)
    none, every = torch.zeros(batch, dtype=torch.bool), torch.ones(batch, dtype=torch.bool)
    # no disturbed row: label_scale; every row disturbed: the plain mean over the floor
    assert torch.isclose(sequence_loss(pred, label, "label_scale_clean", floor, none),
                         sequence_loss(pred, label, "label_scale", floor))
    assert torch.isclose(sequence_loss(pred, label, "label_scale_clean", floor, every) * floor,
                         sequence_loss(pred, label))
    with pytest.raises(ValueError, match="disturbed"):
        sequence_loss(pred, label, "label_scale_clean", floor)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 20), st.floats(0.0, 30.0), st.floats(1e-3, 1e3), st.integers(0, 10_000))
def test_label_scale_reference_weighs_each_row_by_its_references_clean_label_energy(batch, steps, scale, floor, seed):
    from quad.distill import sequence_loss
    g, pred, label = _predictions_and_labels(batch, steps, scale, seed)
    clean = scale * torch.rand(batch, generator=g, dtype=torch.float64) ** 2
    err = ((pred - label) ** 2).sum(-1).mean(-1)
    got = sequence_loss(pred, label, "label_scale_reference", floor, reference_energy=clean)
    assert torch.isclose(got, (err / (clean + floor)).mean())
    # each row's own label energy in place of its reference's: label_scale itself
    own = (label ** 2).sum(-1).mean(-1)
    assert torch.isclose(sequence_loss(pred, label, "label_scale_reference", floor, reference_energy=own),
                         sequence_loss(pred, label, "label_scale", floor))
    with pytest.raises(ValueError, match="clean label energy"):
        sequence_loss(pred, label, "label_scale_reference", floor)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 20), st.floats(0.0, 30.0), st.integers(0, 10_000))
def test_label_scale_weighting_divides_each_sequence_by_its_own_label_energy(batch, steps, scale, seed):
    from quad.distill import sequence_loss
    g, pred, label = _predictions_and_labels(batch, steps, scale, seed)
    err = ((pred - label) ** 2).sum(-1)
    assert torch.isclose(sequence_loss(pred, label), err.mean())
    weighted = sequence_loss(pred, label, "label_scale")
    energy = (label ** 2).sum(-1).mean(-1) + 1.0
    assert torch.isclose(weighted, (err.mean(-1) / energy).mean())
    # a sequence with large labels weighs less than the same error on a sequence with small labels
    if batch >= 2 and scale > 1.0:
        small = label.clone()
        small[0] = 0.0
        p0 = pred.clone()
        p0[0] = pred[1] - label[1]            # row 0 gets row 1's error pattern against zero labels
        assert torch.isclose(sequence_loss(p0[:1], small[:1]), sequence_loss(pred[1:2], label[1:2]))   # same error
        w_small, w_large = (sequence_loss(p0[:1], small[:1], "label_scale"),
                            sequence_loss(pred[1:2], label[1:2], "label_scale"))
        assert w_small >= w_large and (w_small > w_large or float((label[1] ** 2).sum(-1).mean()) < 1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 20), st.floats(0.0, 30.0), st.floats(1e-3, 1e3), st.floats(1e-2, 1e2),
       st.sampled_from(["none", "label_scale", "label_scale_clean", "label_scale_reference"]), st.integers(0, 10_000))
def test_a_row_weight_scales_each_sequences_term_after_any_weighting(batch, steps, scale, floor, w, weighting, seed):
    from quad.distill import sequence_loss
    g, pred, label = _predictions_and_labels(batch, steps, scale, seed)
    flags = torch.rand(batch, generator=g) < 0.5
    clean = scale * torch.rand(batch, generator=g, dtype=torch.float64) ** 2
    def loss(rows, row_weight=None):
        return sequence_loss(pred[rows], label[rows], weighting, floor, flags[rows], clean[rows], row_weight)
    rows = torch.arange(batch)
    # the weight as the loss of each row alone times its weight, averaged over the batch
    weights = torch.where(torch.rand(batch, generator=g) < 0.5, w, 1.0)
    want = torch.stack([weights[i] * loss(rows[i:i + 1]) for i in range(batch)]).mean()
    assert torch.isclose(loss(rows, weights), want)
    assert torch.isclose(loss(rows, torch.ones(batch)), loss(rows))     # weight 1: no change
    assert torch.isclose(loss(rows, torch.full((batch,), w)), w * loss(rows))


@settings(max_examples=40, deadline=None)
@given(st.floats(0.1, 30.0), st.floats(1e-3, 10.0), st.floats(1.0, 50.0), st.integers(0, 10_000))
def test_a_shortfall_along_the_label_costs_k_times_an_overshoot_on_flagged_rows_only(size, delta, k, seed):
    from quad.distill import sequence_loss
    g = torch.Generator().manual_seed(seed)
    label = torch.randn(1, 1, 3, generator=g, dtype=torch.float64)
    unit = label / torch.linalg.norm(label)
    label = size * unit
    side = torch.linalg.cross(unit, torch.randn(1, 1, 3, generator=g, dtype=torch.float64))
    side = side / torch.linalg.norm(side)   # perpendicular to the label
    yes, no = torch.tensor([True]), torch.tensor([False])
    short, over, across = label - delta * unit, label + delta * unit, label + delta * side
    for weighting in ("none", "label_scale"):
        scale = 1.0 if weighting == "none" else 1.0 / (size ** 2 + 1.0)
        f = lambda p, rows: float(sequence_loss(p, label, weighting, 1.0, shortfall_weight=k, shortfall_rows=rows))
        assert f(short, yes) == pytest.approx(k * delta ** 2 * scale, rel=1e-9)
        assert f(over, yes) == pytest.approx(delta ** 2 * scale, rel=1e-9)
        assert f(across, yes) == pytest.approx(delta ** 2 * scale, rel=1e-9)
        assert f(short, no) == pytest.approx(delta ** 2 * scale, rel=1e-9)
    # a batch: between the plain loss and k times it; k = 1 is the plain loss; a NaN label adds nothing
    pg, pred, lab = _predictions_and_labels(4, 6, size, seed)
    rows = torch.rand(4, generator=pg) < 0.5
    plain = sequence_loss(pred, lab)
    weighted = sequence_loss(pred, lab, shortfall_weight=k, shortfall_rows=rows)
    assert plain * (1 - 1e-9) <= weighted <= k * plain * (1 + 1e-9)
    assert torch.equal(sequence_loss(pred, lab, shortfall_weight=1.0, shortfall_rows=rows), plain)
    holed = lab.clone()
    holed[:, -1] = math.nan
    assert torch.isclose(sequence_loss(pred, holed, shortfall_weight=k, shortfall_rows=rows) * 6 / 5,
                         sequence_loss(pred[:, :-1], lab[:, :-1], shortfall_weight=k, shortfall_rows=rows))
    with pytest.raises(ValueError, match="shortfall_rows"):
        sequence_loss(pred, lab, shortfall_weight=k + 1.0)


def _mirror_pair(name):
    """A Table II reference and its mirror image, 2 s: references (2, 201, 93), start states (2, 17), the feature
    reflection (96, 96) and a_Q's (3,)."""
    from quad.ngtc import mirror_feature_matrix
    from quad.trajectories import mirrored
    traj = TRAJECTORIES[name]
    m = mirrored(traj)
    refs = _reference_tensor([traj, m], P)[:, :201]
    x0 = torch.as_tensor(np.stack([traj.initial_state(P), m.initial_state(P)]))
    return refs, x0, torch.as_tensor(mirror_feature_matrix(), dtype=torch.float32), torch.tensor([1.0, -1.0, 1.0])


@pytest.mark.parametrize("name", ["lemniscate_inf", "hor_loop"])
def test_a_mirrored_teacher_flies_the_mirror_image_as_the_teacher_flies_the_original(name):
    # "mirror:PATH" on mirrored(ref) must be PATH's flight on ref, reflected: same RMSE, features reflected by
    # mirror_feature_matrix, a_Q with y negated — step by step for 2 s, with drag, for a trained (asymmetric) Q
    from quad.distill import _controller
    refs, x0, M, flip = _mirror_pair(name)
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    path = "models/ngtc_distill_F_it1800.pt"
    v, a, r = fly(_controller(path, P), refs, x0, plant)
    vm, am, rm = fly(_controller("mirror:" + path, P), refs[[1, 0]], x0[[1, 0]], plant)
    assert abs(float(rm[0] - r[0])) < 1e-9 and abs(float(rm[1] - r[1])) < 1e-9
    assert torch.allclose(vm[0], v[0] @ M.T, atol=1e-4) and torch.allclose(am[0], a[0] * flip, atol=1e-4)
    # and the learnt Q is not symmetric itself: on the mirror image the plain teacher's a_Q differs
    assert float((a[1] - a[0] * flip).abs().max()) > 0.1


@pytest.mark.parametrize("name, tau", [("hor_loop_inf", 0.0), ("lemniscate", 0.0), ("lemniscate_inf", 0.05)])
def test_a_symmetrised_q_flies_a_reference_and_its_mirror_image_as_reflections_of_each_other(name, tau):
    # ½ (Q + mirror(Q)) is mirror-equivariant by construction, for any Q: here the asymmetric trained F (whose plain
    # wiring is not, test_a_mirrored_teacher_…), 2 s with drag, step by step; its bound is Q's. With a low-pass on
    # the surprise (one pole on all 17 components, which commutes with the reflection) it stays so
    refs, x0, M, flip = _mirror_pair(name)
    q, meta = load_q("models/ngtc_distill_F_it1800.pt")
    ctrl = NGTCController(q.to(torch.float64), P, float(meta["output_scale"]), symmetric=True,
                          surprise_time_constant=tau)
    assert ctrl.lipschitz_bound == pytest.approx(NGTCController(q, P, float(meta["output_scale"])).lipschitz_bound)
    v, a, r = fly(ctrl, refs, x0, QuadDynamics(P, drag=True, motor_lag=True))
    assert abs(float(r[0] - r[1])) < 1e-9
    assert torch.allclose(v[1], v[0] @ M.T, atol=1e-4) and torch.allclose(a[1], a[0] * flip, atol=1e-4)
    assert float(a.abs().max()) > 0.1   # Q acts


@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_a_symmetric_student_is_saved_as_such_and_loads_symmetric_deployed_as_trained(tmp_path, capsys, tau):
    # the wiring is in the checkpoint: quad.ngtc.load_ngtc (the harness's loader) builds the symmetrised Q (behind
    # the surprise's low-pass when trained with one), whose single-instance compiled controller gives the batched
    # torch controller's commands; the file certifies
    from quad.distill import DistillConfig, distill
    from quad.ngtc import checkpoint_wiring, load_ngtc, ngtc_reference
    from verify.certify import main as certify_main
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_distill_F_it1800.pt", "mirror:models/ngtc_distill_F_it1800.pt"],
                        references=2, validation=1, infeasible_fraction=0.0, iterations=1, batch=2, dagger_every=0,
                        validate_every=1, checkpoint_every=1, log_every=1, gamma=3.0, symmetric=True,
                        surprise_time_constant=tau, init_from="models/ngtc_distill_F_it1800.pt",
                        checkpoint_dir=str(tmp_path / "run"))
    distill(cfg, P, progress=False, say=lambda s: None)
    path = str(tmp_path / "run" / "best.pt")
    q, meta = load_q(path)
    assert checkpoint_wiring(meta)[2:] == (True, tau)
    deployed = load_ngtc(path, P)
    assert deployed.ctrl.symmetric and deployed.ctrl.surprise_time_constant == tau
    assert isinstance(deployed.ctrl.operator, youla.LowPassInputOperator) == (tau > 0)
    traj = TRAJECTORIES["hor_loop_inf"]
    batched = NGTCController(q.to(torch.float64), P, *checkpoint_wiring(meta))
    step, st = batched.youla.step_fn(torch.float64), batched.youla.initial_state(1, torch.float64)
    dyn, x = QuadDynamics(P), traj.initial_state(P)
    deployed.reset()
    for k in range(60):
        t = k * P.dt
        u = deployed.control(x, t, traj)
        with torch.no_grad():
            st, ub = step(st, torch.as_tensor(x)[None], torch.as_tensor(ngtc_reference(traj, np.array(t)))[None])
        assert np.allclose(u, ub[0].numpy(), atol=1e-9)
        x = dyn.step_numpy(x, u)
    assert certify_main([path]) == 0


def _short(name, seconds):
    from dataclasses import replace
    return replace(TRAJECTORIES[name], duration=seconds)


def test_nmpc_labels_make_dfbc_fly_the_nmpcs_own_path_and_relabelling_its_states_gives_them_back():
    """The NMPC teacher's label is the a_Q with which DFBC asks for the NMPC's thrust. Replayed as a feed-forward
    (DFBC on the evaluation plant, its own feedback closing the loop), it must fly the NMPC's path — which cuts
    inside the infeasible loop, where plain DFBC chases the reference: a sign, frame or drag error in the label
    would not. Querying a fresh NMPC along the NMPC's own states (the DAgger path) gives back the same labels."""
    from quad.distill import fly_nmpc, nmpc_labels
    from quad.feedforward import fly_feedforward
    from quad.nmpc import NMPC
    traj = _short("ver_loop_inf", 4.0)
    refs = _reference_tensor([traj], P).double()
    x0 = torch.as_tensor(traj.initial_state(P))[None]
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    ctrl = NGTCController(make_q(0, 1.0, torch.float64), P, 0.0)
    v, a, rmse = fly_nmpc([traj], refs, x0, plant, ctrl, P)
    steps = refs.shape[1] - 1
    assert v.shape == (1, steps, 96) and a.shape == (1, steps, 3) and torch.isfinite(v).all()
    nmpc, x, nmpc_path = NMPC(P), traj.initial_state(P), [traj.initial_state(P)]
    for t in range(steps):
        x = plant.step_numpy(x, nmpc.control(x, t * P.dt, traj))
        nmpc_path.append(x)
    nmpc_path = np.array(nmpc_path)   # (steps + 1, 17): the full state the labels are computed at
    replay = fly_feedforward(traj, a[0].double().numpy(), P)["p"]
    dfbc = fly_feedforward(traj, np.zeros((steps, 3)), P)["p"]
    off_replay = np.linalg.norm(replay - nmpc_path[:, :3], axis=1).max()
    off_dfbc = np.linalg.norm(dfbc - nmpc_path[:, :3], axis=1).max()
    assert off_replay < 0.5 * off_dfbc, (off_replay, off_dfbc)   # measured 0.47 m against 1.27 m
    again = nmpc_labels(torch.as_tensor(nmpc_path[None, :steps]), refs, P, [traj])
    assert torch.allclose(again, a, atol=1e-4)


def test_a_distillation_with_the_nmpc_teacher_labels_its_clean_flights_and_the_disturbed_ones_by_a_q(tmp_path):
    from quad.distill import DistillConfig, distill
    said = []
    cfg = DistillConfig(duration=4.0, teachers=["zero", "nmpc"], init_from="models/ngtc_apg.pt", references=4,
                        validation=1, infeasible_fraction=1.0, margin=1.0, iterations=2, batch=2, dagger_every=1,
                        validate_every=2, checkpoint_every=2, log_every=1, gamma=1.0, checkpoint_dir=str(tmp_path / "run"))
    trainer, history = distill(cfg, P, progress=False, say=said.append)
    report = trainer.metadata["teachers"]
    assert [r["teacher"] for r in report] == ["zero", "nmpc"]
    # four loops beyond the rotor limit: in 4 s DFBC alone falls behind (measured 1.28 m mean), the NMPC cuts inside (0.47)
    assert report[1]["labels_infeasible"] >= 1 and report[1]["rmse_infeasible"] < 0.5 * report[0]["rmse_infeasible"]
    # 4 references, a clean and a disturbed flight each, then one DAgger round (the NMPC relabels its clean rows)
    assert any(s.startswith("DAgger at iteration 1") and s.endswith("16 sequences") for s in said), said
    assert all(np.isfinite(h["loss"]) for h in history if "loss" in h)


def test_without_nmpc_dagger_the_nmpc_never_relabels_and_with_nmpc_rows_infeasible_it_labels_every_loop_beyond_the_limit(
        tmp_path, monkeypatch):
    import re

    import quad.distill as distill_module
    from quad.distill import DistillConfig, distill
    queried = []
    real = distill_module.nmpc_labels

    def spy(X, refs, params, trajs=None, U=None):
        queried.append(U is None)   # U None: an NMPC queried along given states (the DAgger relabelling)
        return real(X, refs, params, trajs, U)

    monkeypatch.setattr(distill_module, "nmpc_labels", spy)
    said = []
    # two feasible references, two beyond the rotor limit; margin 0.5: the NMPC would have to halve DFBC's RMSE
    cfg = DistillConfig(duration=SHORT_S, teachers=["zero", "nmpc"], init_from="models/ngtc_apg.pt", references=4, validation=1,
                        infeasible_fraction=0.5, margin=0.5, iterations=2, batch=4, dagger_every=1, validate_every=2,
                        checkpoint_every=2, log_every=1, gamma=1.0, nmpc_dagger=False, nmpc_rows="infeasible",
                        checkpoint_dir=str(tmp_path / "run"))
    trainer, history = distill(cfg, P, progress=False, say=said.append)
    zero, nmpc = trainer.metadata["teachers"]
    assert nmpc["labels_infeasible"] == 2 and zero["labels_infeasible"] == 0   # every loop beyond the limit
    assert nmpc["labels_feasible"] == 0 and zero["labels_feasible"] == 2
    assert queried == [False], queried   # its own flight's labels only, never a relabelling
    line = next(s for s in said if s.startswith("DAgger at iteration 1"))
    # the round adds 4 clean and 4 disturbed rows; the NMPC's two clean rows are the unlabelled ones
    kept = float(re.search(r"\((\d+) % of the new steps labelled\)", line).group(1))
    assert kept == 75, line
    assert all(np.isfinite(h["loss"]) for h in history if "loss" in h)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 4), st.integers(2, 9), st.integers(0, 10 ** 6), st.sampled_from(["none", "label_scale"]),
       st.floats(0.1, 10.0))
def test_steps_without_a_label_add_nothing_to_the_error_or_the_label_energy(batch, steps, seed, weighting, floor):
    from quad.distill import sequence_loss
    g = torch.Generator().manual_seed(seed)
    pred, label = torch.randn(batch, steps, 3, generator=g), 3 * torch.randn(batch, steps, 3, generator=g)
    cut = torch.rand(batch, steps, generator=g) < 0.4
    cut[:, 0] = False   # at least one labelled step per row
    marked = label.clone()
    marked[cut] = math.nan
    loss = sequence_loss(pred, marked, weighting, floor)
    # what the predictions do at an unlabelled step does not matter
    wild = torch.where(cut[..., None], 1e3 * torch.randn(batch, steps, 3, generator=g), pred)
    assert torch.isfinite(loss) and torch.allclose(sequence_loss(wild, marked, weighting, floor), loss)
    # by hand: the squared error over the labelled steps, over the labelled label energy + floor, mean over B·T
    err = ((pred - label) ** 2).sum(-1) * ~cut
    if weighting == "label_scale":
        energy = ((label ** 2).sum(-1) * ~cut).sum(-1, keepdim=True) / (~cut).sum(-1, keepdim=True)
        err = err / (energy + floor)
    assert torch.allclose(loss, err.mean(), rtol=1e-5)
    # the gradient at an unlabelled step is zero, not NaN
    p = pred.clone().requires_grad_(True)
    sequence_loss(p, marked, weighting, floor).backward()
    assert torch.isfinite(p.grad).all() and (p.grad[cut] == 0).all()


def test_a_dagger_cutoff_leaves_the_lost_part_of_a_relabelled_flight_without_labels(tmp_path):
    import re
    from quad.distill import DistillConfig, distill
    said = []
    # 1 mm: every relabelled flight is cut within its first steps (the loss over what is left stays finite)
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt"], references=2, validation=1, infeasible_fraction=0.5,
                        iterations=2, batch=8, dagger_every=1, validate_every=2, checkpoint_every=2, log_every=1,
                        gamma=1.0, dagger_cutoff_m=1e-3, checkpoint_dir=str(tmp_path / "run"))
    _, history = distill(cfg, P, progress=False, say=said.append)
    assert all(np.isfinite(h["loss"]) for h in history if "loss" in h)
    line = next(s for s in said if s.startswith("DAgger at iteration 1"))
    assert int(re.search(r"\((\d+) % of the new steps labelled\)", line).group(1)) < 10, line
    with pytest.raises(ValueError, match="dagger_cutoff_m"):
        load_distill_config({"method": "distill", "teachers": ["models/ngtc_apg.pt"], "dagger_cutoff_m": -1.0})


def _spy_on_labels(monkeypatch) -> list:
    """The (labels, disturbed) of every batch of rows a distillation adds to its data, in order."""
    import quad.distill as distill_module
    added = []
    real_add = distill_module._Data.add

    def spy(self, v, a, disturbed):
        added.append((a.clone(), disturbed))
        return real_add(self, v, a, disturbed)

    monkeypatch.setattr(distill_module._Data, "add", spy)
    return added


def test_an_infeasible_teacher_labels_every_reference_beyond_the_rotor_limit_clean_and_disturbed(tmp_path, monkeypatch):
    # teacher 0 wins every reference by the choice (margin 0.01: another would have to fly 100× better); the
    # forced teacher (zero: its labels are exactly 0) takes every loop beyond the limit, on both flights, and
    # no feasible one
    from quad.distill import DistillConfig, distill
    from quad.train import _draw_references, beyond_rotor_limit
    added = _spy_on_labels(monkeypatch)
    cfg = DistillConfig(duration=SHORT_S, teachers=["models/ngtc_apg.pt", "zero"], init_from="models/ngtc_apg.pt", references=4,
                        validation=1, infeasible_fraction=0.5, margin=0.01, iterations=1, batch=2, dagger_every=0,
                        validate_every=1, checkpoint_every=1, log_every=1, gamma=1.0, infeasible_teacher="zero",
                        checkpoint_dir=str(tmp_path / "run"))
    trainer, _ = distill(cfg, P, progress=False, say=lambda s: None)
    apg, zero = trainer.metadata["teachers"]
    assert (zero["labels_infeasible"], zero["labels_feasible"]) == (2, 0)
    assert (apg["labels_infeasible"], apg["labels_feasible"]) == (0, 2)
    hard = torch.tensor(beyond_rotor_limit(_draw_references(cfg.train_config(), P, 4, offset=0), P))
    assert [d for _, d in added] == [False, True] and int(hard.sum()) == 2
    for a, _ in added:   # clean, then disturbed: zero labels exactly on the loops beyond the limit
        per_row = a.abs().amax(dim=(1, 2))
        assert torch.all(per_row[hard] == 0) and torch.all(per_row[~hard] > 0), per_row


@pytest.mark.parametrize("eight_teacher", ["models/ngtc_apg.pt", "nmpc", "choice"])
def test_an_eight_teacher_labels_exactly_the_figure_eights_beyond_the_limit_and_the_nmpc_their_clean_flights_only(
        tmp_path, monkeypatch, eight_teacher):
    """``eight_teacher`` beside a forced ``infeasible_teacher`` (DFBC alone, "zero": its labels are exactly 0): beyond
    the rotor limit the eights get the eight teacher's labels and the circles zero; within the limit (a feasible
    eight among them) the choice keeps the APG Q. A Q teacher labels the eights' disturbed flights too; the NMPC,
    which has no disturbance estimate, only their clean ones (the disturbed stay with the forced teacher). With
    "choice" the eights keep the per-reference choice, here the APG Q (margin 0.01), on both flights."""
    from quad.distill import DistillConfig, distill
    from quad.train import _draw_references, beyond_rotor_limit
    from quad.trajectories import is_figure_eight
    added = _spy_on_labels(monkeypatch)
    teachers = ["models/ngtc_apg.pt", "zero"] + (["nmpc"] if eight_teacher == "nmpc" else [])
    cfg = DistillConfig(duration=SHORT_S, teachers=teachers, init_from="models/ngtc_apg.pt", references=8,
                        validation=1, infeasible_fraction=0.5, margin=0.01, iterations=1, batch=2, dagger_every=0,
                        validate_every=1, checkpoint_every=1, log_every=1, gamma=1.0, infeasible_teacher="zero",
                        eight_teacher=eight_teacher, checkpoint_dir=str(tmp_path / "run"))
    trajs = _draw_references(cfg.train_config(), P, 8, offset=0)
    hard = torch.tensor(beyond_rotor_limit(trajs, P))
    eight = torch.tensor([is_figure_eight(t) for t in trajs])
    assert int((hard & eight).sum()) >= 1 and int((hard & ~eight).sum()) >= 1 and int((~hard & eight).sum()) >= 1
    distill(cfg, P, progress=False, say=lambda s: None)
    (clean, c), (disturbed, d) = added
    assert (c, d) == (False, True)
    for a, eights_labelled in ((clean, True), (disturbed, eight_teacher != "nmpc")):
        per_row = a.abs().amax(dim=(1, 2))
        assert torch.all(per_row[hard & ~eight] == 0) and torch.all(per_row[~hard] > 0), per_row
        assert torch.all((per_row[hard & eight] > 0) == eights_labelled), per_row


def test_an_eight_teacher_outside_the_teachers_or_beside_a_fallback_is_refused():
    from quad.distill import load_distill_config
    base = dict(teachers=["models/ngtc_apg.pt", "zero", "copy"], init_from="models/ngtc_apg.pt",
                infeasible_teacher="zero")
    assert load_distill_config({**base, "eight_teacher": "models/ngtc_apg.pt"}).eight_teacher == "models/ngtc_apg.pt"
    assert load_distill_config({**base, "eight_teacher": "choice"}).eight_teacher == "choice"
    for bad in (dict(eight_teacher="nmpc"), dict(eight_teacher="models/ngtc.pt"), dict(eight_teacher="copy"),
                dict(eight_teacher="choice", infeasible_teacher=""),   # nothing forced: the choice is everywhere
                dict(eight_teacher="models/ngtc_apg.pt", infeasible_fallback="models/ngtc_apg.pt")):
        with pytest.raises(ValueError, match="eight_teacher"):
            load_distill_config({**base, **bad})


@pytest.mark.parametrize("margin", [0.3, 0.01])
def test_an_infeasible_fallback_labels_exactly_the_references_beyond_the_limit_where_it_beats_the_forced_teacher(
        tmp_path, monkeypatch, margin):
    """``infeasible_fallback`` beside a forced ``infeasible_teacher``: beyond the rotor limit the fallback labels (clean
    and disturbed flights) exactly the references whose clean RMSE (flown here independently) is below margin ×
    the forced teacher's; the forced teacher keeps the others; within the limit the fallback labels nothing. Here DFBC
    alone ("zero", a_Q = 0) is teacher 0 and forced, the APG Q the fallback, so a label's rows are zero exactly
    where the fallback did not take them (the shipped recipe's case is the other way round, the same code)."""
    from quad.distill import DistillConfig, _controller, distill, fly
    from quad.train import _draw_references, _reference_tensor, beyond_rotor_limit
    added = _spy_on_labels(monkeypatch)
    cfg = DistillConfig(duration=SHORT_S, teachers=["zero", "models/ngtc_apg.pt"], init_from="models/ngtc_apg.pt",
                        references=8, validation=1, infeasible_fraction=0.5, margin=margin, iterations=1, batch=2,
                        dagger_every=0, validate_every=1, checkpoint_every=1, log_every=1, gamma=1.0,
                        infeasible_teacher="zero", infeasible_fallback="models/ngtc_apg.pt",
                        checkpoint_dir=str(tmp_path / "run"))
    trajs = _draw_references(cfg.train_config(), P, 8, offset=0)
    hard = torch.tensor(beyond_rotor_limit(trajs, P))
    refs = _reference_tensor(trajs, P).to(torch.float64)
    x0 = torch.as_tensor(np.stack([t.initial_state(P) for t in trajs]))
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    r_zero, r_apg = (fly(_controller(t, P), refs, x0, plant)[2] for t in cfg.teachers)
    expected = hard & (r_apg < margin * r_zero)
    if margin == 0.3:
        assert expected.any() and (hard & ~expected).any(), (r_apg / r_zero, hard)   # both cases occur in this draw
    else:
        assert not expected.any()
    trainer, _ = distill(cfg, P, progress=False, say=lambda s: None)
    zero, apg = trainer.metadata["teachers"]
    assert (apg["labels_infeasible"], apg["labels_feasible"]) == (int(expected.sum()), 0)
    assert zero["labels_infeasible"] == int((hard & ~expected).sum()) and zero["labels_feasible"] == int((~hard).sum())
    assert [d for _, d in added] == [False, True]
    for a, _ in added:   # clean, then disturbed: exactly the fallback's rows carry a non-zero a_Q
        per_row = a.abs().amax(dim=(1, 2))
        assert torch.equal(per_row > 0, expected), per_row


def test_under_torchrun_each_process_distils_its_shard_and_together_they_hold_the_one_process_data(tmp_path):
    """Two processes split the references: each flies every second one, with the disturbances the one-process run
    draws for it, and the validation score and the teacher report are over both shards (a step of 10⁻¹² leaves
    the student where it started, so one process must score it the same)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from quad.distill import DistillConfig, _teacher_cache_file, distill
    root = Path(__file__).resolve().parent.parent
    cache = tmp_path / "cache"
    raw = {"method": "distill", "duration": SHORT_S, "teachers": ["models/ngtc_apg.pt", "zero"],
           "init_from": "models/ngtc_apg.pt", "references": 4, "validation": 3, "infeasible_fraction": 0.5,
           "iterations": 1, "batch": 2, "dagger_every": 0, "validate_every": 1, "checkpoint_every": 1, "log_every": 1,
           "gamma": 1.0, "lr": 1e-12, "teacher_cache": str(cache), "checkpoint_dir": str(tmp_path / "two")}
    (tmp_path / "d.json").write_text(json.dumps(raw))
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "quad.train", "--config", str(tmp_path / "d.json")], capture_output=True, text=True,
                          env=env, cwd=root, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.count("distilled to iteration 1") == 1 and proc.stderr.count("teachers flown") == 1
    cfg = DistillConfig(**{**{k: v for k, v in raw.items() if k != "method"}, "checkpoint_dir": str(tmp_path / "one")})
    shards = [_teacher_cache_file(cfg, P, (r, 2)) for r in range(2)]
    assert sorted(cache.glob("*.pt")) == sorted(shards)
    one, _ = distill(cfg, P, progress=False, say=lambda s: None)
    flown = torch.load(_teacher_cache_file(cfg, P), weights_only=True)
    for r, part in enumerate(torch.load(p, weights_only=True) for p in shards):
        assert part["clean_v"].shape[0] == 2
        assert torch.equal(part["choice"], flown["choice"][r::2])
        for key in ("rmse", "clean_a", "disturbed_v", "disturbed_a"):   # flown apart, so equal to rounding
            rows = flown[key][:, r::2] if key == "rmse" else flown[key][r::2]
            assert torch.allclose(part[key], rows, rtol=1e-6, atol=1e-9), key
    ck_two = torch.load(tmp_path / "two" / "latest.pt", weights_only=True)
    ck_one = torch.load(tmp_path / "one" / "latest.pt", weights_only=True)
    val_two = ck_two["history"][-1]["validation"]
    assert val_two == pytest.approx(one.best_validation, rel=1e-9)
    report_two, report_one = ck_two["metadata"]["teachers"], ck_one["metadata"]["teachers"]
    assert [(t["labels_feasible"], t["labels_infeasible"]) for t in report_two] == \
        [(t["labels_feasible"], t["labels_infeasible"]) for t in report_one]
    assert sum(t["labels_feasible"] + t["labels_infeasible"] for t in report_two) == 4
    for a, b in zip(report_two, report_one):
        assert a["rmse_feasible"] == pytest.approx(b["rmse_feasible"], rel=1e-9)
        assert a["rmse_infeasible"] == pytest.approx(b["rmse_infeasible"], rel=1e-9)


def test_a_draw_smaller_than_the_process_count_is_refused_in_one_line(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    raw = {"method": "distill", "duration": SHORT_S, "teachers": ["models/ngtc_apg.pt"], "init_from": "models/ngtc_apg.pt",
           "references": 1, "validation": 2, "infeasible_fraction": 0.0, "iterations": 1, "batch": 2, "gamma": 1.0,
           "checkpoint_dir": str(tmp_path / "ck")}
    (tmp_path / "d.json").write_text(json.dumps(raw))
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "quad.train", "--config", str(tmp_path / "d.json")], capture_output=True, text=True,
                          env=env, cwd=root, timeout=300)
    assert proc.returncode != 0
    # each process that gets there before torchrun stops the others on the first exit says its line and exits 2
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert 1 <= len(errors) <= 2 and all("2 processes need at least 2 training references (the config gives 1)" in e
                                         for e in errors)
    assert "exitcode  : 2" in proc.stderr and "ChildFailedError" in proc.stderr   # torchrun's own report of the exit
    ours = [line for line in proc.stderr.splitlines() if line.strip().startswith("File ")
            and any(f"{os.sep}{package}{os.sep}" in line for package in ("quad", "youla", "ren"))]
    assert ours == [], ours   # no traceback from the package: the only one is torchrun's
    assert not (tmp_path / "ck").exists()
