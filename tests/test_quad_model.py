"""Quadrotor model, allocation, DFBC and trajectories."""
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from quad import (DFBC, TRAJECTORIES, BoxAllocator, QuadDynamics, QuadParams, feasibility_ratio, hover_state,
                  lissajous)

P = QuadParams()


def test_hover_is_an_exact_equilibrium_of_plant_and_dfbc():
    dyn, ctl = QuadDynamics(P), DFBC(P)
    x = hover_state(P, (1.0, -2.0, 3.0))
    r = np.zeros(14)
    r[:3] = (1.0, -2.0, 3.0)
    u = ctl.control(x, r)
    assert np.array_equal(u, np.full(4, P.mass * P.gravity / 4))
    assert np.array_equal(dyn.step_numpy(x, u), x)
    xt = torch.as_tensor(x)[None]
    assert torch.equal(dyn.step(xt, ctl(xt, torch.as_tensor(r)[None])), xt)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(1, 6), st.booleans(), st.booleans())
def test_rows_stepped_together_by_the_numpy_plant_each_step_exactly_as_alone(seed, rows, drag, motor_lag):
    """``step_numpy`` on (B, 17) rows is B single steps, bit for bit: random tilted, spinning states and commands
    below 0 and above u_max (the clip), with a shared external force and torque."""
    rng = np.random.default_rng(seed)
    dyn = QuadDynamics(P, drag=drag, motor_lag=motor_lag)
    x = np.concatenate([rng.normal(0, 3, (rows, 6)), rng.normal(0, 1, (rows, 4)), rng.normal(0, 4, (rows, 3)),
                        rng.uniform(-1, 1.3 * P.u_max, (rows, 4))], axis=1)
    x[:, 6:10] /= np.linalg.norm(x[:, 6:10], axis=1, keepdims=True)
    u = rng.uniform(-2.0, 1.5 * P.u_max, (rows, 4))
    f, tau = rng.normal(0, 5, 3), rng.normal(0, 0.05, 3)
    together = dyn.step_numpy(x, u, f_ext=f, tau_ext=tau)
    assert together.shape == (rows, 17)
    assert np.array_equal(together, np.stack([dyn.step_numpy(xi, ui, f_ext=f, tau_ext=tau) for xi, ui in zip(x, u)]))


@pytest.mark.parametrize("rotors, axis, sign", [((0, 1), 11, -1), ((0, 3), 10, +1), ((0, 2), 12, +1)])
def test_allocation_signs_against_the_plant(rotors, axis, sign):
    """Front rotors up → negative pitch rate; left rotors up → positive roll rate; +spin pair → +yaw."""
    dyn = QuadDynamics(P)
    x = hover_state(P)
    u = np.full(4, P.mass * P.gravity / 4)
    u[list(rotors)] += 0.3
    for _ in range(5):
        x = dyn.step_numpy(x, u)
    assert np.sign(x[axis]) == sign and abs(x[axis]) > 1e-3


@settings(max_examples=60)
@given(st.floats(0, 50), st.floats(-2, 2), st.floats(-2, 2), st.floats(-0.4, 0.4))
def test_box_qp_allocation_matches_a_reference_qp_solver(T, tx, ty, tz):
    import cvxpy as cp
    al = BoxAllocator(P.allocation, P.u_max)
    nu = np.array([T, tx, ty, tz])
    u = al.solve(nu)
    assert np.all(u >= 0) and np.all(u <= P.u_max)
    x = cp.Variable(4)
    W = np.diag([1e-3, 10, 10, 0.1])
    prob = cp.Problem(cp.Minimize(cp.quad_form(P.allocation @ x - nu, W)), [x >= 0, x <= P.u_max])
    prob.solve(solver="CLARABEL")
    obj = lambda z: float((P.allocation @ z - nu) @ W @ (P.allocation @ z - nu))  # noqa: E731
    assert obj(u) <= obj(np.clip(x.value, 0, P.u_max)) + 1e-7 * (1 + obj(u))  # never worse than the reference
    assert np.allclose(u, x.value, atol=2e-3)
    ut = al.solve_torch(torch.as_tensor(nu)[None])[0].numpy()
    assert np.allclose(ut, u, atol=1e-9)


def test_clipping_is_not_the_box_qp():
    al = BoxAllocator(P.allocation, P.u_max)
    nu = np.array([40.0, 0.6, -0.4, 0.1])
    W = np.diag([1e-3, 10, 10, 0.1])
    obj = lambda z: float((P.allocation @ z - nu) @ W @ (P.allocation @ z - nu))  # noqa: E731
    clipped = np.clip(np.linalg.solve(P.allocation, nu), 0, P.u_max)
    assert obj(al.solve(nu)) < obj(clipped) - 1e-3


def _closed_loop_numpy(traj, params, T=10.0, mismatch_params=None):
    dyn, ctl = QuadDynamics(mismatch_params or params), DFBC(params)
    x = traj.initial_state(params)
    n = int(round(T / params.dt))
    refs = traj.reference(np.arange(n + 1) * params.dt)
    xs = [x]
    for k in range(n):
        x = dyn.step_numpy(x, ctl.control(x, refs[k]))
        xs.append(x)
    return np.array(xs), refs


