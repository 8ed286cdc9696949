"""``python -m verify.certify``: verdicts, JSON fields, exit codes, and every kind of bad input."""
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, event, given, settings, strategies as st

import ren
from contraction.lmi import as_matrices, check_certificate
from verify.certify import main

ROOT = Path(__file__).resolve().parents[1]


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _lin_npz(path, A):
    n = A.shape[0]
    z = lambda r, c: np.zeros((r, c))  # noqa: E731
    np.savez(path, A=A, B1=z(n, 0), B2=np.ones((n, 1)), C1=z(0, n), D11=z(0, 0), D12=z(0, 1), C2=np.ones((1, n)),
             D21=z(1, 0), D22=z(1, 1))
    return path


@pytest.mark.parametrize("make", [
    lambda: ren.ContractingREN(3, 4, 8, 2, alpha_bar=0.9, seed=0),
    lambda: ren.LipschitzREN(3, 4, 8, 2, gamma=2.0, seed=0),
    lambda: ren.GeneralREN(3, 4, 8, 2, Q=-np.eye(2), S=0.1 * np.ones((3, 2)), R=np.eye(3), seed=0),
    lambda: ren.PassiveREN(2, 4, 8, 2, rho=0.5, nu=0.1, seed=0),
])
def test_each_ren_type_is_certified(tmp_path, capsys, make):
    model = make()
    ren.save(model, tmp_path / "m.pt")
    code, out, err = _run(capsys, tmp_path / "m.pt", "--json", tmp_path / "r.json")
    assert code == 0, err
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["verdict"] == "certified" and rep["contracting"] is True
    # the rate is the sharpest the file's own (P, Λ) proves: at most the prescribed ᾱ, with β from that P
    closed = rep["checks"][0]["sharpest_rate"]
    assert closed["prescribed"] == model.alpha_bar and rep["contraction_rate"] == closed["alpha_bar"] <= model.alpha_bar
    assert closed["contraction"]["verified"] and closed["contraction"]["lambda_min"] > closed["contraction"]["tau"]
    P = model.certificate().P
    ev = np.linalg.eigvalsh(P)
    assert rep["certified_bound"]["beta"] == pytest.approx(np.sqrt(ev[-1] / ev[0]), rel=1e-12)
    assert rep["certified_bound"]["alpha"] == rep["contraction_rate"]
    assert rep["lipschitz_bound"] == (2.0 if model.kind == "lipschitz" else None)
    assert rep["margin"]["contraction_lambda_min"] > rep["margin"]["rounding_bound"] > 0
    assert rep["sizes"] == {"input_dim": model.input_dim, "state_dim": model.state_dim,
                            "hidden_dim": model.hidden_dim, "output_dim": model.output_dim}
    assert len(rep["sha256"]) == 64 and rep["solver"]
    assert "VERDICT: CERTIFIED" in out


def test_sdp_and_empirical_sections(tmp_path, capsys):
    model = ren.LipschitzREN(3, 4, 8, 2, gamma=2.0, seed=1)
    ren.save(model, tmp_path / "m.pt")
    code, _, err = _run(capsys, tmp_path / "m.pt", "--sdp", "--empirical", "--pairs", "200", "--horizon", "30",
                        "--json", tmp_path / "r.json")
    assert code == 0, err
    rep = json.loads((tmp_path / "r.json").read_text())
    emp = rep["empirical"]
    assert set(emp) >= {"alpha", "beta", "pairs", "confidence"} and emp["pairs"] == 200
    assert emp["alpha"] <= rep["contraction_rate"] + 1e-9 and emp["contradictions"] == []
    # 2n more pairs along the certifying metric's eigenvectors; neither set may exceed the bound, and some of
    # its share must be reached (a share of 0 would mean the pairs measured nothing)
    assert emp["directed_pairs"] == 2 * 4
    assert 0.01 < emp["bound_share"]["sampled"] <= 1.0 and 0.01 < emp["bound_share"]["directed"] <= 1.0
    assert emp["adversarial"]["pairs"] == 4 and emp["adversarial"]["horizon"] == 30
    assert 0.01 < emp["adversarial"]["share"] <= 1.0
    # the reported bound is one certificate's (α, β) — the one with the lowest rate —, never a rate
    # from one certificate with the β of another (the empirical contradiction test uses this pair)
    rates = [c["sharpest_rate"] for c in rep["checks"] if "sharpest_rate" in c]
    assert len(rates) == 2 and rates[1]["alpha_bar"] < rates[0]["alpha_bar"] < 1.0  # SDP beats the closed form here
    best = min(rates, key=lambda r: r["alpha_bar"])
    assert rep["certified_bound"]["alpha"] == best["alpha_bar"] == rep["contraction_rate"]
    assert rep["certified_bound"]["beta"] == best["beta"] == emp["beta"] != rates[0]["beta"]
    assert rep["lipschitz_bound"] <= 2.0  # the SDP may only tighten the prescribed γ
    assert any(c["check"].startswith("SDP") for c in rep["checks"])
    bisection = next(c for c in rep["checks"] if c["check"].startswith("SDP contraction search"))
    probes = bisection["probes"]
    # the bracket starts at the lower end no certificate beats (not 0): ᾱ = 1, then halvings of [floor, 1] to 10⁻³
    floor = bisection["bracket_floor"]
    assert floor == rep["limits"]["rate_lower"] > 0.3
    assert len(probes) == bisection["bisection_probes"] == 1 + int(np.ceil(np.log2((1 - floor) / 1e-3))) < 11
    assert all(p["alpha_bar"] > floor for p in probes)
    assert bisection["alpha_bar"] == min(p["alpha_bar"] for p in probes if p["verified"])
    assert err == ""   # the progress bar is for a terminal: none in a captured stream


