"""``python -m verify.small_gain``: the small-gain verdict of a Q on a linear loop's model error, from files."""
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from verify.small_gain import main

DT = 0.05


def _loop(tmp_path, true_mass=1.25, name="loop.npz", **override):
    """The linear example's loop (examples/youla_linear.py): a damped mass, the nominal model's LQR."""
    from examples.youla_linear import mass_plant
    true, nominal = mass_plant(true_mass), mass_plant(1.0)
    K = nominal.lqr(np.diag([10.0, 1.0]), np.array([[0.1]])).K
    arrays = {"A": true.A, "B": true.B, "A_nominal": nominal.A, "B_nominal": nominal.B, "K": K, **override}
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


@pytest.fixture(scope="module")
def trained_q(tmp_path_factory):
    """A Q of the linear example, built at 80 % of the γ its loop's certificate allows, saved with ren.save."""
    import ren
    from examples.youla_linear import make_task
    *_, operator, bound, gamma = make_task(0)
    path = tmp_path_factory.mktemp("q") / "q.pt"
    ren.save(operator.ren, path)
    return path, bound, gamma


def test_the_verdict_is_proven_refuted_or_not_shown_by_the_certified_bound_and_its_lower_bound(tmp_path, capsys,
                                                                                                 trained_q):
    q, bound, gamma = trained_q
    loop = _loop(tmp_path)
    assert main([str(loop), "--q", str(q), "--feature-gain", str(1 / DT), "--json", str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["verdict"] == "HOLDS" and r["holds"] is True and r["base_stable"]
    assert r["gamma_q"] == pytest.approx(gamma) and r["gamma_q_source"] == "verify.certify: certified"
    assert r["gamma_delta_bound"] == pytest.approx(bound) and r["gamma_delta_lower"] <= r["gamma_delta_bound"]
    assert r["product"] == pytest.approx(0.8, rel=1e-9)
    assert "VERDICT: HOLDS" in capsys.readouterr().out
    # the features' gain multiplies Q's: twice the example's 1/dt and the same Q is refuted
    assert main([str(loop), "--q", str(q), "--feature-gain", str(2 / DT)]) == 1
    assert "VERDICT: FAILS" in capsys.readouterr().out
    # a Q 1/lower too large is refuted; one between the bounds is neither
    lower, upper = r["gamma_delta_lower"], r["gamma_delta_bound"]
    assert main([str(loop), "--gamma-q", str(1.0 / lower)]) == 1
    assert "VERDICT: FAILS" in capsys.readouterr().out
    if upper > lower * (1 + 1e-9):
        assert main([str(loop), "--gamma-q", str(2.0 / (lower + upper))]) == 1
        assert "VERDICT: NOT SHOWN" in capsys.readouterr().out
    # a base loop the true plant destabilises: the condition cannot be used
    unstable = _loop(tmp_path, name="unstable.npz", K=-np.array([[5.0, 5.0]]))
    assert main([str(unstable), "--gamma-q", "0.0"]) == 1
    out = capsys.readouterr().out
    assert "UNSTABLE" in out and "VERDICT: FAILS: the base loop is unstable" in out
    # a nominal model off by 10²⁴⁰: the mismatch gain is near float64's limit (γ² overflows), still a verdict
    far = _loop(tmp_path, name="far.npz", B_nominal=np.array([[0.0], [1e240]]))
    assert main([str(far), "--gamma-q", "1", "--json", str(tmp_path / "far.json")]) == 1
    r = json.loads((tmp_path / "far.json").read_text())
    assert r["verdict"] == "FAILS" and 1e239 < r["gamma_delta_lower"] <= r["gamma_delta_bound"] < float("inf")


def test_unusable_input_is_one_line_and_exit_2_and_nothing_is_executed(tmp_path, capsys, trained_q):
    q, _, _ = trained_q
    good = _loop(tmp_path)
    cases = [[str(tmp_path / "none.npz"), "--gamma-q", "1"],
             [str(_loop(tmp_path, name="nan.npz", K=np.array([[np.nan, 1.0]]))), "--gamma-q", "1"],
             [str(_loop(tmp_path, name="shape.npz", K=np.ones((2, 2)))), "--gamma-q", "1"],
             [str(good), "--gamma-q", "-1"], [str(good), "--gamma-q", "inf"], [str(good), "--gamma-q", "1",
                                                                             "--feature-gain", "nan"],
             [str(good), "--q", str(tmp_path / "missing.pt")]]
    np.savez(tmp_path / "short.npz", A=np.eye(2))
    cases.append([str(tmp_path / "short.npz"), "--gamma-q", "1"])
    np.savez(tmp_path / "objects.npz", A=np.array([{"x": 1}], dtype=object), B=np.ones((2, 1)), A_nominal=np.eye(2),
             B_nominal=np.ones((2, 1)), K=np.ones((1, 2)))
    cases.append([str(tmp_path / "objects.npz"), "--gamma-q", "1"])
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    cases.append([str(tmp_path / "junk.npz"), "--gamma-q", "1"])
    (tmp_path / "junk.pt").write_bytes(b"not a REN")
    cases.append([str(good), "--q", str(tmp_path / "junk.pt")])
    # a long double K that float64 would round: the loop checked would not be the file's
    cases.append([str(_loop(tmp_path, name="long.npz", K=np.array([[1.0, 1.0]], dtype=np.longdouble)
                            + np.longdouble(2) ** -60)), "--gamma-q", "1"])
    for argv in cases:
        assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == len(cases) and all(line.startswith("error:") for line in err), err
    assert "missing B, A_nominal, B_nominal, K" in err[7] and "not finite" in err[1] and "shapes do not fit" in err[2]
    assert "float64 cannot hold exactly" in err[-1]


def test_a_base_controller_with_a_state_gets_the_verdict_youla_gives_it_and_bad_matrices_are_refused(tmp_path, capsys):
    # the linear example's loop under integral action on the position (LinearPlant.lqi): the loop is stored as
    # the controller's four matrices, and the command agrees with youla.small_gain_check on the same objects
    import youla
    from examples.youla_linear import mass_plant
    true, nominal = mass_plant(1.25), mass_plant(1.0)
    base = nominal.lqi(np.diag([10.0, 1.0]), np.array([[0.1]]), [[1.0, 0.0]], [[20.0]])
    loop = tmp_path / "pi.npz"
    np.savez(loop, A=true.A, B=true.B, A_nominal=nominal.A, B_nominal=nominal.B, A_k=base.A_k, B_k=base.B_k,
             C_k=base.C_k, D_k=base.D_k)
    ctrl = youla.YoulaController(base, nominal, youla.ZeroOperator(2, 1))
    g = youla.mismatch_gain_bound(true, ctrl)
    assert g.stable and g.bound is not None and g.lower <= g.bound <= g.lower * (1 + 1e-4)
    for gamma_q, code, verdict in ((0.9 / g.bound, 0, "HOLDS"), (1.01 / g.lower, 1, "FAILS")):
        assert main([str(loop), "--gamma-q", str(gamma_q), "--json", str(tmp_path / "r.json")]) == code
        r = json.loads((tmp_path / "r.json").read_text())
        assert r["verdict"] == verdict and r["controller_states"] == 1
        assert r["gamma_delta_bound"] == pytest.approx(g.bound, rel=1e-12)
        assert youla.small_gain_check(true, ctrl, gamma_q=gamma_q).holds == (code == 0)
    assert "base controller with 1 state of its own" in capsys.readouterr().out
    # both kinds of base controller at once, a missing matrix, a matrix of the wrong shape
    cases = [dict(K=np.ones((1, 2))), dict(C_k=None), dict(C_k=np.ones((1, 3)))]
    for i, change in enumerate(cases):
        arrays = {"A": true.A, "B": true.B, "A_nominal": nominal.A, "B_nominal": nominal.B, "A_k": base.A_k,
                  "B_k": base.B_k, "C_k": base.C_k, "D_k": base.D_k, **change}
        np.savez(tmp_path / f"bad{i}.npz", **{k: v for k, v in arrays.items() if v is not None})
        assert main([str(tmp_path / f"bad{i}.npz"), "--gamma-q", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error:") for line in err), err
    assert "not both" in err[0] and "missing C_k" in err[1] and "C_k (1, 3) (expected (1, 1))" in err[2], err


def test_output_feedback_gets_the_verdict_youla_gives_it_and_a_half_given_observer_is_refused(tmp_path, capsys):
    # the linear example's mass with its position alone measured, a Kalman observer of the nominal model in front
    # of its LQR: the loop file adds C and L, and the command agrees with youla.small_gain_check on the same objects
    import youla
    from examples.youla_linear import mass_plant
    true, nominal = mass_plant(1.25), mass_plant(1.0)
    base = nominal.lqr(np.diag([10.0, 1.0]), np.array([[0.1]]))
    obs = nominal.kalman([[1.0, 0.0]], 1e-3 * np.eye(2), [[1e-4]])
    loop = tmp_path / "lqg.npz"
    arrays = dict(A=true.A, B=true.B, A_nominal=nominal.A, B_nominal=nominal.B, K=base.K, C=obs.C, L=obs.L)
    np.savez(loop, **arrays)
    ctrl = youla.OutputFeedback(youla.YoulaController(base, nominal, youla.ZeroOperator(2, 1)), obs)
    g = youla.mismatch_gain_bound(true, ctrl)
    state_feedback = youla.mismatch_gain_bound(true, youla.YoulaController(base, nominal, youla.ZeroOperator(2, 1)))
    assert g.stable and g.bound is not None and g.lower <= g.bound <= g.lower * (1 + 1e-4)
    assert g.bound != pytest.approx(state_feedback.bound, rel=1e-3)   # the observer is in the channel
    for gamma_q, code, verdict in ((0.9 / g.bound, 0, "HOLDS"), (1.01 / g.lower, 1, "FAILS")):
        assert main([str(loop), "--gamma-q", str(gamma_q), "--json", str(tmp_path / "r.json")]) == code
        r = json.loads((tmp_path / "r.json").read_text())
        assert r["verdict"] == verdict and r["measured_outputs"] == 1 and r["controller_states"] == 0
        assert r["gamma_delta_bound"] == pytest.approx(g.bound, rel=1e-12)
        assert youla.small_gain_check(true, ctrl, gamma_q=gamma_q).holds == (code == 0)
    assert "from 1 measured output" in capsys.readouterr().out
    # C without L, and an L of the wrong shape
    for i, change in enumerate([dict(L=None), dict(L=np.ones((2, 2)))]):
        bad = {k: v for k, v in {**arrays, **change}.items() if v is not None}
        np.savez(tmp_path / f"bad{i}.npz", **bad)
        assert main([str(tmp_path / f"bad{i}.npz"), "--gamma-q", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("error:") for line in err), err
    assert "needs both C and L" in err[0] and "L (2, 2) (expected (2, 1))" in err[1], err


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_change_to_a_loop_file_gets_a_verdict_its_numbers_support_or_one_line(data, tmp_path, capsys):
    """One change to a good loop — a matrix scaled by 10^±300, another dtype (one float64 cannot hold among them), a
    transpose, one entry NaN, Inf or 10³⁰⁰, an observer or a base controller with a state added — and any γ_Q: the
    command answers with a verdict its own numbers support (HOLDS: stable and γ_Q·γ_Δ ≤ product < 1; FAILS:
    unstable or γ_Q times the lower bound ≥ 1; NOT SHOWN: between) in strict JSON, or one line and exit 2; never an
    internal error."""
    from examples.youla_linear import mass_plant
    true, nominal = mass_plant(1.25), mass_plant(1.0)
    arrays = {"A": true.A, "B": true.B, "A_nominal": nominal.A, "B_nominal": nominal.B,
              "K": nominal.lqr(np.diag([10.0, 1.0]), np.array([[0.1]])).K}
    key = data.draw(st.sampled_from(sorted(arrays) + ["observer", "dynamic"]), label="key")
    if key == "observer":
        arrays.update(C=np.array([[1.0, 0.0]]), L=np.array([[data.draw(st.floats(-2, 2), label="L0")], [0.5]]))
    elif key == "dynamic":
        q = data.draw(st.integers(0, 2), label="controller states")
        g = np.random.default_rng(data.draw(st.integers(0, 2 ** 16), label="seed"))
        arrays.update(A_k=0.5 * g.standard_normal((q, q)) / max(q, 1), B_k=g.standard_normal((q, 2)),
                      C_k=g.standard_normal((1, q)), D_k=arrays.pop("K"))
    else:
        a = arrays[key]
        how = data.draw(st.sampled_from(("scale", "dtype", "transpose", "entry")), label="how")
        if how == "scale":
            a = a * float(np.float64(10.0) ** data.draw(st.integers(-300, 300), label="log10 scale"))
        elif how == "dtype":
            dt = data.draw(st.sampled_from((np.float16, np.float32, np.int64, np.bool_, np.longdouble)), label="dt")
            a = a.astype(dt) + (np.longdouble(2) ** -60 if dt is np.longdouble else 0)
        elif how == "transpose":
            a = a.T.copy()
        else:
            a = a.copy()
            a.reshape(-1)[data.draw(st.integers(0, a.size - 1), label="index")] = data.draw(
                st.sampled_from((float("nan"), float("inf"), 1e300)), label="value")
        arrays[key] = a
    np.savez(tmp_path / "loop.npz", **arrays)
    gamma_q = data.draw(st.sampled_from((0.0, 1e-300, 1e-5, 1.0, 100.0, 1e300)), label="gamma_q")
    code = main([str(tmp_path / "loop.npz"), "--gamma-q", repr(gamma_q), "--json", str(tmp_path / "r.json")])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    if code == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:") and "could not check" not in lines[0], err
        return
    assert err == ""

    def refuse(token):
        raise AssertionError(f"non-standard JSON token {token}")
    r = json.loads(Path(tmp_path / "r.json").read_text(), parse_constant=refuse)
    assert (code == 0) == (r["verdict"] == "HOLDS") and r["gamma_q"] == gamma_q
    lower, bound = r["gamma_delta_lower"], r["gamma_delta_bound"]
    if r["verdict"] == "HOLDS":
        assert r["base_stable"] and bound is not None and lower <= bound * (1 + 1e-9)
        assert gamma_q * bound <= r["product"] * (1 + 1e-12) and r["product"] < 1
    elif r["verdict"] == "FAILS":
        assert not r["base_stable"] or gamma_q * lower >= 1
    else:
        assert r["base_stable"] and gamma_q * lower < 1 and (bound is None or r["product"] >= 1)


def test_limits_say_whether_a_failure_holds_for_every_certificate_of_q_or_only_for_this_one(tmp_path, capsys,
                                                                                              trained_q):
    import ren
    loop = _loop(tmp_path)
    q = tmp_path / "q.pt"
    ren.save(ren.LipschitzREN(2, 4, 8, 1, gamma=2.0, seed=0), q)
    assert main([str(loop), "--q", str(q), "--limits", "--json", str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    floor, lower, gamma = r["gamma_q_floor"], r["gamma_delta_lower"], r["gamma_q"]
    assert gamma == 2.0 and 0.1 < floor <= gamma and r["fails_for_any_certificate"] is False
    # the feature gain where even the floor fails: every certificate of this Q fails
    assert main([str(loop), "--q", str(q), "--limits", "--feature-gain", str(1.5 / (floor * lower)),
                 "--json", str(tmp_path / "a.json")]) == 1
    a = json.loads((tmp_path / "a.json").read_text())
    assert a["verdict"] == "FAILS" and a["fails_for_any_certificate"] is True
    assert "with any certificate of Q's form" in capsys.readouterr().out
    # between the floor and the certified γ: this certificate fails, a sharper one might not
    fg = 1.0 / (0.5 * (floor + gamma) * lower)
    assert main([str(loop), "--q", str(q), "--limits", "--feature-gain", str(fg),
                 "--json", str(tmp_path / "b.json")]) == 1
    b = json.loads((tmp_path / "b.json").read_text())
    assert b["verdict"] == "FAILS" and b["fails_for_any_certificate"] is False
    assert "a sharper one of Q's form might" in capsys.readouterr().out
    # an untrained Q (zero output) has floor 0: its certificate's γ is all looseness
    q0, _, _ = trained_q
    assert main([str(loop), "--q", str(q0), "--limits", "--json", str(tmp_path / "z.json")]) == 0
    assert json.loads((tmp_path / "z.json").read_text())["gamma_q_floor"] == 0.0
    # --limits needs Q's file
    assert main([str(loop), "--gamma-q", "1", "--limits"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --limits needs --q")