def test_torch_and_numpy_paths_agree_over_10_s():
    traj = TRAJECTORIES["hor_loop"]
    xs, refs = _closed_loop_numpy(traj, P)
    dyn, ctl = QuadDynamics(P), DFBC(P)
    x = torch.as_tensor(traj.initial_state(P))[None]
    R = torch.as_tensor(refs)
    err = 0.0
    with torch.no_grad():
        for k in range(len(refs) - 1):
            x = dyn.step(x, ctl(x, R[k][None]))
            err = max(err, float((x[0] - torch.as_tensor(xs[k + 1])).abs().max()))
    assert err <= 1e-9


@pytest.mark.parametrize("name", ["hor_loop", "ver_loop", "lemniscate"])
def test_dfbc_tracks_feasible_trajectories_with_drag(name):
    xs, refs = _closed_loop_numpy(TRAJECTORIES[name], P)
    rmse = np.sqrt(np.mean(np.sum((xs[1:, :3] - refs[1:, :3]) ** 2, axis=1)))
    assert rmse <= 0.3, rmse


@pytest.mark.parametrize("name", list(TRAJECTORIES))
def test_trajectories_start_from_hover_and_have_consistent_derivatives(name):
    traj = TRAJECTORIES[name]
    t = np.linspace(0, 4, 4001)
    s = traj.sample(t)
    assert np.allclose(s["v"][0], 0) and np.allclose(s["a"][0], 0)
    for a, b in (("p", "v"), ("v", "a"), ("a", "j"), ("j", "s")):
        fd = np.gradient(s[a], t, axis=0)[5:-5]
        assert np.allclose(fd, s[b][5:-5], atol=2e-3 * (1 + np.abs(s[b]).max()))


def test_feasibility_ratios_separate_feasible_and_infeasible():
    for name in ("hor_loop", "ver_loop", "lemniscate"):
        assert feasibility_ratio(TRAJECTORIES[name]) <= 0.85, name
        assert feasibility_ratio(TRAJECTORIES[name + "_inf"]) >= 1.1, name


# (peak / u_max, lowest rotor thrust [N]) of Table II's references as required_thrusts gave them when every model
# in models/ was trained (np.gradient of R and Ω on the whole grid); the lowest thrust is set by the torques,
# so it checks the body-rate and angular-acceleration terms as well as the thrust
RECORDED_THRUSTS = {"hor_loop": (0.5988588088834179, 1.7535830767070635), "ver_loop": (0.48318865480425044, -0.12648387120462196),
                    "lemniscate": (0.7354488889633948, -0.7147547469384291),
                    "hor_loop_inf": (1.1773640368420448, 1.7419059005433264),
                    "ver_loop_inf": (1.167108957307787, 1.766420907387596),
                    "lemniscate_inf": (1.1712222931688014, -8.226703526606803)}


@pytest.mark.parametrize("name", sorted(RECORDED_THRUSTS))
def test_required_thrusts_are_the_recorded_ones(name):
    from quad.trajectories import required_thrusts
    thrusts = required_thrusts(TRAJECTORIES[name], P)
    assert thrusts.shape == (2001 - 6, 4)
    peak, lowest = RECORDED_THRUSTS[name]
    assert feasibility_ratio(TRAJECTORIES[name], P) == pytest.approx(peak, rel=1e-12)
    assert thrusts.min() == pytest.approx(lowest, rel=1e-12)


@pytest.mark.parametrize("name", ["hor_loop_inf", "ver_loop_inf", "lemniscate_inf", "infeasible random loop"])
def test_feasible_copy_is_the_largest_shrunk_copy_within_the_ratio_with_the_same_centre_and_phase(name):
    from quad.trajectories import feasible_copy, random_loop, scaled_copy
    traj = TRAJECTORIES[name] if name in TRAJECTORIES else random_loop(1_000_007, P, max_ratio=1.3, min_ratio=1.1)
    copy = feasible_copy(traj, 1.0, P)
    scale = copy.terms[next(i for i, ax in enumerate(copy.terms) if ax)][0][0] / \
        traj.terms[next(i for i, ax in enumerate(traj.terms) if ax)][0][0]
    assert 0.5 < scale < 1.0
    assert 1.0 - 1e-3 < feasibility_ratio(copy, P) <= 1.0
    assert feasibility_ratio(scaled_copy(traj, scale + 1e-3), P) > 1.0  # the largest such copy
    t = np.linspace(0.0, traj.duration, 401)
    a, b = traj.sample(t), copy.sample(t)
    centre = np.asarray(traj.center)
    assert np.allclose(b["p"] - centre, scale * (a["p"] - centre), atol=1e-12)
    assert np.allclose(b["v"], scale * a["v"], atol=1e-12) and np.allclose(b["a"], scale * a["a"], atol=1e-12)
    feasible = TRAJECTORIES["hor_loop"]
    assert feasible_copy(feasible, 1.0, P) is feasible


def test_lissajous_respects_the_filter_and_is_reproducible():
    a, b = lissajous(3), lissajous(3)
    assert a == b and feasibility_ratio(a) <= 1.1


