"""quad.selection: the rule that decides which NGTC checkpoint ships."""
import json
import math
import re
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings, strategies as st

import quad.selection as sel
from quad.selection import paired_gain

ROOT = Path(__file__).resolve().parent.parent
SHIPPED, V, APG = "models/ngtc.pt", "models/ngtc_distill_V_it200.pt", "models/ngtc_apg.pt"


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.01, 5.0), min_size=2, max_size=30), st.floats(0.2, 3.0),
       st.lists(st.floats(0.5, 2.0), min_size=30, max_size=30))
def test_paired_gain_is_the_ratio_of_geometric_means_and_reverses_under_a_swap(inc, scale, noise):
    inc = torch.tensor(inc, dtype=torch.float64)
    cand = inc * scale * torch.tensor(noise[:len(inc)], dtype=torch.float64)
    g, back = paired_gain(cand, inc), paired_gain(inc, cand)
    geo = lambda x: math.exp(float(torch.log(x).mean()))
    assert g["ratio"] == pytest.approx(geo(cand) / geo(inc), rel=1e-9)
    assert g["ratio"] * back["ratio"] == pytest.approx(1.0, rel=1e-9)
    assert g["standard_error"] == pytest.approx(back["standard_error"], rel=1e-9, abs=1e-15)
    exact = paired_gain(inc * scale, inc)   # a uniform gain is resolved exactly
    assert exact["ratio"] == pytest.approx(scale, rel=1e-9) and exact["standard_error"] < 1e-9


def _fake(monkeypatch, rmse: dict, certified=(), crashes=()):
    """select() on given per-reference RMSEs (no flights); records the order of the expensive checks."""
    checked = []
    monkeypatch.setattr(sel, "selection_draws", lambda params: [])

    def held_out(path, draws, params):
        r = torch.tensor(rmse[path], dtype=torch.float64)
        return {"draws": {"validation": {"geo": sel._geo(r[:4]), "rmse": r[:4].tolist()},
                          "second": {"geo": sel._geo(r[4:]), "rmse": r[4:].tolist()}}, "score": sel._geo(r)}
    monkeypatch.setattr(sel, "held_out", held_out)
    monkeypatch.setattr(sel, "_certified", lambda p: checked.append(("cert", p)) or
                        {"verdict": "certified" if p in certified else "not certified"})
    monkeypatch.setattr(sel, "_table3_crashes", lambda p, w, pr: checked.append(("table3", p)) or
                        {m: {"crashes": int(p in crashes and m == "force_15N"), "rmse_mean": 0.1}
                         for m in sel.TABLE3_MISMATCHES})
    return checked


INC = [0.03, 0.05, 0.02, 0.04, 0.06, 0.03, 0.05, 0.02]
RMSE = {"inc": INC,
        "uniform_5pc": [0.95 * r for r in INC],              # lower by 5 % on every reference: qualifies
        "uncertified_10pc": [0.90 * r for r in INC],         # lowest, but its Q is not certified
        "small_0.5pc": [0.995 * r for r in INC],             # resolved, but inside the 1 % margin
        "noisy": [r * f for r, f in zip(INC, [0.3, 2.9, 0.3, 2.9, 0.3, 2.9, 0.3, 2.9])]}   # 7 % lower, unresolved


def test_the_best_qualifier_that_is_certified_and_never_crashes_replaces_the_incumbent(monkeypatch):
    checked = _fake(monkeypatch, RMSE, certified={"uniform_5pc"})
    rep = sel.select(list(RMSE)[1:], "inc", say=lambda s: None)
    assert rep["choice"] == "uniform_5pc" and rep["reason"].startswith("qualifies")
    why = {row["model"]: row["why_not"] for row in rep["candidates"]}
    assert why == {"uniform_5pc": None, "uncertified_10pc": "not certified", "small_0.5pc": "not lower by the margin",
                   "noisy": "gain within 2 standard errors"}
    noisy = next(r for r in rep["candidates"] if r["model"] == "noisy")
    assert noisy["ratio"] < 0.95   # it would win on the score alone
    # the expensive checks run in score order and only for qualifiers; Table III only after a certificate
    assert checked == [("cert", "uncertified_10pc"), ("cert", "uniform_5pc"), ("table3", "uniform_5pc")]


def test_with_a_fresh_draw_a_qualifier_must_pass_again_there_and_only_qualifiers_fly_it(monkeypatch):
    checked = _fake(monkeypatch, RMSE, certified={"uniform_5pc", "uncertified_10pc"})
    # the best on the selection draws (certified here) is worse on the fresh one, so the next one ships
    fresh_rmse = {"inc": INC, "uncertified_10pc": [1.02 * r for r in INC], "uniform_5pc": [0.90 * r for r in INC]}
    flown, real_held_out = [], sel.held_out
    sentinel = [("fresh", None, None, None)]
    monkeypatch.setattr(sel, "fresh_draw", lambda count, offset, params: sentinel if (count, offset) == (8, 123)
                        else pytest.fail("the fresh draw's size and seed were not passed on"))

    def held_out(path, draws, params):
        if draws is not sentinel:
            return real_held_out(path, draws, params)
        flown.append(path)
        return {"draws": {"fresh": {"rmse": fresh_rmse[path]}}}
    monkeypatch.setattr(sel, "held_out", held_out)
    rep = sel.select(list(RMSE)[1:], "inc", say=lambda s: None, fresh=(8, 123))
    why = {row["model"]: row["why_not"] for row in rep["candidates"]}
    assert why["uncertified_10pc"] == "on the fresh draw: not lower by the margin"
    assert rep["choice"] == "uniform_5pc" and why["uniform_5pc"] is None
    assert sorted(flown) == ["inc", "uncertified_10pc", "uniform_5pc"]   # the incumbent once, non-qualifiers never
    assert checked == [("cert", "uniform_5pc"), ("table3", "uniform_5pc")]
    assert rep["fresh_draw"] == {"references": 8, "seed_offset": 123}
    md = sel.markdown(rep)
    assert "Fresh draw (8 references from seed offset 123)" in md and "- `uncertified_10pc`: ratio 1.0200" in md