@pytest.mark.parametrize("gamma, within", [(1e-4, 1.01), (3e-5, 1.1)])
def test_a_gamma_too_small_to_check_in_float64_is_replaced_by_the_smallest_one_its_certificate_proves(
        tmp_path, capsys, gamma, within):
    model = ren.LipschitzREN(4, 8, 16, 2, gamma=gamma, seed=0)
    ren.save(model, tmp_path / "m.pt")
    code, out, err = _run(capsys, tmp_path / "m.pt", "--json", tmp_path / "r.json")
    assert code == 0, err
    rep = json.loads((tmp_path / "r.json").read_text())
    closed = rep["checks"][0]
    assert not closed["lipschitz"]["verified"]   # the prescribed γ: its margin drowns in the rounding bound
    proved = closed["gamma_proved"]["gamma"]
    assert rep["lipschitz_bound"] == proved and gamma < proved <= within * gamma
    assert "not verifiable in float64" in " ".join(rep["notes"]) and "at γ = " in out
    # an independent re-check of the claim, and a search for inputs that would refute it
    cert = model.certificate()
    E = model.explicit(torch.float64).detach()
    assert check_certificate(as_matrices(E), cert.P, cert.multiplier, cert.alpha_bar, gamma=proved).verified
    u0 = torch.randn(16, 20, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    du = (1e-3 * torch.randn(16, 20, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1)))
    du.requires_grad_(True)
    opt = torch.optim.Adam([du], lr=1e-4)
    worst = 0.0
    for _ in range(30):
        y1, _ = E.rollout(None, u0)
        y2, _ = E.rollout(None, u0 + du)
        ratio = torch.linalg.norm((y2 - y1).flatten(1), dim=1) / torch.linalg.norm(du.flatten(1), dim=1)
        worst = max(worst, float(ratio.max().detach()))
        opt.zero_grad()
        (-ratio.sum()).backward()
        opt.step()
    assert 0.9 * gamma < worst <= proved, (worst, proved)   # the ascent gets within 1 % of γ: a claim below it fails


def test_a_ren_whose_own_certificate_drowns_in_rounding_is_not_certified_without_the_search_and_is_with_it(
        tmp_path, capsys):
    """γ = 10⁻⁸: the construction's contraction LMI has a margin far below its rounding bound, so the closed form
    proves nothing — the verdict must say so, and say why and what to do, not blame ``--margin``. The model is
    contracting and 10⁻⁸-Lipschitz all the same, which ``--sdp`` (balanced coordinates) proves."""
    model = ren.LipschitzREN(4, 8, 16, 3, gamma=1e-8, seed=0, dtype=torch.float64)
    ren.save(model, tmp_path / "m.pt")
    code, out, err = _run(capsys, tmp_path / "m.pt", "--json", tmp_path / "r.json")
    rep = json.loads((tmp_path / "r.json").read_text())
    notes = " ".join(rep["notes"])
    assert code == 1 and not rep["checks"][0]["contraction"]["verified"] and rep["lipschitz_bound"] is None
    assert "does not verify in float64" in notes and "γ = 1 and scale its output" in notes and "--sdp" in notes
    assert "--margin" not in notes
    code, out, err = _run(capsys, tmp_path / "m.pt", "--sdp", "--json", tmp_path / "s.json")
    rep = json.loads((tmp_path / "s.json").read_text())
    assert code == 0, out + err
    assert 0 < rep["lipschitz_bound"] <= 1.01e-8 and rep["contraction_rate"] < 1.0


def test_checkpoint_containing_a_ren_is_certified(tmp_path, capsys):
    model = ren.ContractingREN(3, 4, 8, 2, seed=0)
    from ren.io import payload
    torch.save({"controller": "ngtc", "step": 10, "modules": {"q_operator": payload(model)}}, tmp_path / "ck.pt")
    code, out, _ = _run(capsys, tmp_path / "ck.pt")
    assert code == 0 and "modules.q_operator" in out