def _random_path(draw_unit, scale):
    """A Lissajous-like path from numbers in [0, 1): amplitudes × ``scale`` spread the thrust ratios."""
    from quad.trajectories import Trajectory
    u = iter(draw_unit)
    terms = tuple(((scale * 6 * next(u), 0.5 + 2 * next(u), 6.28 * next(u)),) for _ in range(3))
    return Trajectory("path", terms, 1.0, 1.0, 10.0, (0.0, 0.0, 2.0), heading="velocity" if next(u) < 0.5 else "fixed")


_unit_numbers = st.lists(st.floats(0.0, 0.999), min_size=10, max_size=10)


@settings(max_examples=15, deadline=None)
@given(paths=st.lists(st.tuples(_unit_numbers, st.floats(0.05, 3.0)), min_size=1, max_size=4),
       rows=st.lists(st.integers(3, 1997), min_size=1, max_size=60, unique=True), drag=st.booleans())
def test_required_thrusts_at_any_rows_of_any_batch_are_the_whole_grids_to_rounding(paths, rows, drag):
    """The screen of the rejection samplers evaluates a few rows of several candidates at once; each value must
    be the one the whole grid of that trajectory alone gives (10 s at 5 ms: rows 3 … 1997), to rounding (the
    allocation's BLAS product may round a lone row differently; the screen's margin is 10⁻⁹)."""
    from quad.trajectories import RATIO_DT, _thrusts_at_rows, required_thrusts
    trajs = [_random_path(u, scale) for u, scale in paths]
    rows = np.sort(rows)
    some = _thrusts_at_rows(trajs, P, RATIO_DT, drag, rows)
    for traj, values in zip(trajs, some):
        whole = required_thrusts(traj, P, drag=drag)
        assert np.abs(values - whole[rows - 3]).max() <= 1e-13 * np.abs(whole).max()


@settings(max_examples=12, deadline=None)
@given(paths=st.lists(st.tuples(_unit_numbers, st.floats(0.05, 3.0)), min_size=1, max_size=40),
       bounds=st.tuples(st.integers(-1, 39), st.integers(0, 39)), inside=st.booleans())
def test_the_screened_sampler_accepts_the_first_candidate_a_plain_scan_accepts_even_at_the_exact_bounds(paths, bounds, inside):
    """Bounds are set to candidates' own ratios (the cases a screen with a margin could get wrong), or just past
    them; the screened scan must accept the same candidate as testing each in turn, or none when none passes."""
    from quad.trajectories import _first_within
    trajs = [_random_path(u, scale) for u, scale in paths]
    ratios = [feasibility_ratio(t, P) for t in trajs]
    lo_at, hi_at = bounds
    low = -np.inf if lo_at < 0 else ratios[lo_at % len(trajs)]
    high = ratios[hi_at % len(trajs)] * (1.0 if inside else 1 - 1e-12)
    plain = next((t for t, r in zip(trajs, ratios) if low <= r <= high), None)
    assert _first_within(iter(trajs), P, low, high) is plain


def _draws_digest(trajs):
    import hashlib
    import json

    def plain(x):
        return [plain(v) for v in x] if isinstance(x, (tuple, list)) else x if isinstance(x, str) else float(x)
    rows = [[t.name, plain(t.terms), float(t.omega), plain(t.center), t.heading, t.description] for t in trajs]
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()[:16]


def test_the_samplers_draw_what_every_recorded_run_drew():
    """Digests of the first eight draws of each family as the samplers drew them before the screen (2026-12-18):
    every checkpoint in models/ was trained and validated on such draws, so a sampler change must not move them."""
    from quad.trajectories import random_loop
    assert _draws_digest([lissajous(i) for i in range(8)]) == "450d78fa18a7f4ea"
    assert _draws_digest([random_loop(i, eight_heading="fixed") for i in range(8)]) == "199e10c233066ef1"
    hard = [random_loop(1_000_000 + i, max_ratio=1.3, min_ratio=1.1, eight_heading="fixed") for i in range(8)]
    assert _draws_digest(hard) == "8a7d40316efd01f9"


def test_random_loops_respect_the_filter_start_at_hover_and_include_inverted_flight():
    from quad.trajectories import random_loop
    inverted = 0
    t = np.linspace(0, 10, 1001)
    for seed in range(12):
        tr = random_loop(seed, max_ratio=0.85)
        assert tr == random_loop(seed, max_ratio=0.85) and feasibility_ratio(tr) <= 0.85
        s = tr.sample(t)
        assert np.allclose(s["p"][0], [0, 0, 2]) and np.allclose(s["v"][0], 0)
        inverted += bool((s["a"][:, 2] < -P.gravity).any())
    assert inverted >= 1  # the point of the family: the Lissajous ranges almost never need it


