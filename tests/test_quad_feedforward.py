"""quad.feedforward: the per-trajectory search of the best feed-forward in NGTC's channel."""
from contextlib import nullcontext
from dataclasses import replace

import numpy as np
import pytest

from quad import TRAJECTORIES, QuadParams
from quad.feedforward import fly_feedforward, optimal_feedforward, spline_basis

P = QuadParams()


def _short(name, seconds):
    return replace(TRAJECTORIES[name], duration=seconds)


def test_spline_basis_derivatives_are_the_derivatives_of_the_basis():
    t = np.linspace(0.0, 2.0, 2001)
    Bp, Bv, Ba = spline_basis(t, 2.0, 0.1)
    c = np.random.default_rng(0).standard_normal(Bp.shape[1])
    p, v, a = Bp @ c, Bv @ c, Ba @ c
    h = t[1] - t[0]
    assert np.allclose(np.gradient(p, h)[5:-5], v[5:-5], atol=1e-3 * np.abs(v).max())
    assert np.allclose(np.gradient(v, h)[5:-5], a[5:-5], atol=2e-2 * np.abs(a).max())
    assert np.allclose(Bp.sum(1), 1.0)  # partition of unity: a constant offset is representable


def test_zero_offset_is_dfbc_and_the_numpy_recheck_flies_the_same_closed_loop():
    traj = _short("hor_loop_inf", 2.0)
    res = optimal_feedforward([traj, traj], [1.0, 0.85], iterations=0, params=P)
    assert np.all(res["a"][0] == 0.0)
    dfbc = fly_feedforward(traj, np.zeros((200, 3)), P)["rmse"]
    assert res["rmse"][0] == pytest.approx(dfbc, rel=1e-9)
    # a non-zero feed-forward: the batched torch search and the float64 numpy re-flight agree
    assert np.abs(res["a"][1]).max() > 1.0
    assert res["rmse"][1] == pytest.approx(fly_feedforward(traj, res["a"][1], P)["rmse"], rel=1e-9)


def test_a_stack_of_feedforwards_flies_each_row_exactly_as_it_flies_alone():
    """The batched re-check is the single one, row for row and bit for bit, whatever the other rows do: on a loop
    beyond the rotor limit (the allocator's active sets), DFBC alone, a large random push, a smooth offset, a
    duplicate row; and the rows in reverse order. Bad shapes are refused."""
    traj = _short("hor_loop_inf", 1.5)
    rng = np.random.default_rng(3)
    n = 150
    signals = np.stack([np.zeros((n, 3)), rng.normal(0, 8.0, (n, 3)), np.cumsum(rng.normal(0, 0.3, (n, 3)), 0),
                        np.zeros((n, 3))])
    alone = [fly_feedforward(traj, s, P) for s in signals]
    assert alone[1]["max_rate"] > alone[0]["max_rate"] and alone[2]["rmse"] != alone[0]["rmse"]   # other loops
    for order in (slice(None), slice(None, None, -1)):
        together = fly_feedforward(traj, signals[order], P)
        assert isinstance(together, list) and len(together) == 4
        for a, b in zip(together, np.array(alone)[order]):
            assert (a["rmse"], a["max_error"], a["max_rate"]) == (b["rmse"], b["max_error"], b["max_rate"])
            assert np.array_equal(a["p"], b["p"])
    for shape in [(n,), (n, 2), (0, 3), (2, 3, n, 3)]:
        with pytest.raises(ValueError, match="feed-forward"):
            fly_feedforward(traj, np.zeros(shape), P)


def test_a_constant_offset_feedforward_moves_the_flown_path_by_that_offset():
    # a = k_x·c is "fly p_ref + c": on a feasible reference the flown path settles at c from DFBC's own
    from quad.dfbc import DFBCGains
    traj = _short("ver_loop", 4.0)
    c = np.array([0.3, -0.2, 0.1])
    shifted = fly_feedforward(traj, np.tile(DFBCGains().k_x * c, (400, 1)), P)["p"]
    plain = fly_feedforward(traj, np.zeros((400, 3)), P)["p"]
    assert np.allclose(shifted[-100:] - plain[-100:], c, atol=0.02)
    assert np.linalg.norm(shifted[1] - plain[1]) < 0.05  # it starts where DFBC does


def test_the_search_lowers_the_error_on_an_infeasible_reference():
    traj = _short("ver_loop_inf", 3.0)
    res = optimal_feedforward([traj], [1.0], iterations=6, lr=1e-2, params=P)
    hist = [h[0] for h in res["history"]]
    assert hist[-1] < 0.9 * hist[0] and res["rmse"][0] == min(hist)


@pytest.mark.parametrize("argv", [["feedforward-bound", "--iterations", "-1"], ["feedforward-bound", "--iterations", "x"]])
def test_feedforward_bound_refuses_bad_iterations(tmp_path, capsys, argv):
    from quad.experiments import main
    with pytest.raises(SystemExit) if argv[-1] == "x" else nullcontext():
        assert main(argv + ["--out", str(tmp_path / "f.json")]) == 2
    assert not (tmp_path / "f.json").exists()



def test_smooth_signals_have_the_rms_asked_for_are_smooth_and_repeat_by_seed():
    from quad.experiments import smooth_signals
    a = smooth_signals(5, 1000, 0.01, 0.25, seed=3)
    assert a.shape == (5, 1000, 3)
    assert np.allclose(a.pow(2).mean((1, 2)).sqrt().numpy(), 0.25, rtol=1e-12)
    # no component above 1 Hz: a step changes a signal by at most 2π·1 Hz·dt of its peak
    step = (a[:, 1:] - a[:, :-1]).abs().amax((1, 2))
    assert (step <= 2 * np.pi * 1.0 * 0.01 * a.abs().amax((1, 2)) * 1.5).all()
    assert np.array_equal(a.numpy(), smooth_signals(5, 1000, 0.01, 0.25, seed=3).numpy())
    assert not np.array_equal(a.numpy(), smooth_signals(5, 1000, 0.01, 0.25, seed=4).numpy())