def test_stable_linear_npz_is_certified_and_unstable_is_not(tmp_path, capsys):
    code, _, _ = _run(capsys, _lin_npz(tmp_path / "s.npz", np.array([[0.5, 1.0], [0.0, 0.7]])), "--json", tmp_path / "s.json")
    assert code == 0
    rep = json.loads((tmp_path / "s.json").read_text())
    assert 0.7 <= rep["contraction_rate"] <= 0.71 and rep["lipschitz_bound"] is not None
    # no certificate of a linear model beats its spectral radius, nor its H∞ norm: the lower ends are those
    assert rep["limits"]["rate_lower"] == pytest.approx(0.7, abs=1e-12)
    assert rep["limits"]["rate_lower"] <= rep["contraction_rate"]
    assert rep["limits"]["gain_lower"] <= rep["lipschitz_bound"]
    code, _, _ = _run(capsys, _lin_npz(tmp_path / "u.npz", np.array([[1.02, 0.0], [0.0, 0.3]])), "--json", tmp_path / "u.json")
    assert code == 1
    rep = json.loads((tmp_path / "u.json").read_text())
    assert rep["verdict"] == "not certified" and rep["contraction_rate"] is None and rep["lipschitz_bound"] is None


def test_a_contracting_model_in_badly_scaled_units_is_certified_with_its_rate_gain_and_transient(tmp_path, capsys):
    """A Jordan block with a 10⁴ off-diagonal: the solver fails on it as given; the command solves it in
    balanced coordinates, checks it there (an exact change of coordinates) and reports, in the file's own
    coordinates, ᾱ near ρ = 0.9, γ at the DC gain 10⁶ + 20, and a decay bound whose β shows the transient
    growth the Euclidean norm of the file's state really has (|A¹⁰| ≈ 3.9·10⁴)."""
    A = np.array([[0.9, 1e4], [0.0, 0.9]])
    code, out, _ = _run(capsys, _lin_npz(tmp_path / "j.npz", A), "--json", tmp_path / "j.json")
    assert code == 0, out
    rep = json.loads((tmp_path / "j.json").read_text())
    assert 0.9 <= rep["contraction_rate"] <= 0.91
    assert 1e6 + 20 <= rep["lipschitz_bound"] <= 1.01 * (1e6 + 20)
    assert rep["certified_bound"]["beta"] >= np.linalg.norm(np.linalg.matrix_power(A, 10), 2) / 0.91 ** 10
    sdp = [c for c in rep["checks"] if c["check"].startswith("SDP")]
    assert len(sdp) == 2 and all(c["balanced"] and c["checked_in"].startswith("balanced") for c in sdp)
    assert "solved in balanced coordinates" in out
    # 10⁹ off the diagonal: contraction in balanced coordinates, γ = 10¹¹ + 20 with the output in other units
    code, out, _ = _run(capsys, _lin_npz(tmp_path / "w.npz", np.array([[0.9, 1e9], [0.0, 0.9]])), "--json",
                        tmp_path / "w.json")
    rep = json.loads((tmp_path / "w.json").read_text())
    assert code == 0 and 0.9 <= rep["contraction_rate"] <= 0.95
    assert 1e11 + 20 <= rep["lipschitz_bound"] <= 1.01 * (1e11 + 20)
    assert "output in the units" in out


def test_an_expanding_fixed_point_makes_the_verdict_refuted_on_a_smooth_piece_and_on_relus_kink(tmp_path, capsys):
    # A = diag(1.02, 0.3): the origin is a fixed point with spectral radius 1.02, so contraction is refuted; a stable
    # model is not, and its fixed point's ρ is at most its certified rate
    code, out, _ = _run(capsys, _lin_npz(tmp_path / "u.npz", np.array([[1.02, 0.0], [0.0, 0.3]])), "--json", tmp_path / "u.json",
                        "--empirical", "--pairs", "20", "--horizon", "50")
    rep = json.loads((tmp_path / "u.json").read_text())
    assert code == 1 and rep["contraction_refuted"] is True and rep["fixed_points"]["refuted"] is True
    # the twins grow by 1.02 per step along the first axis: no rate below 1 fits, and the report says so
    assert rep["empirical"]["alpha"] >= 1 and "no contraction seen over the horizon" in out
    assert "violates" not in out
    assert rep["fixed_points"]["max_spectral_radius"] == pytest.approx(1.02, rel=1e-12)
    assert "contracting: no, refuted" in out
    code, out, _ = _run(capsys, _lin_npz(tmp_path / "s.npz", np.array([[0.5, 1.0], [0.0, 0.7]])), "--json", tmp_path / "s.json")
    rep = json.loads((tmp_path / "s.json").read_text())
    assert code == 0 and rep["contraction_refuted"] is False
    rho = rep["fixed_points"]["max_spectral_radius"]
    assert rho == pytest.approx(0.7, rel=1e-12) and rho <= rep["contraction_rate"]
    # x⁺ = 2 relu(x): its only fixed point is the kink, with no Jacobian, but the piece x > 0 stretches the ray
    # x > 0 by 2: refuted. x⁺ = −2 relu(x) stretches no ray there: not certified, not refuted
    z = np.zeros((1, 1))
    for slope, refuted in ((2.0, True), (-2.0, False)):
        np.savez(tmp_path / "k.npz", A=z, B1=np.array([[slope]]), B2=z, C1=np.array([[1.0]]), D11=z, D12=z, C2=z,
                 D21=z, D22=z, activation=np.array("relu"))
        code, out, _ = _run(capsys, tmp_path / "k.npz", "--json", tmp_path / "k.json")
        rep = json.loads((tmp_path / "k.json").read_text())
        assert code == 1 and rep["contraction_refuted"] is refuted and rep["contracting"] is False
        if refuted:
            assert rep["fixed_points"]["max_spectral_radius"] == 2.0 and "kink" in rep["fixed_points"]["points"][0]
            assert "contracting: no, refuted: at a fixed point on relu's kink" in out and "relu's kink (1 neuron" in out
        else:
            assert "contracting: not shown" in out