def test_yaw_not_thrust_makes_velocity_heading_eights_infeasible_and_fixed_heading_eights_keep_psi_zero():
    import dataclasses
    from quad.trajectories import random_loop
    t = np.linspace(0, 10, 1001)
    # seeds whose infeasible draw is a horizontal eight along the velocity (found by drawing 40)
    for seed in (1_000_000, 1_000_004, 1_000_019):
        tr = random_loop(seed, max_ratio=1.3, min_ratio=1.1)
        assert tr == random_loop(seed, max_ratio=1.3, min_ratio=1.1, eight_heading="velocity")   # the old draws
        assert "figure-eight" in tr.description and tr.heading == "velocity" and feasibility_ratio(tr) >= 1.1
        # the same path at ψ ≡ 0 is well inside the rotor limit: the yaw torque at the crossing was the excess
        assert feasibility_ratio(dataclasses.replace(tr, heading="fixed")) < 0.9
    eights = 0
    for seed in range(1_000_000, 1_000_012):
        tr = random_loop(seed, max_ratio=1.3, min_ratio=1.1, eight_heading="fixed")
        assert 1.1 <= feasibility_ratio(tr) <= 1.3
        if "figure-eight" in tr.description:
            eights += 1
            assert tr.heading == "fixed" and np.all(tr.sample(t)["yaw_rate"] == 0)
    assert eights >= 2
    with pytest.raises(ValueError, match="eight_heading"):
        random_loop(0, eight_heading="north")


def test_a_wider_speed_range_draws_faster_loops_beyond_the_limit_and_18_m_s_keeps_the_old_draws():
    """``max_speed`` widens the infeasible loops' speed range; the bound holds on every draw, 18 m/s gives the
    earlier draws, and a wider range does draw loops faster than the old cap (what it is for: Table II's
    5 m horizontal circle needs about 17.5 m/s)."""
    from quad.trajectories import random_loop
    t = np.linspace(0, 10, 1001)
    faster = circles = 0
    for seed in range(1_000_000, 1_000_010):
        assert random_loop(seed, max_ratio=1.3, min_ratio=1.1, max_speed=18.0) == random_loop(seed, max_ratio=1.3, min_ratio=1.1)
        tr = random_loop(seed, max_ratio=1.3, min_ratio=1.1, max_speed=22.0)
        assert 1.1 <= feasibility_ratio(tr) <= 1.3
        if "circle" not in tr.description:
            continue   # an eight's speed varies along it (up to 1.18 × the drawn one at the lobes' tips)
        circles += 1
        speed = np.linalg.norm(tr.sample(t)["v"][len(t) // 2:], axis=1)   # after the start-up ramp: constant
        assert speed.max() <= 22.0 * (1 + 1e-9) and np.ptp(speed) < 1e-6 * speed.max()
        faster += speed.max() > 18.0
    assert circles >= 4 and faster >= 1
    for bad in (3.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="max_speed"):
            random_loop(0, max_speed=bad)


@settings(max_examples=40, deadline=None)
@given(path=st.one_of(st.sampled_from(sorted(TRAJECTORIES)), st.tuples(_unit_numbers, st.floats(0.05, 3.0))),
       times=st.lists(st.floats(0.0, 12.0), min_size=2, max_size=64), pick=st.integers(0, 63))
def test_a_sample_at_one_time_is_bit_identical_whatever_shape_the_time_is_asked_in(path, times, pick):
    """A scalar time, a one-element array, a strided view and a 2-d batch must all give the bits of the same time
    inside a flat array (a step-by-step loop and a batched rollout must fly the same reference; numpy's scalar and
    SIMD routines differ in the last bit on about one time in eight)."""
    traj = TRAJECTORIES[path] if isinstance(path, str) else _random_path(*path)
    t = np.array(times)
    i = pick % len(t)
    whole = traj.sample(t)
    for asked, index in ((t[i], ()), (np.float64(t[i]), ()), (t[i:i + 1], (0,)), (t[::-1], (len(t) - 1 - i,)),
                         (np.repeat(t[None, :], 3, axis=0), (1, i))):
        part = traj.sample(asked)
        assert set(part) == set(whole)
        for key in whole:
            assert np.shape(part[key][index]) == np.shape(whole[key][i])
            assert np.array_equal(part[key][index], whole[key][i]), (key, asked)
    assert np.array_equal(traj.initial_state(P), hover_state(P, tuple(traj.sample(np.zeros(5))["p"][2])))


def test_grid_reference_table_equals_direct_sampling_on_and_off_the_grid():
    from quad.trajectories import GridReference
    traj = TRAJECTORIES["lemniscate_inf"]
    table = GridReference(lambda tr, t: tr.reference(t), P.dt)
    for t in (0.0, 0.01 * 371, 9.99, 10.0, 0.0137, 12.5):
        assert np.array_equal(table(traj, t), traj.reference(np.array([t]))[0])
    other = TRAJECTORIES["hor_loop"]
    assert np.array_equal(table(other, 1.0), other.reference(np.array([1.0]))[0])  # new trajectory, new table


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.floats(0.0, 3.0))
def test_generated_c_dfbc_and_model_agree_with_the_numpy_path(seed, spread):
    """Random states (tumbling, inverted, saturating wrenches included) and random a_Q: the traced
    generated C must give the numpy answer to rounding, on the same active set of the allocation."""
    dfbc, model = DFBC(P), QuadDynamics(P, drag=False, motor_lag=True)
    fast_dfbc, fast_model = _fast_pair()
    g = np.random.default_rng(seed)
    traj = TRAJECTORIES[["hor_loop_inf", "ver_loop", "lemniscate_inf"][seed % 3]]
    r = traj.reference(np.array(g.uniform(0, 10)))
    x = traj.initial_state(P) + spread * g.normal(size=17)
    x[0:3] = r[0:3] + spread * g.normal(size=3)
    x[6:10] /= np.linalg.norm(x[6:10])
    x[13:17] = np.clip(x[13:17], 0, P.u_max)
    a = 5 * spread * g.normal(size=3)
    u_np, u_c = dfbc.control(x, r, a), fast_dfbc.control(x, r, a)
    assert np.allclose(u_c, u_np, rtol=0, atol=1e-9 * P.u_max), (u_c, u_np)
    assert np.allclose(fast_model.step(x, u_np), model.step_numpy(x, u_np), rtol=0, atol=1e-12)


_MODELS = {}


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(1, 140), st.booleans(), st.booleans(), st.floats(0.0, 3.0))
def test_a_batch_without_gradient_steps_through_generated_c_as_the_torch_step_would(seed, batch, drag, lag, spread):
    """Flights without gradient step a float64 batch through generated C of the same expression, in chunks of 64
    and 8 rows (a batch of any size, padded): tumbling states, commands beyond the rotor limits, per-row or
    constant external force and torque — the answer is torch's to rounding. With a gradient asked for, or
    ``use_generated_c`` off, the step stays in torch; a pickled model rebuilds its functions."""
    import pickle
    first = (drag, lag) not in _MODELS
    model = _MODELS.setdefault((drag, lag), QuadDynamics(P, drag=drag, motor_lag=lag))   # builds its C once
    g = torch.Generator().manual_seed(seed)
    x = hover_state(P, batch=batch) + spread * torch.randn(batch, 17, generator=g, dtype=torch.float64)
    x[:, 6:10] = x[:, 6:10] / torch.linalg.norm(x[:, 6:10], dim=1, keepdim=True)
    u = 12 * torch.rand(batch, 4, generator=g, dtype=torch.float64) - 2
    force = 10 * torch.randn(batch, 3, generator=g, dtype=torch.float64)
    for f_ext, tau_ext in ((None, None), (force, (0.02, -0.01, 0.005))):
        with torch.no_grad():
            fast = model.step(x, u, f_ext=f_ext, tau_ext=tau_ext)
        model.use_generated_c = False
        with torch.no_grad():
            slow = model.step(x, u, f_ext=f_ext, tau_ext=tau_ext)
        model.use_generated_c = True
        assert fast.shape == (batch, 17) and fast.dtype == torch.float64
        assert torch.allclose(fast, slow, rtol=0, atol=1e-12), float((fast - slow).abs().max())
    assert model._batched_c_applies(x, u, force, (0.0, 0.0, 0.0))   # the comparison above did use the C path
    xg = x.clone().requires_grad_()
    assert not model._batched_c_applies(xg, u, force, (0.0, 0.0, 0.0))
    model.step(xg, u).sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()
    if first:   # a copy rebuilds its C from the cache (~1 s): once per model kind, not per example
        again = pickle.loads(pickle.dumps(model))
        with torch.no_grad():
            assert torch.equal(again.step(x, u), model.step(x, u))