def test_sensitivity_size_zero_is_dfbc_as_the_numpy_flight_flies_it_and_signals_move_the_infeasible_one():
    from quad.experiments import feedforward_sensitivity
    traj = _short("lemniscate_inf", 6.0)
    res = feedforward_sensitivity([traj], sizes=(0.0, 0.5), draws=4)
    rows = res[traj.name]["rows"]
    dfbc = fly_feedforward(traj, np.zeros((600, 3)), P)["rmse"]
    assert rows[0]["median"] == pytest.approx(dfbc, rel=1e-9) and rows[0]["max"] == pytest.approx(dfbc, rel=1e-9)
    assert res[traj.name]["dfbc_rmse"] == pytest.approx(dfbc, rel=1e-9)
    assert rows[1]["max"] - rows[1]["p10"] > 1e-3   # different signals, different flights
    assert rows[1]["p10"] <= rows[1]["median"] <= rows[1]["p90"] <= rows[1]["max"]


@pytest.mark.parametrize("draws", ["0", "-3"])
def test_sensitivity_refuses_bad_draws(tmp_path, draws):
    from quad.experiments import main
    assert main(["sensitivity", "--draws", draws, "--out", str(tmp_path / "s.json")]) == 2
    assert not (tmp_path / "s.json").exists()


@pytest.mark.parametrize("radius, speed", [(0.96, 1.03), (1.04, 0.97), (1.0, 1.0)])
def test_a_neighbour_is_the_path_scaled_about_its_centre_at_the_speed_scaled(radius, speed):
    from quad.trajectories import neighbour
    traj = TRAJECTORIES["lemniscate_inf"]
    nb = neighbour(traj, radius, speed)
    t_nb = np.linspace(5.0, 5.0 + 2 * np.pi / nb.omega, 4001)   # one period, after the ramp
    t = np.linspace(5.0, 5.0 + 2 * np.pi / traj.omega, 4001)
    p_nb, p = nb.sample(t_nb)["p"], traj.sample(t)["p"]
    centre = np.asarray(traj.center)
    assert np.allclose(np.ptp(p_nb - centre, axis=0), radius * np.ptp(p - centre, axis=0), rtol=1e-3, atol=1e-6)
    speed_nb, speed0 = np.linalg.norm(nb.sample(t_nb)["v"], axis=1), np.linalg.norm(traj.sample(t)["v"], axis=1)
    assert speed_nb.max() == pytest.approx(speed * speed0.max(), rel=1e-3)


def test_neighbours_pairs_every_controller_with_dfbc_on_the_same_grid():
    from quad.controllers import make_controller
    from quad.experiments import _capped_rmse, neighbours
    traj = _short("ver_loop_inf", 3.0)
    res = neighbours(("ngtc:models/ngtc_apg.pt", "dfbc"), [traj], radius_scales=(0.95, 1.0), speed_scales=(1.0, 1.05))
    v = res[traj.name]
    assert list(v) == ["dfbc", "ngtc:models/ngtc_apg.pt"] and len(v["dfbc"]["rmse"]) == 4   # DFBC once, first
    assert v["dfbc"]["median_ratio_to_dfbc"] == 1.0 and v["dfbc"]["fraction_target_met"] == 0.0
    assert v["dfbc"]["centre"] == pytest.approx(_capped_rmse(make_controller("dfbc", P), traj, P), rel=1e-12)
    assert len(set(np.round(v["dfbc"]["rmse"], 6))) > 1   # the neighbours differ
    q, d = np.array(v["ngtc:models/ngtc_apg.pt"]["rmse"]), np.array(v["dfbc"]["rmse"])
    assert v["ngtc:models/ngtc_apg.pt"]["median_ratio_to_dfbc"] == pytest.approx(np.median(q / d))
    assert v["ngtc:models/ngtc_apg.pt"]["fraction_target_met"] == pytest.approx(np.mean(q <= 0.6 * d))
    assert not np.allclose(q, d)


def test_neighbours_refuses_an_unknown_controller(tmp_path):
    from quad.experiments import main
    assert main(["neighbours", "--controllers", "dfbc,nope", "--out", str(tmp_path / "n.json")]) == 2
    assert main(["neighbours", "--controllers", ",", "--out", str(tmp_path / "n.json")]) == 2
    assert not (tmp_path / "n.json").exists()


def test_feedforward_bound_searches_every_start_at_every_step_size_and_keeps_the_best_reflown_row():
    from quad.experiments import _feedforward_markdown, feedforward_bound
    res = feedforward_bound(("ver_loop_inf",), inits=(1.0, 0.95), iterations=1, lrs=(2e-3, 5e-4))
    v = res["ver_loop_inf"]
    assert [(r["init_scale"], r["lr"]) for r in v["runs"]] == [(1.0, 2e-3), (0.95, 2e-3), (1.0, 5e-4), (0.95, 5e-4)]
    assert v["best_rmse"] == min(r["rmse"] for r in v["runs"])
    assert v["reachable"] == (v["best_rmse"] <= v["target_rmse"])
    # the search's own RMSE is the float64 re-flight's (the same closed loop, numpy instead of torch)
    assert all(abs(r["rmse"] - r["rmse_search"]) < 1e-6 * (1 + r["rmse"]) for r in v["runs"])
    table = _feedforward_markdown(res).splitlines()
    assert "×0.95, lr 5e-04" in table[2] and table[4].count("→") == 4