def test_a_certified_rate_above_a_fixed_points_spectral_radius_is_withdrawn(tmp_path, capsys, monkeypatch):
    # the safety net: a certificate proves ρ(∂f/∂x) ≤ ᾱ at every state, so a fixed point beyond it means a bug, and
    # the verdict must be withdrawn rather than reported (the fixed-point search is replaced by one that finds one)
    import contraction.empirical as emp
    model = ren.ContractingREN(3, 4, 8, 2, alpha_bar=0.9, seed=0)
    ren.save(model, tmp_path / "m.pt")
    assert _run(capsys, tmp_path / "m.pt")[0] == 0
    real = emp.fixed_point_test

    def beyond_the_rate(*args, **kwargs):
        t = real(*args, **kwargs)
        t.points[0]["spectral_radius"] = t.max_spectral_radius = 0.99
        return t
    monkeypatch.setattr(emp, "fixed_point_test", beyond_the_rate)
    code, out, _ = _run(capsys, tmp_path / "m.pt", "--json", tmp_path / "m.json")
    rep = json.loads((tmp_path / "m.json").read_text())
    assert code == 1 and rep["verdict"] == "not certified" and "CONTRADICTION" in out


def test_perturbed_ren_npz_is_not_certified(tmp_path, capsys):
    model = ren.ContractingREN(3, 4, 8, 2, seed=0)
    ren.export_explicit(model, tmp_path / "ok.npz")
    assert _run(capsys, tmp_path / "ok.npz")[0] == 0
    data = dict(np.load(tmp_path / "ok.npz"))
    data["A"] = data["A"] + 1.2 * np.eye(4)
    np.savez(tmp_path / "bad.npz", **data)
    assert _run(capsys, tmp_path / "bad.npz")[0] == 1


def test_a_ren_behind_an_input_low_pass_is_certified_as_one_explicit_model(tmp_path, capsys):
    # the cascade filter → REN (ren.with_input_low_pass), written as explicit matrices from any tool: the SDP
    # search certifies its contraction as a whole — and with the filter's pole moved outside the unit disk the
    # same structure is refused
    model = ren.ContractingREN(3, 4, 8, 2, alpha_bar=0.95, seed=0)
    with torch.no_grad():
        C = ren.with_input_low_pass(model.explicit(torch.float64), 2, 0.9).numpy()
    np.savez(tmp_path / "c.npz", **C)
    assert _run(capsys, tmp_path / "c.npz")[0] == 0
    C["A"][4:, 4:] = 1.05 * np.eye(2)
    np.savez(tmp_path / "bad.npz", **C)
    assert _run(capsys, tmp_path / "bad.npz")[0] == 1


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch " + os.environ["NGTC_EVIL_MARKER"],))