def test_a_gradient_function_builds_its_vector_jacobian_product_on_the_first_backward_only(tmp_path, monkeypatch):
    """A flight without gradient never compiles the backward (DFBC's is ~45 s of gcc); the first backward builds
    it, and its gradient is the expression's."""
    import casadi as ca
    from quad.codegen import BatchedGradientFunction
    monkeypatch.setenv("NGTC_CACHE_DIR", str(tmp_path))
    x, k = ca.SX.sym("x", 2), ca.SX.sym("k", 1)
    f = BatchedGradientFunction(ca.Function("cubed", [x, k], [k * x ** 3]), wrt=(0,), kind="lazy", chunk=4)
    xb = torch.tensor([[1.0, -2.0], [0.5, 3.0], [2.0, 1.0]], dtype=torch.float64, requires_grad=True)
    kb = torch.tensor([[2.0], [1.0], [-1.0]], dtype=torch.float64)
    built = lambda: sorted(p.name for p in (tmp_path / "lazy").glob("*/*.so"))
    with torch.no_grad():
        y = f(xb, kb)
    assert torch.equal(y, kb * xb.detach() ** 3) and built() == ["map4_cubed_fwd.so"]
    f(xb, kb).sum().backward()
    assert built() == ["map4_cubed_fwd.so", "map4_cubed_vjp.so"]
    assert torch.allclose(xb.grad, 3 * kb * xb.detach() ** 2, rtol=1e-14, atol=0)