def test_a_qualifier_that_crashes_in_a_table3_row_does_not_replace_the_incumbent(monkeypatch):
    _fake(monkeypatch, RMSE, certified={"uniform_5pc", "uncertified_10pc"}, crashes={"uniform_5pc", "uncertified_10pc"})
    rep = sel.select(list(RMSE)[1:], "inc", say=lambda s: None)
    assert rep["choice"] == "inc"
    assert {r["why_not"] for r in rep["candidates"] if r["qualifies"]} == {"crashes in Table III (force_15N)"}
    # the margin and z are the caller's: with no margin and z = 0 the 0.5 % candidate and the noisy one qualify
    _fake(monkeypatch, RMSE, certified={"small_0.5pc", "noisy"})
    rep = sel.select(["small_0.5pc", "noisy"], "inc", margin=0.0, z=0.0, say=lambda s: None)
    assert rep["choice"] == "noisy" and all(r["qualifies"] for r in rep["candidates"])


def test_the_command_scores_real_flights_and_writes_its_choice(tmp_path, monkeypatch, capsys):
    """End to end on a reduced draw and Table III: a distilled model replaces the APG model (lower by far,
    certified, no crash); a per-reference RMSE is what the numpy harness flies on that reference."""
    from quad.experiments import _capped_rmse
    from quad.controllers import make_controller
    from quad.params import QuadParams
    from quad.train import NGTCTrainConfig, _draw_references
    monkeypatch.setattr(sel, "SELECTION_DRAWS", (("validation", 2, 50_000), ("second", 3, 70_000)))
    monkeypatch.setattr(sel, "TABLE3_LISSAJOUS", 1)
    monkeypatch.setattr(sel, "TABLE3_MISMATCHES", ("none", "force_15N"))
    out = tmp_path / "s.json"
    assert sel.main([SHIPPED, V, "--incumbent", APG, "--out", str(out), "--quiet", "--margin", "0.05", "--z", "1"]) == 0
    rep = json.loads(out.read_text())
    best = rep["candidates"][0]   # the lower score of the two distilled models on these five references
    assert rep["choice"] == best["model"] and best["qualifies"] and best["certificate"]["verdict"] == "certified"
    assert best["score"] < 0.95 * rep["incumbent_score"] and set(best["table3"]) == {"none", "force_15N"}
    assert f"choice: {best['model']}" in capsys.readouterr().out and out.with_suffix(".md").exists()
    ref = _draw_references(NGTCTrainConfig(**sel.SELECTION_DRAW), QuadParams(), 3, offset=70_000)[2]
    numpy_flight = _capped_rmse(make_controller(f"ngtc:{V}", QuadParams()), ref, QuadParams())
    assert rep["models"][V]["draws"]["second"]["rmse"][2] == pytest.approx(numpy_flight, rel=1e-6)


@pytest.mark.parametrize("args", [["no/such.pt"], ["README.md"], [SHIPPED, "--margin", "1.5"],
                                  [SHIPPED, "--fresh-draw", "192"], [SHIPPED, "--fresh-draw", "1,5"],
                                  [SHIPPED + "@surprise_tau=fast"], ["no/such.pt@surprise_tau=0.05"],
                                  [SHIPPED, "--incumbent", "nope.pt"], [SHIPPED, "--workers", "0"]])
def test_bad_input_gets_one_line_and_exit_2(args, capsys, tmp_path):
    assert sel.main(args + ["--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and not (tmp_path / "x.json").exists()


def test_an_unwritable_out_path_is_refused_with_one_line_before_any_flight(capsys, tmp_path, monkeypatch):
    flown = []
    monkeypatch.setattr(sel, "held_out", lambda *a, **k: flown.append(a) or {})
    blocker = tmp_path / "file"
    blocker.write_text("")
    for out in (blocker / "sub" / "x.json", tmp_path, "/proc/ngtc-selection.json"):
        assert sel.main([SHIPPED, "--out", str(out)]) == 2, out
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: cannot write --out") for line in err), err
    assert not flown


def test_the_selection_draw_is_the_distillation_recipes_and_table3_is_the_makefiles():
    from quad.distill import load_distill_config
    cfg = load_distill_config(json.loads((ROOT / "configs/ngtc_distill_V.json").read_text()), "V").train_config()
    assert {k: getattr(cfg, k) for k in sel.SELECTION_DRAW} == sel.SELECTION_DRAW
    make = re.search(r"^MISMATCHES\s*[:?]?=\s*(\S+)", (ROOT / "Makefile").read_text(), re.M).group(1)
    assert tuple(make.split(",")) == sel.TABLE3_MISMATCHES