def _bad_inputs(tmp: Path) -> dict:
    model = ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0)
    ren.save(model, tmp / "good.pt")
    data = (tmp / "good.pt").read_bytes()
    cases = {}
    cases["missing"] = tmp / "nope.pt"
    (tmp / "trunc.pt").write_bytes(data[: len(data) // 3])
    cases["truncated"] = tmp / "trunc.pt"
    (tmp / "empty.pt").write_bytes(b"")
    cases["empty"] = tmp / "empty.pt"
    (tmp / "text.txt").write_text("not a model")
    cases["text"] = tmp / "text.txt"
    torch.save({"weights": torch.zeros(3)}, tmp / "other.pt")
    cases["not a checkpoint"] = tmp / "other.pt"
    p = torch.load(tmp / "good.pt", weights_only=True)
    p["config"]["type"] = "hyperbolic"
    torch.save(p, tmp / "unknown.pt")
    cases["unknown type"] = tmp / "unknown.pt"
    p = torch.load(tmp / "good.pt", weights_only=True)
    p["direct"]["X"] = torch.zeros(2, 2)
    torch.save(p, tmp / "shape.pt")
    cases["wrong shape (pt)"] = tmp / "shape.pt"
    p = torch.load(tmp / "good.pt", weights_only=True)
    p["direct"]["B2"][0, 0] = float("inf")
    torch.save(p, tmp / "inf.pt")
    cases["inf (pt)"] = tmp / "inf.pt"
    torch.save({"format": "ngtc-ren", "x": _Evil()}, tmp / "evil.pt")
    cases["malicious pickle"] = tmp / "evil.pt"
    (tmp / "evil.pkl").write_bytes(pickle.dumps(_Evil()))
    cases["raw malicious pickle"] = tmp / "evil.pkl"
    ren.export_explicit(model, tmp / "ok.npz")
    d = dict(np.load(tmp / "ok.npz"))
    np.savez(tmp / "nan.npz", **{**d, "A": np.full_like(d["A"], np.nan)})
    cases["nan (npz)"] = tmp / "nan.npz"
    np.savez(tmp / "shape.npz", **{**d, "B1": np.zeros((3, 3))})
    cases["wrong shape (npz)"] = tmp / "shape.npz"
    np.savez(tmp / "lack.npz", **{k: v for k, v in d.items() if k != "C1"})
    cases["missing matrix (npz)"] = tmp / "lack.npz"
    np.savez(tmp / "obj.npz", **{**d, "A": np.array([_Evil()], dtype=object)})
    cases["pickled npz entry"] = tmp / "obj.npz"
    np.savez(tmp / "act.npz", **{**d, "activation": np.array("sigmoid")})
    cases["unknown activation"] = tmp / "act.npz"
    np.savez(tmp / "empty.npz", **{k: np.zeros((0,) * v.ndim) for k, v in d.items() if k != "activation"})
    cases["every matrix empty (npz)"] = tmp / "empty.npz"
    p = torch.load(tmp / "good.pt", weights_only=True)
    p["config"]["output_scale"] = 10.0
    torch.save(p, tmp / "field.pt")
    cases["a config field the reader does not know (pt)"] = tmp / "field.pt"
    np.savez(tmp / "long.npz", **{**d, "A": d["A"].astype(np.longdouble) + np.longdouble(2) ** -60})
    cases["a long double that float64 would round (npz)"] = tmp / "long.npz"
    np.savez(tmp / "int.npz", **{**d, "D22": np.full(d["D22"].shape, 2 ** 53 + 1, dtype=np.int64)})
    cases["an integer beyond 2^53 (npz)"] = tmp / "int.npz"
    p = torch.load(tmp / "good.pt", weights_only=True)
    p["config"]["type"] = ["lipschitz"]
    torch.save(p, tmp / "type.pt")
    cases["a type that is not a name (pt)"] = tmp / "type.pt"
    p = torch.load(tmp / "good.pt", weights_only=True)
    p["direct"]["B2"] = p["direct"]["B2"].double() + 2.0 ** -40          # the model is float32: rounded away
    torch.save(p, tmp / "rounded.pt")
    cases["a float64 parameter a float32 model would round (pt)"] = tmp / "rounded.pt"
    cases["directory"] = tmp
    return cases


def test_every_bad_input_gets_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("NGTC_EVIL_MARKER", str(marker))
    for name, path in _bad_inputs(tmp_path).items():
        code, out, err = _run(capsys, path)
        assert code == 2, (name, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:"), (name, err)
        assert "Traceback" not in err and out == "", name
        assert "could not check" not in err, (name, err)   # recognised as bad input, not an internal failure
    assert not marker.exists()


def test_command_line_exit_status_and_no_traceback(tmp_path):
    """The real entry point, in a subprocess."""
    model = ren.ContractingREN(2, 3, 4, 1, seed=0)
    ren.save(model, tmp_path / "m.pt")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    ok = subprocess.run([sys.executable, "-m", "verify.certify", str(tmp_path / "m.pt"), "--quiet"],
                        capture_output=True, text=True, env=env, cwd=ROOT)
    assert ok.returncode == 0 and ok.stdout.startswith("certified") and ok.stderr == ""
    (tmp_path / "bad.pt").write_bytes(b"\x80\x04garbage")
    bad = subprocess.run([sys.executable, "-m", "verify.certify", str(tmp_path / "bad.pt")],
                         capture_output=True, text=True, env=env, cwd=ROOT)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr


_COMMANDS = ("verify.certify", "verify.small_gain", "quad.train", "quad.evaluate", "quad.chain", "quad.selection",
             "quad.compare_results", "quad.experiments", "examples.youla_linear", "examples.youla_pendulum")


@pytest.mark.parametrize("command", _COMMANDS)
def test_a_mistyped_command_line_is_one_line_naming_the_fault_and_exit_2_in_every_command(command, capsys):
    import importlib
    main = importlib.import_module(command).main
    for argv, fault in ((["--no-such-flag"], "--no-such-flag"), (["--help"], None)):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        out, err = capsys.readouterr()
        if fault is None:                      # --help still shows the whole usage, on stdout, exit 0
            assert stop.value.code == 0 and out.startswith("usage:") and err == ""
            continue
        assert stop.value.code == 2 and out == ""
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "error:" in lines[0] and (fault in lines[0] or "required" in lines[0]), err
        assert "usage:" not in err and "Traceback" not in err


def test_no_command_builds_a_parser_of_its_own():
    """Every command line goes through verify._cli.ArgumentParser: a plain argparse parser in a new command would
    print its multi-line usage block on a mistyped flag."""
    offenders = [str(p.relative_to(ROOT)) for d in ("ren", "contraction", "youla", "quad", "verify", "examples",
                                                    "benchmarks")
                 for p in (ROOT / d).rglob("*.py")
                 if "argparse.ArgumentParser(" in p.read_text() and p.name != "_cli.py"]
    assert offenders == []


def test_a_report_is_written_as_strict_json_with_every_non_finite_number_as_null(tmp_path):
    # Python's json writes NaN and Infinity, which are not JSON: jq, JavaScript and most other readers refuse them
    from verify._cli import write_json
    report = {"lambda_min": float("inf"), "checks": [{"tau": np.float64("nan"), "size": np.int64(3)}],
              "bound": np.array([1.5, -np.inf]), "ok": True}
    assert write_json(str(tmp_path / "r.json"), report, lambda o: o.tolist() if isinstance(o, np.ndarray) else o.item())
    assert _strict_json(tmp_path / "r.json") == {"lambda_min": None, "checks": [{"tau": None, "size": 3}],
                                                 "bound": [1.5, None], "ok": True}


_CONFIG_VALUES = ("x", None, -1, 0, 0.5, 1e300, float("nan"), float("inf"), [1], {"a": 1}, True, 2 ** 70, "tanh",
                  "contracting", "relu")
_TORCH_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int64, torch.bool,
                 torch.complex64)
_NUMPY_DTYPES = (np.float16, np.float32, np.int8, np.int64, np.uint8, np.longdouble, np.bool_, np.complex128,
                 ">f8", "U3")


def _strict_json(path):
    """The report as a strict JSON reader sees it: NaN and Infinity are not JSON."""
    def refuse(token):
        raise AssertionError(f"non-standard JSON token {token}")
    return json.loads(Path(path).read_text(), parse_constant=refuse)


def _mutated_array(data, a, dtypes, name):
    hows = ("dtype", "finer", "scale", "entry", "shape", "not an array")
    how = data.draw(st.sampled_from(hows), label=f"{name}: how")
    if how == "finer":        # digits the model's dtype (float32 for a REN here, float64 for an .npz) cannot hold
        if isinstance(a, torch.Tensor):
            return a.double() + 2.0 ** -data.draw(st.integers(30, 60), label="log2 change")
        return a.astype(np.longdouble) + np.longdouble(2) ** -data.draw(st.integers(56, 62), label="log2 change")
    if how == "dtype":
        dt = data.draw(st.sampled_from(dtypes), label="dtype")
        return a.to(dt) if isinstance(a, torch.Tensor) else a.astype(dt)
    if how == "scale":
        return a * float(np.float64(10.0) ** data.draw(st.integers(-320, 320), label="log10 scale"))
    size = a.numel() if isinstance(a, torch.Tensor) else a.size
    if how == "entry" and size:
        b = a.double().clone() if isinstance(a, torch.Tensor) else a.astype(np.float64)
        value = data.draw(st.sampled_from((float("nan"), float("inf"), 1e300, 2.0 ** 60 + 1, -0.0, 5e-324)), label="v")
        b.reshape(-1)[data.draw(st.integers(0, size - 1), label="index")] = value
        return b
    if how == "shape":
        reshapes = (lambda x: x.reshape(-1), lambda x: x[None], lambda x: x.T if x.ndim == 2 else x,
                    lambda x: x.reshape(-1)[:1].reshape(()))
        return data.draw(st.sampled_from(reshapes), label="reshape")(a)
    return data.draw(st.sampled_from(([1.0, 2.0], "A", None, 3.0)), label="replacement")


@pytest.mark.parametrize("key, scale", [("C2", 1e30), ("Z3", 1e20)])
def test_direct_parameters_too_large_for_float64_are_the_files_fault_in_one_line(tmp_path, capsys, key, scale):
    """Found by the file-mutation property test below and a sweep of its scale mutation: with C2 × 10³⁰ the matrix E,
    with Z3 × 10²⁰ the Cayley transform's I + M — both invertible in exact arithmetic — are singular in float64. That
    is the input's fault, named as such (exit 2, one line): not an internal error, not a verdict."""
    ren.save(ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0), tmp_path / "good.pt")
    payload = torch.load(tmp_path / "good.pt", weights_only=True)
    payload["direct"][key] = payload["direct"][key] * scale
    torch.save(payload, tmp_path / "huge.pt")
    code, out, err = _run(capsys, tmp_path / "huge.pt")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "cannot be built into an explicit model in torch.float64" in lines[0], err
    assert "could not check" not in lines[0] and "VERDICT" not in out


def test_every_direct_parameter_at_every_absurd_scale_gets_a_verdict_or_one_line(tmp_path, capsys):
    """The deterministic sweep behind the test above: each direct parameter of a REN file ×10^e for e in
    {−300, −30, 10, 20, 30, 160, 300} gives a verdict (exit 0 / 1) or one line naming the file's fault (exit 2), never
    an internal error ('could not check')."""
    ren.save(ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0), tmp_path / "good.pt")
    keys = sorted(torch.load(tmp_path / "good.pt", weights_only=True)["direct"])
    assert len(keys) >= 10
    codes = set()
    for key in keys:
        for e in (-300, -30, 10, 20, 30, 160, 300):
            payload = torch.load(tmp_path / "good.pt", weights_only=True)
            payload["direct"][key] = payload["direct"][key] * float(np.float64(10.0) ** e)
            torch.save(payload, tmp_path / "m.pt")
            code, out, err = _run(capsys, tmp_path / "m.pt", "--quiet")
            lines = err.strip().splitlines()
            assert code in (0, 1, 2) and "Traceback" not in out + err, (key, e, err)
            if code == 2:
                assert len(lines) == 1 and lines[0].startswith("error:") and "could not check" not in lines[0], (key, e)
            codes.add(code)
    assert codes >= {0, 2}   # some scales are harmless, some are the file's fault: the sweep reaches both


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_no_change_to_a_good_file_gets_a_traceback_an_internal_error_or_a_model_other_than_its_own(
        data, tmp_path, capsys):
    """Starting from good files (a REN file, a checkpoint holding one, an .npz), one change anywhere — a config
    value, a parameter's dtype, scale, entry or shape, a missing or foreign key, the activation — must give a
    verdict (exit 0 / 1) with a strict-JSON report, or one line and exit 2 naming the input's fault; never an
    internal error. Where a verdict is given, the model checked is the file's own, bit for bit: no entry was
    rounded on the way into float64 (nor into the model's dtype)."""
    form = data.draw(st.sampled_from(("ren", "checkpoint", "npz")), label="form")
    model = ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0)
    path, report = tmp_path / f"case.{'npz' if form == 'npz' else 'pt'}", tmp_path / "report.json"
    if form == "npz":
        ren.export_explicit(model, tmp_path / "good.npz")
        arrays = dict(np.load(tmp_path / "good.npz"))
        key = data.draw(st.sampled_from(sorted(arrays) + ["extra"]), label="key")
        if key == "activation":
            arrays[key] = np.array(data.draw(st.sampled_from(("relu", "identity", "sigmoid", b"tanh", 3,
                                                                ["tanh", "relu"]))))
        elif key == "extra":
            del arrays[data.draw(st.sampled_from(sorted(arrays)), label="removed")]
        else:
            arrays[key] = _mutated_array(data, arrays[key], _NUMPY_DTYPES, key)
            if not isinstance(arrays[key], np.ndarray):
                arrays[key] = np.array(arrays[key])
        np.savez(path, **arrays)
    else:
        ren.save(model, tmp_path / "good.pt")
        payload = torch.load(tmp_path / "good.pt", weights_only=True)
        part = data.draw(st.sampled_from(("config", "direct", "top")), label="part")
        if part == "config":
            k = data.draw(st.sampled_from(sorted(payload["config"])), label="config key")
            payload["config"][k] = data.draw(st.sampled_from(_CONFIG_VALUES), label="value")
        elif part == "direct":
            k = data.draw(st.sampled_from(sorted(payload["direct"]) + ["(removed)", "(added)"]), label="direct key")
            if k == "(removed)":
                del payload["direct"][data.draw(st.sampled_from(sorted(payload["direct"])))]
            elif k == "(added)":
                payload["direct"]["W9"] = torch.zeros(2)
            else:
                payload["direct"][k] = _mutated_array(data, payload["direct"][k], _TORCH_DTYPES, k)
        else:
            k = data.draw(st.sampled_from(("format", "format_version", "config", "direct")), label="top key")
            payload[k] = data.draw(st.sampled_from(_CONFIG_VALUES), label="value")
        torch.save(payload if form == "ren" else {"step": 3, "ren": payload}, path)
    # --limits too: its search runs on whatever the changed file holds (entries near float64's limits included)
    code = main([str(path), "--limits", "--json", str(report)])
    out, err = capsys.readouterr()
    event(f"exit {code}")
    assert "Traceback" not in out + err
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and "could not check" not in lines[0], err
        return
    assert code in (0, 1) and err == "", (code, err)
    rep = _strict_json(report)
    assert rep["contracting"] == (code == 0) and rep["verdict"] == ("certified" if code == 0 else "not certified")
    if form == "npz":
        with np.load(path) as f:
            for k in f.files:
                if k != "activation":
                    assert np.array_equal(np.asarray(f[k], dtype=np.float64), f[k]), k   # ==, in the file's dtype
    else:
        loaded = ren.load(path) if form == "ren" else None
        direct = torch.load(path, weights_only=True)
        direct = (direct if form == "ren" else direct["ren"])["direct"]
        if loaded is not None:
            for name, prm in loaded.named_parameters(recurse=False):
                assert torch.equal(prm.detach().double(), direct[name].double()), name