def test_a_gradient_function_without_gradient_gives_the_bits_of_its_autograd_forward_for_any_batch(tmp_path, monkeypatch):
    """The no-gradient call writes rows straight into the generated function's inputs (no copies kept): for batches
    that fill a chunk, leave it short or span several, with a shared (1, size) row, it gives the bits of the
    autograd forward; an input whose row count is neither the batch's nor one is refused."""
    import casadi as ca
    from quad.codegen import BatchedGradientFunction
    monkeypatch.setenv("NGTC_CACHE_DIR", str(tmp_path))
    x, k = ca.SX.sym("x", 2), ca.SX.sym("k", 1)
    f = BatchedGradientFunction(ca.Function("shared", [x, k], [ca.sin(k * x) + x[0] * x[1]]), wrt=(0,), kind="nograd",
                                chunk=4)
    g = torch.Generator().manual_seed(3)
    for batch in (1, 3, 4, 5, 9):
        xb = torch.randn(batch, 2, generator=g, dtype=torch.float64)
        for kb in (torch.randn(batch, 1, generator=g, dtype=torch.float64), torch.tensor([[0.7]], dtype=torch.float64)):
            with torch.no_grad():
                fast = f(xb, kb)
            with_graph = f(xb.clone().requires_grad_(), kb).detach()
            assert torch.equal(fast, with_graph) and fast.shape == (batch, 2)
            assert torch.allclose(fast, torch.sin(kb * xb) + (xb[:, :1] * xb[:, 1:]), rtol=1e-15, atol=1e-15)
    with torch.no_grad(), pytest.raises(ValueError, match="shared row"):
        f(torch.zeros(5, 2, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(1, 70), st.booleans(), st.booleans(), st.floats(0.0, 3.0),
       st.sampled_from([torch.float64, torch.float32]), st.floats(0.0, 1.5))
def test_a_batch_with_gradient_steps_and_back_propagates_through_generated_c_as_torch_would(
        seed, batch, drag, lag, spread, dtype, drag_scale):
    """Training rollouts step through generated C of the same expression and back-propagate through its
    reverse-mode product: tumbling states, commands beyond the rotor limits and exactly on them (a saturated
    allocation's output), per-row or constant externals, any drag values (one compiled pair serves them all,
    as the training plant's drag randomisation needs). State, ∂/∂x and ∂/∂u must be torch's in float64 (to
    rounding); a float32 batch is evaluated in float64 and rounded once, so it is torch's float64 answer on the
    same float32 inputs to float32 rounding."""
    from dataclasses import replace

    from quad.dynamics import _gradient_function
    params = replace(P, drag=tuple(drag_scale * d for d in P.drag), drag_h=drag_scale * P.drag_h)
    model = QuadDynamics(params, drag=drag, motor_lag=lag)
    assert _gradient_function(model) is _gradient_function(QuadDynamics(P, drag=drag, motor_lag=lag))
    g = torch.Generator().manual_seed(seed)
    x = hover_state(P, batch=batch) + spread * torch.randn(batch, 17, generator=g, dtype=torch.float64)
    x[:, 6:10] = x[:, 6:10] / torch.linalg.norm(x[:, 6:10], dim=1, keepdim=True)
    u = 12 * torch.rand(batch, 4, generator=g, dtype=torch.float64) - 2
    u[0, 0], u[-1, -1] = P.u_max, 0.0   # on the clip's bounds, where torch's derivative is 1
    force = 10 * torch.randn(batch, 3, generator=g, dtype=torch.float64)
    weights = torch.randn(batch, 17, generator=g, dtype=torch.float64)
    for f_ext, tau_ext in ((None, None), (force, (0.02, -0.01, 0.005))):
        answers = []
        for use_c, dt in ((True, dtype), (False, torch.float64)):
            model.use_generated_c = use_c
            # torch's answer in float64 on the same (rounded) inputs: only the output's rounding may differ
            xg, ug = (t.to(dtype).to(dt).clone().requires_grad_() for t in (x, u))
            fe = f_ext.to(dtype).to(dt) if f_ext is not None else None
            assert (model._generated_gradient(xg, ug, *model._externals(fe, tau_ext)) is not None) == use_c
            xn = model.step(xg, ug, f_ext=fe, tau_ext=tau_ext)
            assert xn.dtype == dt and xn.shape == (batch, 17)
            (xn * weights.to(dt)).sum().backward()
            answers.append([t.detach().to(torch.float64) for t in (xn, xg.grad, ug.grad)])
        model.use_generated_c = True
        tol = 1e-12 if dtype == torch.float64 else 2e-6
        for name, c, t in zip(("state", "d/dx", "d/du"), *answers):
            scale = 1.0 + float(t.abs().max())
            assert float((c - t).abs().max()) <= tol * scale, (name, float((c - t).abs().max()))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2 ** 31 - 1), st.integers(1, 40), st.floats(0.0, 2.0), st.floats(0.0, 20.0),
       st.sampled_from([torch.float64, torch.float32]), st.booleans())