def test_limits_bracket_the_certified_rate_and_bound(tmp_path, capsys):
    model = ren.LipschitzREN(3, 4, 8, 2, gamma=2.0, seed=1)
    ren.save(model, tmp_path / "m.pt")
    code, out, err = _run(capsys, tmp_path / "m.pt", "--limits", "--json", tmp_path / "r.json")
    assert code == 0, err
    rep = json.loads((tmp_path / "r.json").read_text())
    lim = rep["limits"]
    assert 0 < lim["rate_lower"] <= rep["contraction_rate"] and 0 < lim["gain_lower"] <= rep["lipschitz_bound"]
    assert lim["certifiable"] and sum(lim["slopes_at_rate"].values()) == 8 * lim["product_length"]
    assert "no certificate proves a rate below ᾱ" in out and "no certificate proves a Lipschitz bound below" in out
    code, out, _ = _run(capsys, tmp_path / "m.pt", "--json", tmp_path / "s.json")   # off by default without --sdp
    assert code == 0 and "limits" not in json.loads((tmp_path / "s.json").read_text())


def test_the_gain_floor_of_slopes_switching_through_three_choices_is_reported_as_such(tmp_path, capsys):
    # a model where a period-3 cycle raises the floor above every constant and period-2 choice (measured:
    # 7.007 → 7.327, benchmarks/bench_limits_periods.py): the report names the cycle and its rows
    import torch
    ren.save(ren.ContractingREN(3, 8, 32, 2, seed=1, dtype=torch.float64), tmp_path / "m.pt")
    code, out, err = _run(capsys, tmp_path / "m.pt", "--limits", "--json", tmp_path / "r.json")
    assert code == 0, err
    lim = json.loads((tmp_path / "r.json").read_text())["limits"]
    assert lim["gain_product_length"] == 3 and sum(lim["slopes_at_gain"].values()) == 3 * 32
    assert "switching periodically through 3 choices" in out