def test_dfbc_with_gradient_runs_and_back_propagates_through_generated_c_as_torch_would(
        seed, batch, spread, a_size, dtype, with_a):
    """A batch whose state or a_Q asks for a gradient runs DFBC (wrench and the 81-set allocation) through
    generated C and its reverse-mode product: states off the reference and tumbling, a_Q up to 20 m/s² (most
    rows saturate rotors, so the allocation's active sets other than the free one carry the gradient), a_Q
    absent. Command, ∂/∂x and ∂/∂a must be torch's (float64 to rounding; float32 to float32 rounding of torch's
    float64 answer on the same float32 inputs). Without a gradient a float64 batch takes the C forward too (the same
    command to rounding), a float32 one stays in torch; with ``use_generated_c`` off every batch stays in torch."""
    dfbc = DFBC(P)
    g = torch.Generator().manual_seed(seed)
    traj = TRAJECTORIES[["hor_loop_inf", "ver_loop_inf", "lemniscate_inf", "hor_loop"][seed % 4]]
    r = torch.as_tensor(traj.reference(10 * torch.rand(batch, generator=g, dtype=torch.float64).numpy()))
    x = torch.as_tensor(np.stack([traj.initial_state(P)] * batch)) + spread * torch.randn(batch, 17, generator=g,
                                                                                             dtype=torch.float64)
    x[:, :3] = r[:, :3] + spread * torch.randn(batch, 3, generator=g, dtype=torch.float64)
    x[:, 6:10] = x[:, 6:10] / torch.linalg.norm(x[:, 6:10], dim=1, keepdim=True)
    a = a_size * torch.randn(batch, 3, generator=g, dtype=torch.float64)
    weights = torch.randn(batch, 4, generator=g, dtype=torch.float64)
    answers = []
    for use_c, dt in ((True, dtype), (False, torch.float64)):
        dfbc.use_generated_c = use_c
        # torch's answer in float64 on the same (rounded) inputs: only the output's rounding may differ
        xg, ag = (t.to(dtype).to(dt).clone().requires_grad_() for t in (x, a))
        rg = r.to(dtype).to(dt)
        assert (dfbc._generated(xg, rg, ag if with_a else None) is not None) == use_c
        u = dfbc(xg, rg, ag if with_a else None)
        assert u.dtype == dt and u.shape == (batch, 4)
        (u * weights.to(dt)).sum().backward()
        answers.append([t.detach().to(torch.float64) for t in (u, xg.grad, ag.grad if with_a else torch.zeros(1))])
    tol = 1e-11 if dtype == torch.float64 else 2e-6
    for name, c, t in zip(("command", "d/dx", "d/da"), *answers):
        scale = 1.0 + float(t.abs().max())
        assert float((c - t).abs().max()) <= tol * scale, (name, float((c - t).abs().max()))
    # without a gradient: float64 through the C forward (flights, teacher labels), the same command to rounding;
    # float32 stays torch's float32 arithmetic; use_generated_c off keeps torch
    dfbc.use_generated_c = True
    with torch.no_grad():
        assert dfbc._generated(x, r, a) is not None and dfbc._generated(x.float(), r.float(), a.float()) is None
        flown = dfbc(x, r, a if with_a else None)
        dfbc.use_generated_c = False
        assert dfbc._generated(x, r, a) is None
        reference = dfbc(x, r, a if with_a else None)
    scale = 1.0 + float(reference.abs().max())
    assert float((flown - reference).abs().max()) <= 1e-11 * scale
    assert dfbc._generated(x, r, a) is None   # off stays off, gradient or not


_FAST = {}


def _fast_pair():
    if not _FAST:
        _FAST["pair"] = (DFBC(P).compiled(), QuadDynamics(P, drag=False, motor_lag=True).compiled())
    return _FAST["pair"]


def test_generated_c_allocation_reaches_saturated_active_sets():
    """The wrenches above must actually saturate rotors, or the agreement says nothing about the
    81-set selection in generated C."""
    fast, _ = _fast_pair()
    dfbc = DFBC(P)
    x = hover_state(P)
    saturated = 0
    for a in ([0, 0, 40.0], [30.0, 0, 0], [0, -30.0, -5.0], [0, 0, -9.0]):
        r = np.zeros(14)
        u_c, u_np = fast.control(x, r, np.array(a)), dfbc.control(x, r, np.array(a))
        assert np.allclose(u_c, u_np, atol=1e-9)
        saturated += bool(np.any((u_np <= 0) | (u_np >= P.u_max)))
    assert saturated >= 2


@settings(max_examples=6, deadline=None)
@given(st.sampled_from(["lissajous", "loop_velocity", "loop_fixed", "hor_loop_inf", "lemniscate_inf", "ver_loop"]),
       st.integers(0, 10_000))
def test_the_mirror_image_reflects_the_reference_and_dfbc_flies_it_as_the_reflection_of_the_original(kind, seed):
    from quad.distill import fly, _controller
    from quad.train import _reference_tensor
    from quad.ngtc import mirror_feature_matrix
    from quad.trajectories import mirrored, random_loop
    traj = (lissajous(seed, P) if kind == "lissajous" else
            random_loop(seed, P, eight_heading=kind[5:]) if kind.startswith("loop") else TRAJECTORIES[kind])
    m = mirrored(traj)
    t = np.linspace(0.0, 10.0, 201)
    a, b = traj.sample(t), m.sample(t)
    flip = np.array([1.0, -1.0, 1.0])
    for key in ("p", "v", "a", "j", "s"):
        assert np.allclose(b[key], a[key] * flip, atol=1e-9)
    assert np.allclose(np.cos(b["yaw"]), np.cos(a["yaw"])) and np.allclose(np.sin(b["yaw"]), -np.sin(a["yaw"]))
    assert np.allclose(b["yaw_rate"], -a["yaw_rate"], atol=1e-9)
    assert mirrored(m).terms == traj.terms and mirrored(m).center == traj.center
    # the closed loop under DFBC is the reflection of the original (the vehicle is symmetric), 3 s with drag
    refs = _reference_tensor([traj, m], P)[:, :301]
    x0 = torch.as_tensor(np.stack([traj.initial_state(P), m.initial_state(P)]))
    v, _, rmse = fly(_controller("zero", P), refs, x0, QuadDynamics(P, drag=True, motor_lag=True))
    assert abs(float(rmse[0] - rmse[1])) < 1e-9 * (1.0 + float(rmse[0])) and float(rmse[0]) > 1e-3
    # step by step: Q's features (the surprise — the state's reflection, mirror_state_matrix — and the window)
    # along the mirror image are the reflection of the original's; a wrong sign or rotor swap breaks this
    M = torch.as_tensor(mirror_feature_matrix(), dtype=torch.float32)
    assert float(v[0].abs().max()) > 0.02   # features far above the tolerance below (a gentle Lissajous: 0.089)
    assert torch.allclose(v[1], v[0] @ M.T, atol=1e-4, rtol=1e-4)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10 ** 6), st.booleans())
def test_the_vehicle_is_symmetric_under_the_mirror_state_matrix(seed, with_force):
    # one RK4 step with drag from a random state: step(S x, Π u, M f, −M τ) = S step(x, u, f, τ), Π the rotor
    # swap of S; a wrong sign of a quaternion or rate component, or a wrong rotor pair, breaks it
    from quad.dynamics import mirror_state_matrix
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.normal(0, 3, 3), rng.normal(0, 8, 3), rng.normal(size=4), rng.normal(0, 5, 3),
                        rng.uniform(0, P.u_max, 4)])
    x[6:10] /= np.linalg.norm(x[6:10])
    u = rng.uniform(0, P.u_max, 4)
    f, tau = (rng.normal(0, 5, 3), rng.normal(0, 0.05, 3)) if with_force else (np.zeros(3), np.zeros(3))
    S, flip = mirror_state_matrix(), np.array([1.0, -1.0, 1.0])
    plant = QuadDynamics(P, drag=True, motor_lag=True)
    a = plant.step_numpy(x, u, f_ext=f, tau_ext=tau)
    b = plant.step_numpy(S @ x, u[[1, 0, 3, 2]], f_ext=flip * f, tau_ext=-flip * tau)
    assert np.allclose(b, S @ a, atol=1e-10 * (1 + np.abs(a).max()))
    assert not np.allclose(S @ a, a)   # the reflection is not the identity on this state


def test_mismatches_change_only_what_they_name_and_zero_drag_is_the_drag_free_plant():
    """Every named mismatch differs from the nominal parameters in the fields its name says, and only there; the
    drag rows scale all drag coefficients; ``drag_x0`` flies exactly as the drag-free model (the comparison the
    channels experiment makes in a drag-free plant)."""
    from dataclasses import asdict

    from quad import MISMATCHES, apply_mismatch
    nominal = asdict(P)
    expected = {"none": set(), "drag_x1.5": {"drag", "drag_h"}, "drag_x0.5": {"drag", "drag_h"},
                "drag_x0": {"drag", "drag_h"}, "tau_x1.3": {"tau_mot"}, "mass_x0.7": {"mass"}, "mass_x1.3": {"mass"},
                "force_10N": {"external_force"}, "force_15N": {"external_force"},
                "force_15N_window": {"external_force", "external_force_window"}}
    assert set(MISMATCHES) == set(expected)
    for name, fields in expected.items():
        changed = {k for k, v in asdict(apply_mismatch(P, name)).items() if v != nominal[k]}
        assert changed == fields, name
    for name, k in (("drag_x1.5", 1.5), ("drag_x0.5", 0.5), ("drag_x0", 0.0)):
        m = apply_mismatch(P, name)
        assert m.drag == pytest.approx(tuple(k * d for d in P.drag)) and m.drag_h == pytest.approx(k * P.drag_h)
    rng = np.random.default_rng(0)
    zero, free = QuadDynamics(apply_mismatch(P, "drag_x0"), drag=True), QuadDynamics(P, drag=False)
    with_drag = QuadDynamics(P, drag=True)
    for _ in range(5):
        x = hover_state(P)
        x[3:6] = rng.uniform(-15, 15, 3)   # fast, where drag matters
        u = rng.uniform(0, P.u_max, 4)
        assert np.allclose(zero.step_numpy(x, u), free.step_numpy(x, u), rtol=0, atol=1e-12)
        assert not np.allclose(with_drag.step_numpy(x, u), free.step_numpy(x, u), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="unknown mismatch"):
        apply_mismatch(P, "drag_x2")