@pytest.mark.parametrize("what", ["rate", "gain"])
def test_a_lower_end_above_the_certified_value_withdraws_it(tmp_path, capsys, monkeypatch, what):
    # a slope choice that contracts slower (or amplifies more) than certified would mean a wrong certificate:
    # the report must not keep the claim
    import contraction.limits as limits
    real = limits.certificate_limits

    def above(*args, **kwargs):
        res = real(*args, **kwargs)
        if what == "rate":
            res.rate_lower = 0.99999
        else:
            res.gain_lower = 2.5
        return res
    monkeypatch.setattr(limits, "certificate_limits", above)
    ren.save(ren.LipschitzREN(3, 4, 8, 2, gamma=2.0, alpha_bar=0.9, seed=1), tmp_path / "m.pt")
    code, out, _ = _run(capsys, tmp_path / "m.pt", "--limits", "--json", tmp_path / "r.json")
    rep = json.loads((tmp_path / "r.json").read_text())
    assert any(n.startswith("CONTRADICTION") for n in rep["notes"])
    if what == "rate":
        assert code == 1 and rep["verdict"] == "not certified"
    else:
        assert code == 0 and rep["lipschitz_bound"] is None


def test_a_model_no_certificate_of_this_form_can_cover_is_named_so(tmp_path, capsys):
    z = np.zeros((1, 1))
    np.savez(tmp_path / "m.npz", A=np.array([[0.5]]), B1=np.array([[1.0]]), B2=np.ones((1, 1)), C1=np.array([[0.6]]),
             D11=z, D12=z, C2=np.ones((1, 1)), D21=z, D22=z)
    code, out, _ = _run(capsys, tmp_path / "m.npz", "--json", tmp_path / "r.json")   # no certificate: --sdp, limits
    rep = json.loads((tmp_path / "r.json").read_text())
    assert code == 1 and not rep["limits"]["certifiable"] and rep["limits"]["rate_lower"] == pytest.approx(1.1)
    assert "no contraction certificate of this LMI form exists" in out
