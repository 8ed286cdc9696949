"""Youla / Q-augmentation: exact properties, linear-theory cross-checks, contraction, training."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import ren
import youla
from contraction.empirical import alpha_for_beta, log_growth_envelope
from youla.plants import LinearPlant, Pendulum


def _pendulum_loop(q_model, nominal=None, plant=None):
    plant = plant or Pendulum()
    ctrl = youla.YoulaController(plant.base_controller(), nominal or plant, q_model)
    return plant, ctrl


def _random_ren(seed, bias=False, **kw):
    # its own generator: the global RNG's state depends on which tests ran before (the doctests draw from it)
    m = ren.LipschitzREN(2, 4, 8, 1, gamma=kw.pop("gamma", 3.0), bias=bias, seed=seed, dtype=torch.float64, **kw)
    g = torch.Generator().manual_seed(seed + 7919)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return m


def test_zero_operator_reproduces_the_base_loop_exactly():
    plant = Pendulum()
    base = plant.base_controller()
    ctrl = youla.YoulaController(base, plant, youla.ZeroOperator(2, 1))
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(5, 2, generator=g, dtype=torch.float64)
    d = torch.randn(5, 40, 2, generator=g, dtype=torch.float64) * 0.01
    ro = youla.closed_loop_rollout(plant, ctrl, x0, 40, disturbances=d)
    x = x0
    for t in range(40):
        u = base(x, None)
        assert torch.equal(ro.u[:, t], u)
        x = plant.step(x, u, d[:, t])
        assert torch.equal(ro.x[:, t + 1], x)


def test_a_q_whose_sizes_cannot_fit_the_loop_is_refused_when_the_controller_is_built():
    # the pendulum: n = 2 states, m = 1 input, a base controller that takes Q's output outside (added to u)
    plant = Pendulum()
    op = lambda m, p: youla.RENOperator(ren.LipschitzREN(m, 3, 4, p, gamma=1.0, seed=0, dtype=torch.float64))  # noqa: E731
    with pytest.raises(ValueError, match="input_dim is 3, but it sees the surprise, 2 wide"):
        youla.YoulaController(plant.base_controller(), plant, op(3, 1))
    with pytest.raises(ValueError, match="output_dim is 2, but it is added to the command, 1 wide"):
        youla.YoulaController(plant.base_controller(), plant, op(2, 2))
    # what the sizes cannot tell is left to the user's features: a 3-wide Q behind features of width 3 flies
    ctrl = youla.YoulaController(plant.base_controller(), plant, op(3, 1),
                                 features=lambda s, r: torch.cat([s, s[..., :1]], dim=-1))
    assert youla.closed_loop_rollout(plant, ctrl, torch.zeros(2, 2, dtype=torch.float64), 5).x.shape == (2, 6, 2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_perfect_model_without_disturbance_gives_zero_surprise_and_base_input(seed):
    q = youla.RENOperator(_random_ren(seed))
    plant, ctrl = _pendulum_loop(q)
    x0 = torch.randn(6, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    with torch.no_grad():
        ro = youla.closed_loop_rollout(plant, ctrl, x0, 60)
    assert torch.all(ro.surprise == 0)
    base = plant.base_controller()
    for t in range(60):
        assert torch.equal(ro.u[:, t], base(ro.x[:, t], None))


def test_biases_break_the_zero_surprise_property():
    """The property needs Q(0, 0) = 0: a REN with biases moves u even with nothing surprising."""
    m = _random_ren(0, bias=True)
    with torch.no_grad():
        m.by.fill_(0.5)
    plant, ctrl = _pendulum_loop(youla.RENOperator(m))
    with torch.no_grad():
        ro = youla.closed_loop_rollout(plant, ctrl, torch.zeros(1, 2, dtype=torch.float64), 5)
    assert ro.u.abs().max() > 0.1


def _linear_setup():
    plant = LinearPlant([[0.0, 1.0], [-1.0, -0.2]], [[0.0], [1.0]], dt=0.1)
    base = plant.lqr(np.eye(2), np.eye(1))
    return plant, base


def _linear_q(seed, scale):
    m = ren.ContractingREN(2, 3, 0, 1, bias=False, seed=seed, dtype=torch.float64)  # q = 0: a linear system
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(scale)
    return m


def _python_control_closed_loop(plant, base, q_model):
    """Closed loop d → x built and simulated with python-control (Ĝ = G, so Q sees d_{t−1})."""
    import control
    E = q_model.explicit(torch.float64).numpy()
    Aq, Bq, Cq, Dq = E["A"], E["B2"], E["C2"], E["D22"]
    Ak, Bk, Ck, Dk = base.matrices()
    n, nk, nq = 2, Ak.shape[0], Aq.shape[0]
    A, B = plant.A, plant.B
    Z = np.zeros
    # states [x, ξ_k, ξ_q, z]: ξ_k the base controller's state, ξ_q Q's, z = d_{t−1} (delay);
    # u = D_k x + C_k ξ_k + C_q ξ_q + D_q z
    Acl = np.block([[A + B @ Dk, B @ Ck, B @ Cq, B @ Dq], [Bk, Ak, Z((nk, nq)), Z((nk, n))],
                    [Z((nq, n + nk)), Aq, Bq], [Z((n, n + nk + nq)), Z((n, n))]])
    Bcl = np.vstack([np.eye(n), Z((nk + nq, n)), np.eye(n)])
    Ccl = np.hstack([np.eye(n), Z((n, nk + nq + n))])
    return control.ss(Acl, Bcl, Ccl, np.zeros((n, n)), plant.dt)


def _python_control_observer_loop(plant, base, observer, q_model):
    """Closed loop d → x under output feedback, built in python-control (Ĝ = G, x_0 = 0, prior x̂ = 0): states
    [x, p, ξ_q], p_t = A x̂_{t−1} + B u_{t−1} the prediction, x̂_t = (I − LC) p_t + LC x_t, Q's input
    s_t = LC (x_t − p_t), u_t = −K x̂_t + C_q ξ_q + D_q s_t."""
    import control
    E = q_model.explicit(torch.float64).numpy()
    Aq, Bq, Cq, Dq = E["A"], E["B2"], E["C2"], E["D22"]
    A, B, K, LC = plant.A, plant.B, base.K, observer.L @ observer.C
    n, nq = A.shape[0], Aq.shape[0]
    I_n = np.eye(n)
    # x̂ = H [x; p], s = S [x; p], u = U [x; p; ξ_q]
    H, S = np.hstack([LC, I_n - LC]), np.hstack([LC, -LC])
    U = np.hstack([-K @ H + Dq @ S, Cq])
    Acl = np.vstack([np.hstack([A, np.zeros((n, n)), np.zeros((n, nq))]) + B @ U,
                     np.hstack([A @ H, np.zeros((n, nq))]) + B @ U,
                     np.hstack([Bq @ S, Aq])])
    Bcl = np.vstack([I_n, np.zeros((n + nq, n))])
    Ccl = np.hstack([I_n, np.zeros((n, n + nq))])
    return control.ss(Acl, Bcl, Ccl, np.zeros((n, n)), plant.dt)


@settings(max_examples=15)
@given(st.integers(0, 10 ** 6), st.floats(0.2, 3.0), st.sampled_from(["static gain", "integral action",
                                                                      "output feedback"]))
def test_linear_closed_loop_is_stable_and_matches_python_control(seed, scale, kind):
    import control
    plant, base = _linear_setup()
    if kind == "integral action":   # a base controller with a state of its own
        base = plant.lqi(np.eye(2), np.eye(1), [[1.0, 0.0]], [[2.0]])
    qm = _linear_q(seed, scale)
    if kind == "output feedback":   # the position alone measured: Youla's theorem, every stable Q keeps it stable
        observer = plant.kalman([[1.0, 0.0]], 0.01 * np.eye(2), [[1e-3]])
        sys_cl = _python_control_observer_loop(plant, base, observer, qm)
    else:
        sys_cl = _python_control_closed_loop(plant, base, qm)
    assert np.all(np.abs(sys_cl.poles()) < 1)  # stable for every drawn contracting Q
    ctrl = youla.YoulaController(base, plant, youla.RENOperator(qm))
    if kind == "output feedback":
        ctrl = youla.OutputFeedback(ctrl, observer)
    g = np.random.default_rng(seed)
    T = 50
    d = g.standard_normal((T, 2)) * 0.1
    with torch.no_grad():
        ro = youla.closed_loop_rollout(plant, ctrl, torch.zeros(1, 2, dtype=torch.float64), T,
                                       disturbances=torch.as_tensor(d)[None])
    resp = control.forced_response(sys_cl, T=np.arange(T) * plant.dt, U=d.T)
    # python-control's output at step t is the state before d_t is applied
    assert np.allclose(ro.x[0, :T].numpy(), np.asarray(resp.outputs).T, atol=1e-10)


def test_a_base_controller_with_a_state_flies_as_written_by_hand_deploys_and_q_cannot_move_its_surprise():
    plant, _ = _linear_setup()
    base = plant.lqi(np.eye(2), np.eye(1), [[1.0, 0.0]], [[2.0]])
    Ak, Bk, Ck, Dk = base.A_k, base.B_k, base.C_k, base.D_k
    assert Ak.shape == (1, 1) and base.state_dim == 1
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(4, 2, generator=g, dtype=torch.float64)
    d = torch.randn(4, 60, 2, generator=g, dtype=torch.float64) * 0.05
    refs = torch.randn(4, 60, 2, generator=g, dtype=torch.float64)
    # Q ≡ 0: exactly the base loop, written here by hand on numpy (the integrator of the position error)
    ctrl = youla.YoulaController(base, plant, youla.ZeroOperator(2, 1))
    with torch.no_grad():
        ro = youla.closed_loop_rollout(plant, ctrl, x0, 60, refs=refs, disturbances=d)
    x, xi = x0.numpy(), np.zeros((4, 1))
    for t in range(60):
        e = x - refs[:, t].numpy()
        u = xi @ Ck.T + e @ Dk.T
        xi = xi @ Ak.T + e @ Bk.T
        assert np.allclose(ro.u[:, t].numpy(), u, atol=1e-12)
        x = x @ plant.A.T + u @ plant.B.T + d[:, t].numpy()
        assert np.allclose(ro.x[:, t + 1].numpy(), x, atol=1e-12)
    # with the nominal model exact, the surprise is the disturbance whatever Q does: a Q of large gain and the
    # zero Q see the same surprises, though they fly apart (the Youla property, with the base state in the loop)
    q = youla.RENOperator(_random_ren(1, gamma=30.0))
    with torch.no_grad():
        ro_q = youla.closed_loop_rollout(plant, youla.YoulaController(base, plant, q), x0, 60, refs=refs,
                                         disturbances=d)
    assert (ro_q.x - ro.x).abs().max() > 1e-2
    assert torch.allclose(ro_q.surprise, ro.surprise, atol=1e-12)
    assert torch.allclose(ro.surprise[:, 1:], d[:, :-1], atol=1e-12)
    # integral action: under a constant push the static LQR keeps an offset in the position, the base with a state
    # does not
    push = torch.tensor([0.0, 0.02], dtype=torch.float64).expand(1, 400, 2)
    lqr = youla.YoulaController(plant.lqr(np.eye(2), np.eye(1)), plant, youla.ZeroOperator(2, 1))
    with torch.no_grad():
        offset = [youla.closed_loop_rollout(plant, c, torch.zeros(1, 2, dtype=torch.float64), 400,
                                            disturbances=push).x[0, -1, 0].abs().item() for c in (lqr, ctrl)]
    assert offset[0] > 1e-2 and offset[1] < 1e-8, offset
    # deployed, one instance at a time, the same commands; a staged deployment is not offered (its compiled
    # command has no base state), so the plain one runs; the static command refuses, naming base_step
    calls = []
    dep = youla.YoulaController(base, plant.__class__(plant.A * 1.01, plant.B, discrete=True), q).deploy(
        stage_compiler=lambda *a: calls.append(a), sizes=(2, 2, 1))
    assert type(dep) is youla.DeployedController and calls == []
    ctrl_m = dep.controller
    st_, step = ctrl_m.initial_state(1, torch.float64), ctrl_m.step_fn(torch.float64)
    xt = np.array([0.5, -0.3])
    for t in range(30):
        r = refs[0, t].numpy()
        u_np = dep(xt, r)
        with torch.no_grad():
            st_, u_t = step(st_, torch.as_tensor(xt)[None], torch.as_tensor(r)[None])
        assert np.allclose(u_np, u_t[0].numpy(), atol=1e-13)
        xt = plant.step(torch.as_tensor(xt)[None], torch.as_tensor(u_np)[None])[0].numpy()
    assert st_.base_state.abs().max() > 0
    dep.reset()
    assert np.allclose(dep(np.array([0.5, -0.3]), refs[0, 0].numpy()),
                       youla.YoulaController(base, plant, q).deploy()(np.array([0.5, -0.3]), refs[0, 0].numpy()))
    with pytest.raises(TypeError, match="base_step"):
        ctrl.command(x0, None, torch.zeros(4, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="do not fit"):
        youla.plants.LinearDynamicFeedback(np.eye(2), np.ones((1, 2)), np.ones((1, 2)), np.ones((1, 2)))
    with pytest.raises(ValueError, match="columns"):
        plant.lqi(np.eye(2), np.eye(1), [[1.0, 0.0, 0.0]], [[1.0]])


@pytest.mark.parametrize("theta", [0.0, 0.3, 1.0, 1.7])
def test_closed_loop_response_is_affine_in_q(theta):
    plant, base = _linear_setup()
    q1, q2 = youla.RENOperator(_linear_q(1, 1.0)), youla.RENOperator(_linear_q(2, 2.0))
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(4, 2, generator=g, dtype=torch.float64)
    d = torch.randn(4, 60, 2, generator=g, dtype=torch.float64) * 0.1

    def run(op):
        with torch.no_grad():
            return youla.closed_loop_rollout(plant, youla.YoulaController(base, plant, op), x0, 60, disturbances=d).x

    mix = run(youla.ParallelOperator([q1, q2], [theta, 1 - theta]))
    assert torch.allclose(mix, theta * run(q1) + (1 - theta) * run(q2), atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_nonlinear_loop_with_random_contracting_q_is_contracting(seed):
    """Twin closed loops (plant state and Q state perturbed) sharing the disturbance converge."""
    q = youla.RENOperator(_random_ren(seed, gamma=5.0))
    plant, ctrl = _pendulum_loop(q, nominal=Pendulum(mass=1.2))  # mismatch: Q is in the loop
    g = torch.Generator().manual_seed(seed)
    B, T = 64, 300
    x0 = torch.randn(B, 2, generator=g, dtype=torch.float64)
    d = torch.randn(B, T, 2, generator=g, dtype=torch.float64) * 0.02
    step = ctrl.step_fn(torch.float64)
    joint = []
    for pert in (0.0, 1.0):
        st_ = ctrl.initial_state(B, torch.float64)
        st_.q_state = st_.q_state + pert * torch.randn(B, 4, generator=g, dtype=torch.float64)
        x = x0 + pert * 0.3 * torch.randn(B, 2, generator=g, dtype=torch.float64)
        traj = []
        with torch.no_grad():
            for t in range(T):
                traj.append(torch.cat([x, st_.q_state], 1))
                st_, u = step(st_, x, None)
                x = plant.step(x, u, d[:, t])
        joint.append(torch.stack(traj, 1))
    dist = torch.linalg.norm(joint[0] - joint[1], dim=2).numpy()
    M = log_growth_envelope(dist)
    assert dist[:, -1].max() < 1e-3 * dist[:, 0].min()
    assert alpha_for_beta(M, 10.0 * math.exp(M.max())) < 0.999  # a (β, α) fit with α < 1 exists


def test_small_gain_check_sees_the_mismatch_channel():
    q = youla.RENOperator(_random_ren(0, gamma=2.0))
    plant, ctrl = _pendulum_loop(q)
    x0 = torch.randn(8, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    exact = youla.small_gain_check(plant, ctrl, x0, 25, iters=2)
    assert exact.gamma_delta_estimate == 0.0 and exact.holds and exact.method == "estimate"
    mismatched = youla.small_gain_check(Pendulum(mass=1.5), ctrl, x0, 25, iters=4)
    assert mismatched.gamma_delta_estimate > 0 and mismatched.gamma_q == pytest.approx(2.0)
    assert mismatched.gamma_q_source == "checked"
    big = youla.small_gain_check(Pendulum(mass=1.5), ctrl, x0, 25, iters=2, gamma_q=1e6)
    assert big.holds is False


def test_output_feedback_flies_as_written_by_hand_keeps_the_youla_property_and_deploys():
    # the damped oscillator with its position alone measured: a Kalman observer in front of the LQR
    plant, base = _linear_setup()
    obs = plant.kalman([[1.0, 0.0]], 0.01 * np.eye(2), [[1e-3]])
    C, L, K = obs.C, obs.L, base.K
    g = torch.Generator().manual_seed(5)
    x0 = torch.randn(4, 2, generator=g, dtype=torch.float64)
    d = torch.randn(4, 80, 2, generator=g, dtype=torch.float64) * 0.05
    q = youla.RENOperator(_random_ren(2, gamma=30.0))
    zero = youla.OutputFeedback(youla.YoulaController(base, plant, youla.ZeroOperator(2, 1)), obs)
    aug = youla.OutputFeedback(youla.YoulaController(base, plant, q), obs, initial_estimate=[0.2, -0.1])
    with torch.no_grad():
        ro = youla.closed_loop_rollout(plant, zero, x0, 80, disturbances=d)
        ro_q = youla.closed_loop_rollout(plant, aug, x0, 80, disturbances=d)
        ro_q0 = youla.closed_loop_rollout(plant, youla.OutputFeedback(aug.controller, obs), x0, 80, disturbances=d)
    # Q ≡ 0: the observer-based LQR, written here by hand on numpy from the position measurement alone
    x, x_hat, u = x0.numpy(), None, None
    for t in range(80):
        pred = np.zeros_like(x) if x_hat is None else x_hat @ plant.A.T + u @ plant.B.T
        x_hat = pred + (x @ C.T - pred @ C.T) @ L.T
        u = -x_hat @ K.T
        assert np.allclose(ro.u[:, t].numpy(), u, atol=1e-12)
        x = x @ plant.A.T + u @ plant.B.T + d[:, t].numpy()
        assert np.allclose(ro.x[:, t + 1].numpy(), x, atol=1e-12)
    # the model exact: what Q sees is the innovation through L, which a Q of large gain cannot move, though the
    # flights differ; the prior changes the surprises only through the estimation error, which Q does not move
    assert (ro_q0.x - ro.x).abs().max() > 1e-2
    assert torch.allclose(ro_q0.surprise, ro.surprise, atol=1e-12)
    assert not torch.allclose(ro_q.surprise, ro.surprise, atol=1e-6)
    # without disturbance the separation principle: the loop's modes are the LQR's and the observer's (both Schur)
    rho = max(max(abs(np.linalg.eigvals(plant.A - plant.B @ K))),
              max(abs(np.linalg.eigvals((np.eye(2) - L @ C) @ plant.A))))
    gb = youla.mismatch_gain_bound(plant, aug)
    assert gb.stable and gb.spectral_radius == pytest.approx(rho, rel=1e-9)
    # exact model: the channel a ↦ x̃ has no gain (its frequency response is zero to rounding); the certificate
    # is sound and small, not zero — the states that carry the estimation error are unreachable from a, and the
    # SDP's margin is what remains
    assert gb.lower < 1e-12 and gb.bound is not None and gb.bound < 1e-3
    # deployed on the measured output, one instance at a time, the same commands, also after reset
    dep = aug.deploy()
    st_, step = aug.initial_state(1, torch.float64), aug.step_fn(torch.float64)
    for episode in range(2):
        xt = np.array([0.5, -0.3])
        for t in range(30):
            u_np = dep(obs.measure(xt[None])[0], None)
            with torch.no_grad():
                st_, u_t = step(st_, aug.measure(torch.as_tensor(xt)[None]), None)
            assert np.allclose(u_np, u_t[0].numpy(), atol=1e-13)
            xt = plant.step(torch.as_tensor(xt)[None], torch.as_tensor(u_np)[None])[0].numpy()
        dep.reset()
        st_ = aug.initial_state(1, torch.float64)
    # what does not fit is refused when it is built
    with pytest.raises(ValueError, match="observer gain L must be"):
        youla.LinearObserver([[1.0, 0.0]], [[1.0, 2.0]])
    with pytest.raises(TypeError, match="measure"):
        youla.OutputFeedback(aug.controller, object())
    with pytest.raises(TypeError, match="wraps a youla.YoulaController"):
        youla.OutputFeedback(aug, obs)
    with pytest.raises(ValueError, match="initial_estimate"):
        youla.OutputFeedback(aug.controller, obs, initial_estimate=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="estimates 3 states"):
        youla.OutputFeedback(aug.controller, youla.LinearObserver(np.ones((1, 3)), np.ones((3, 1))))


def test_output_feedback_on_the_nonlinear_pendulum_estimates_the_channel_through_the_observer():
    # the angle alone measured, a constant-gain observer (its error dynamics at the origin contract, ρ = 0.84). The
    # plant's RK4 step is not affine in the torque, so even an exact model lets Q move the innovation a little; the
    # estimated channel gain is then over an order of magnitude below that under a 30 % heavier pendulum, and the
    # surprise moves far less than the flight
    plant = Pendulum()
    obs = youla.LinearObserver([[1.0, 0.0]], [[0.6], [4.0]])
    q = youla.RENOperator(ren.LipschitzREN(2, 4, 8, 1, gamma=2.0, bias=False, seed=0, dtype=torch.float64))
    ctrl = youla.OutputFeedback(youla.YoulaController(plant.base_controller(), plant, q), obs)
    zero = youla.OutputFeedback(youla.YoulaController(plant.base_controller(), plant, youla.ZeroOperator(2, 1)), obs)
    x0 = torch.randn(2, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.5
    exact = youla.small_gain_check(plant, ctrl, x0, 15, iters=2, power_iters=4)
    heavier = youla.small_gain_check(Pendulum(mass=1.3), ctrl, x0, 15, iters=2, power_iters=4)
    assert exact.method == heavier.method == "estimate" and exact.gamma_q_source == "checked"
    assert 0 < 10 * exact.gamma_delta_estimate < heavier.gamma_delta_estimate < 1e-2, (exact, heavier)
    with torch.no_grad():
        a = youla.closed_loop_rollout(plant, ctrl, x0, 100)
        b = youla.closed_loop_rollout(plant, zero, x0, 100)
    assert (a.x - b.x).abs().max() > 1e3 * (a.surprise - b.surprise).abs().max()
    assert a.x[:, -1].abs().max() < 0.05      # the loop settles on the angle alone


def _random_linear_loop(seed, n, m, mismatch, q_gamma=1.0, integral=False, observed=False):
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
    plant = LinearPlant(A, B, dt=0.1)
    nominal = LinearPlant(A + mismatch * rng.normal(size=(n, n)), B + mismatch * rng.normal(size=(n, m)), dt=0.1)
    q = youla.RENOperator(ren.LipschitzREN(n, 3, 6, m, gamma=q_gamma, seed=seed, dtype=torch.float64))
    # the nominal model's LQR, or its LQR with integral action on a random output (a base with a state)
    base = (nominal.lqi(np.eye(n), np.eye(m), rng.normal(size=(1, n)), [[0.5]]) if integral
            else nominal.lqr(np.eye(n), np.eye(m)))
    ctrl = youla.YoulaController(base, nominal, q)
    if observed:   # output feedback: one random output measured, the nominal model's Kalman observer
        ctrl = youla.OutputFeedback(ctrl, nominal.kalman(rng.normal(size=(1, n)), 0.1 * np.eye(n), [[0.01]]))
    return plant, ctrl


def _channel_toeplitz(plant, ctrl, T):
    """The channel a ↦ x̃ over T steps as a (T·n, T·p) matrix, column by column: unit impulses in a flown
    through the loop's own rollout code from rest (independent of the state-space algebra under test)."""
    n, p = plant.state_dim, ctrl.operator.output_dim
    a = torch.eye(T * p, dtype=torch.float64).reshape(T * p, T, p)
    with torch.no_grad():
        x_tilde = youla.robustness.mismatch_channel(plant, ctrl, torch.zeros(T * p, n, dtype=torch.float64), a)
    return x_tilde.reshape(T * p, T * n).numpy().T


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10 ** 6), st.integers(1, 3), st.integers(1, 2), st.sampled_from([0.02, 0.1, 0.3]), st.booleans(),
       st.booleans())
def test_the_certified_mismatch_gain_bounds_every_horizon_from_above_and_is_tight(seed, n, m, mismatch, integral,
                                                                                   observed):
    plant, ctrl = _random_linear_loop(seed, n, m, mismatch, integral=integral, observed=observed)
    g = youla.mismatch_gain_bound(plant, ctrl)
    Ak, Bk, Ck, Dk = ctrl.base.matrices()
    if not observed:
        rho = max(abs(np.linalg.eigvals(np.block([[plant.A + plant.B @ Dk, plant.B @ Ck], [Bk, Ak]]))))
        assert g.stable == (rho < 1)
    if not g.stable:
        assert g.bound is None
        report = youla.small_gain_check(plant, ctrl)
        assert report.method == "certified" and report.holds is False and "unstable" in str(report)
        return
    assert g.bound is not None, g.result
    sigma = np.linalg.svd(_channel_toeplitz(plant, ctrl, 120), compute_uv=False)[0]
    assert sigma <= g.bound * (1 + 1e-9)           # every horizon's gain is below the certificate
    assert g.lower <= g.bound * (1 + 1e-9)
    assert g.bound <= 1.01 * max(g.lower, sigma)   # and the certificate is tight
    # the estimate is a lower bound, never above the exact gain of its horizon, and the power iteration on the
    # channel's Jacobian brings it within 10 % of that gain; the same up to Q's input through unequal features
    x0 = torch.randn(4, n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    toeplitz30 = _channel_toeplitz(plant, ctrl, 30)
    sigma30 = np.linalg.svd(toeplitz30, compute_uv=False)[0]
    # the certified system is the channel the rollout code flies: its Markov parameters are the impulse responses
    M = youla.linear_mismatch_channel(plant, ctrl)
    blocks, Ak_pow = [M.D22], np.eye(M.A.shape[0])
    for _ in range(28):
        blocks.append(M.C2 @ Ak_pow @ M.B2)
        Ak_pow = M.A @ Ak_pow
    markov = np.zeros_like(toeplitz30)
    for i in range(1, 30):          # x̃_i from a_j, j < i: the block i − j − 1
        for j in range(i):
            markov[i * n:(i + 1) * n, j * m:(j + 1) * m] = blocks[i - j - 1]
    assert np.allclose(markov, toeplitz30, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(toeplitz30).max()))
    est = youla.small_gain_check(plant, ctrl, x0, 30, method="estimate", iters=2)
    assert est.method == "estimate" and 0.9 * sigma30 <= est.gamma_delta_estimate <= sigma30 * (1 + 1e-9)
    weights = torch.as_tensor(np.random.default_rng(seed).uniform(0.1, 10.0, n))
    weighted = youla.YoulaController(ctrl.base, ctrl.nominal, ctrl.operator, features=lambda s_, r: s_ * weights)
    if observed:
        weighted = youla.OutputFeedback(weighted, ctrl.observer)
    sigma_w = np.linalg.svd(np.kron(np.eye(30), np.diag(weights.numpy())) @ _channel_toeplitz(plant, ctrl, 30),
                            compute_uv=False)[0]
    est_w = youla.small_gain_check(plant, weighted, x0, 30, iters=2, through_features=True)
    assert est_w.through_features and 0.9 * sigma_w <= est_w.gamma_delta_estimate <= sigma_w * (1 + 1e-9)
    assert est_w.gamma_delta_estimate <= weights.max().item() * est.gamma_delta_estimate * 1.11


def test_a_certified_small_gain_verdict_is_proven_refuted_or_not_shown_by_the_two_bounds():
    plant, ctrl = _random_linear_loop(4, 2, 1, 0.1)
    g = youla.mismatch_gain_bound(plant, ctrl)
    assert g.stable and g.bound is not None and 0 < g.lower <= g.bound
    report = youla.small_gain_check(plant, ctrl)       # linear: certified by default, Q's γ re-checked
    assert report.method == "certified" and report.gamma_q_source == "checked" and report.gamma_q == 1.0
    assert report.gamma_delta_bound == g.bound and report.holds == (g.bound < 1)
    assert youla.small_gain_check(plant, ctrl, gamma_q=0.99 / g.bound).holds is True
    assert youla.small_gain_check(plant, ctrl, gamma_q=1.0 / g.lower).holds is False
    between = youla.small_gain_check(plant, ctrl, gamma_q=2.0 / (g.lower + g.bound))
    assert (between.holds is None) == (g.bound > g.lower) and between.gamma_q_source == "given"
    # Q's bound is used only once its REN certificate passes the check at that γ
    broken = ctrl.operator.ren.certificate()
    broken.P = 0.0 * broken.P
    ctrl.operator.ren.certificate = lambda: broken
    unchecked = youla.small_gain_check(plant, ctrl)
    assert unchecked.gamma_q is None and unchecked.holds is None and "no Lipschitz bound" in str(unchecked)
    assert unchecked.gamma_q_source == "REN certificate failed its check"
    # a weighted sum of RENs: checked summand by summand, and one failing check withdraws the bound
    other = youla.RENOperator(ren.LipschitzREN(2, 3, 6, 1, gamma=0.5, seed=9, dtype=torch.float64))
    both = youla.YoulaController(ctrl.base, ctrl.nominal, youla.ParallelOperator([other, ctrl.operator], [0.5, -2.0]))
    assert youla.small_gain_check(plant, both).gamma_q is None
    del ctrl.operator.ren.certificate
    summed = youla.small_gain_check(plant, both)
    assert summed.gamma_q == pytest.approx(0.5 * 0.5 + 2.0 * 1.0) and summed.gamma_q_source == "checked"
    # a perfect model has no mismatch channel at all
    perfect = youla.YoulaController(ctrl.base, plant, ctrl.operator)
    assert youla.mismatch_gain_bound(plant, perfect).bound == 0.0
    assert youla.small_gain_check(plant, perfect, gamma_q=1e9).holds is True
    # not a linear loop: no certificate, and the default is the estimate
    pend, pctrl = _pendulum_loop(youla.RENOperator(_random_ren(0, gamma=2.0)), nominal=Pendulum(mass=1.2))
    with pytest.raises(ValueError, match="needs a linear loop"):
        youla.small_gain_check(pend, pctrl, method="certified")
    with pytest.raises(ValueError, match="feature_gain stays 1"):
        youla.small_gain_check(plant, ctrl, torch.zeros(1, 2), through_features=True, feature_gain=2.0)
    with pytest.raises(ValueError, match="method must be"):
        youla.small_gain_check(plant, ctrl, method="exact")
    x0 = torch.zeros(2, 2, dtype=torch.float64)
    assert youla.small_gain_check(pend, pctrl, x0, 10, iters=2).method == "estimate"


@pytest.mark.parametrize("kind", ["ren", "parallel", "group_average"])
def test_deployed_controller_matches_batched_step(kind):
    # the single-instance deployment of every operator kind (a combination keeps a list of states, a group
    # average a stacked one) against the batched torch step (the pendulum runs it through torch; NGTC's numpy
    # path with the group average: test_a_symmetric_student_is_saved_…)
    q = youla.RENOperator(_random_ren(4))
    flip = (np.diag([1.0, -1.0]), -np.eye(1))
    q = {"ren": q, "parallel": youla.ParallelOperator([q, youla.RENOperator(_random_ren(5))], [0.7, -0.4]),
         "group_average": youla.GroupAverageOperator(q, [(np.eye(2), np.eye(1)), flip])}[kind]
    plant, ctrl = _pendulum_loop(q, nominal=Pendulum(mass=1.1))
    dep = ctrl.deploy()
    st_ = ctrl.initial_state(1, torch.float64)
    step = ctrl.step_fn(torch.float64)
    x = np.array([0.3, -0.2])
    for _ in range(20):
        u_np = dep(x)
        with torch.no_grad():
            st_, u_t = step(st_, torch.as_tensor(x)[None], None)
        assert np.allclose(u_np, u_t[0].numpy(), atol=1e-13)
        x = plant.step(torch.as_tensor(x)[None], torch.as_tensor(u_np)[None])[0].numpy()


def test_trainer_resume_is_exact_and_checkpoint_certifies(tmp_path, capsys):
    from verify.certify import main as certify_main

    def make():
        torch.manual_seed(0)
        return youla.RENOperator(ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64))

    plant = Pendulum()

    def loss_for(op):
        ctrl = youla.YoulaController(plant.base_controller(), plant, op)

        def loss(it, gen):
            x0 = torch.randn(8, 2, generator=gen, dtype=torch.float64)
            d = torch.randn(8, 20, 2, generator=gen, dtype=torch.float64) * 0.05
            return (youla.closed_loop_rollout(plant, ctrl, x0, 20, disturbances=d).x ** 2).mean()
        return loss

    full = make()
    youla.Trainer(full, loss_for(full), youla.TrainConfig(iterations=8, lr=1e-2, progress=False)).train()
    part = make()
    cfg = youla.TrainConfig(iterations=4, lr=1e-2, checkpoint_every=2, checkpoint_dir=str(tmp_path), progress=False)
    youla.Trainer(part, loss_for(part), cfg).train()
    resumed = make()
    cfg.iterations = 8
    tr = youla.Trainer(resumed, loss_for(resumed), cfg)
    tr.train()
    assert tr.iteration == 8 and len(tr.history) >= 1
    for a, b in zip(full.parameters(), resumed.parameters()):
        assert torch.allclose(a, b, atol=1e-12)
    assert certify_main([str(tmp_path / "latest.pt"), "--quiet"]) == 0
    assert "certified" in capsys.readouterr().out
    # the same folder resumed into a REN of another γ (its direct parameters would load and mean another model):
    # refused, naming the field, and the module is left as it was
    other = youla.RENOperator(ren.LipschitzREN(2, 3, 4, 1, gamma=1.5, seed=0, dtype=torch.float64))
    before = [p.detach().clone() for p in other.parameters()]
    cfg.iterations = 10
    with pytest.raises(youla.ResumeMismatch, match=r"ren: gamma 1\.0 → 1\.5"):
        youla.Trainer(other, loss_for(other), cfg).train()
    assert all(torch.equal(a, b) for a, b in zip(before, other.parameters()))


def test_a_non_finite_loss_stops_the_trainer_before_its_step_and_keeps_the_checkpoints_written_before(tmp_path):
    # the loss turns NaN at iteration 3: the trainer raises TrainingDiverged there with the parameters of a run
    # stopped after iteration 2 (the NaN step is not applied), and latest.pt is still the checkpoint written at 2
    def run(iterations, nan_from, folder):
        q = ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64)
        v = torch.ones(4, 5, 2, dtype=torch.float64)

        def loss(it, gen):
            return (q.rollout(None, v)[0] ** 2).mean() * (float("nan") if it >= nan_from else 1.0)
        cfg = youla.TrainConfig(iterations=iterations, lr=1e-2, checkpoint_every=2, checkpoint_dir=str(folder),
                                progress=False)
        return q, youla.Trainer(youla.RENOperator(q), loss, cfg)
    q, trainer = run(6, 3, tmp_path / "nan")
    with pytest.raises(youla.TrainingDiverged, match="iteration 3") as info:
        trainer.train()
    assert info.value.iteration == 3 and isinstance(info.value, FloatingPointError)
    q_clean, clean = run(3, 99, tmp_path / "clean")
    clean.train()
    for a, b in zip(q.parameters(), q_clean.parameters()):
        assert torch.equal(a, b)
    assert torch.load(tmp_path / "nan" / "latest.pt", weights_only=True)["iteration"] == 2


def test_trainer_refuses_to_resume_a_checkpoint_of_another_config_and_accepts_run_control_changes(tmp_path):
    """A resumed run continues one optimisation: another step size, seed or caller config field must be refused
    before anything loads (the weights stay those of the checkpoint), a field added since (absent from the record)
    only where it leaves its default, and the run-control fields (iterations, progress, ...) may change."""
    torch.manual_seed(0)
    op = youla.RENOperator(ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64))

    def loss(it, gen):
        return sum(((p - 1) ** 2).sum() for p in op.parameters())

    cfg = youla.TrainConfig(iterations=2, lr=1e-2, checkpoint_every=1, checkpoint_dir=str(tmp_path), progress=False)
    youla.Trainer(op, loss, cfg, metadata={"config": {"dataset": 8, "teachers": ["a", "b"]}}).train()
    saved = {k: v.clone() for k, v in op.state_dict().items()}
    defaults = {"dataset": 256, "teachers": [], "added": 0.5}

    def resume(tcfg, config):
        return youla.Trainer(op, loss, tcfg, metadata={"config": config}, config_defaults=defaults).resume()

    for tcfg, config, field in ((replace(cfg, lr=2e-2), {"dataset": 8, "teachers": ["a", "b"]}, "lr"),
                                (replace(cfg, seed=1), {"dataset": 8, "teachers": ["a", "b"]}, "seed"),
                                (cfg, {"dataset": 9, "teachers": ["a", "b"]}, "dataset"),
                                (cfg, {"dataset": 8, "teachers": ["a"]}, "teachers"),
                                (cfg, {"dataset": 8, "teachers": ["a", "b"], "added": 0.7}, "added")):
        with torch.no_grad():
            for p in op.parameters():
                p.zero_()
        with pytest.raises(youla.ResumeMismatch, match=rf"\({field} ") as err:
            resume(tcfg, config)
        assert "\n" not in str(err.value)
        assert all(not p.any() for p in op.parameters())   # nothing was loaded
    # run control, a tuple where the record has a list, and a field added since left at its default: resumed
    assert resume(replace(cfg, iterations=5, progress=True, log_every=3, checkpoint_every=4),
                  {"dataset": 8, "teachers": ("a", "b"), "added": 0.5})
    assert all(torch.equal(op.state_dict()[k], v) for k, v in saved.items())


def test_trainer_refuses_an_unreadable_checkpoint_in_one_line_without_loading_anything(tmp_path):
    """A truncated latest.pt, a file of other bytes, a REN file (plain data, not a trainer checkpoint) and a pickle
    that references code must each stop the resume with UnreadableCheckpoint (a CheckpointError, which quad.train
    reports in one line), the code never run and the weights untouched."""
    import pickle
    torch.manual_seed(0)
    op = youla.RENOperator(ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64))

    def loss(it, gen):
        return sum(((p - 1) ** 2).sum() for p in op.parameters())

    cfg = youla.TrainConfig(iterations=1, lr=1e-2, checkpoint_every=1, checkpoint_dir=str(tmp_path), progress=False)
    youla.Trainer(op, loss, cfg).train()
    good = (tmp_path / "latest.pt").read_bytes()
    ren.save(op.ren, tmp_path / "ren.pt")
    marker = tmp_path / "ran"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    files = {"truncated": good[: len(good) // 2], "other bytes": b"not a checkpoint at all",
             "a REN file": (tmp_path / "ren.pt").read_bytes(), "code": pickle.dumps({"model": Exploit()})}
    for what, content in files.items():
        (tmp_path / "latest.pt").write_bytes(content)
        with torch.no_grad():
            for p in op.parameters():
                p.zero_()
        with pytest.raises(youla.UnreadableCheckpoint) as err:
            youla.Trainer(op, loss, cfg).resume()
        assert isinstance(err.value, youla.CheckpointError) and "\n" not in str(err.value), what
        assert "latest.pt" in str(err.value), what
        assert all(not p.any() for p in op.parameters()), what
    assert not marker.exists()
    (tmp_path / "latest.pt").write_bytes(good)   # the same folder resumes once the file is a checkpoint again
    assert youla.Trainer(op, loss, cfg).resume() and any(p.any() for p in op.parameters())


def test_trained_pendulum_example_beats_base_and_stays_certified(tmp_path, capsys):
    from examples.youla_pendulum import evaluate, train
    from verify.certify import main as certify_main
    torch.set_num_threads(1)
    plant, controller, operator, _ = train(iterations=15, batch=32, progress=False)
    base, aug = evaluate(plant, controller, batch=128)
    assert aug <= 0.8 * base, (base, aug)
    ren.save(operator.ren, tmp_path / "q.pt")
    assert certify_main([str(tmp_path / "q.pt"), "--quiet"]) == 0


def test_linear_example_trains_a_q_inside_its_certified_small_gain_and_it_removes_the_offset(tmp_path):
    """``examples.youla_linear``: the mismatch channel is certified first and Q's γ set below what it allows; after
    training on the nominal model, on the true plant Q removes most of the steady offset LQR leaves under a constant
    force, the small-gain verdict is proven (Q's certificate re-checked), twin trajectories on the true plant
    converge, and the saved Q certifies."""
    from examples.youla_linear import DT, evaluate, train, twin_trajectories
    from verify.certify import main as certify_main
    torch.set_num_threads(1)
    true, nominal, controller, operator, bound, gamma = train(iterations=15, batch=32, progress=False)
    assert bound > 0 and gamma == pytest.approx(0.8 * DT / bound)
    e = evaluate(true, controller, batch=128)
    assert e["augmented_offset_m"] <= 0.2 * e["base_offset_m"] and e["augmented_cost"] < e["base_cost"], e
    sg = youla.small_gain_check(true, controller, feature_gain=1 / DT)
    assert sg.method == "certified" and sg.holds is True and sg.gamma_q_source == "checked"
    assert sg.product == pytest.approx(0.8, rel=1e-9)
    assert twin_trajectories(true, controller, pairs=8)["final_ratio_max"] < 1e-3
    ren.save(operator.ren, tmp_path / "q.pt")
    assert certify_main([str(tmp_path / "q.pt"), "--quiet"]) == 0


@pytest.mark.parametrize("base", ["lqi", "lqg"])
def test_the_linear_example_trains_through_the_base_state_or_the_observer_and_the_files_prove_it(tmp_path, base):
    """``examples.youla_linear --base lqi``: the base controller has a state (the position error's integral);
    ``--base lqg``: the LQR flies on a Kalman observer's estimate from the position alone, and Q sees the innovation.
    Either way the channel is certified first, the training's gradient reaches Q through the base's state or the
    observer, and the loop file the example writes (the base's four matrices; K, C and L) gives the certified verdict
    back through ``verify.small_gain``."""
    from examples.youla_linear import DT, main as example_main, make_task
    from verify.small_gain import main as small_gain_main
    torch.set_num_threads(1)
    true, _, controller, operator, bound, gamma = make_task(0, base)
    assert gamma == pytest.approx(0.8 * DT / bound)
    if base == "lqi":
        assert controller.dynamic_base
    else:
        assert isinstance(controller, youla.OutputFeedback)
        full_state = youla.mismatch_gain_bound(true, controller.controller)
        assert bound != pytest.approx(full_state.bound, rel=1e-3)   # the observer is in the certified channel
    before = {k: v.clone() for k, v in operator.ren.state_dict().items()}
    assert example_main(["--base", base, "--iterations", "3", "--out", str(tmp_path)]) == 0
    summary = __import__("json").loads((tmp_path / "summary.json").read_text())
    assert summary["base"] == base and summary["small_gain"]["holds"] is True
    assert summary["gamma_delta_bound"] == pytest.approx(bound, rel=1e-12)
    trained = ren.load(tmp_path / "q.pt").state_dict()
    assert trained.keys() == before.keys()
    assert any(not torch.equal(before[k], trained[k]) for k in before)   # the gradient reached Q
    with np.load(tmp_path / "loop.npz") as z:
        if base == "lqi":
            assert {"A_k", "B_k", "C_k", "D_k"} <= set(z.files) and "K" not in z.files
        else:
            assert {"K", "C", "L"} <= set(z.files) and np.array_equal(z["L"], controller.observer.L)
    assert small_gain_main([str(tmp_path / "loop.npz"), "--q", str(tmp_path / "q.pt"), "--feature-gain",
                            str(1 / DT)]) == 0


def test_trainer_keeps_the_best_validated_module_across_resume(tmp_path):
    """Scores 3, 1, 2, 5 at iterations 2, 4, 6, 8: best.pt must hold iteration 4 before and after a
    resume, and its weights must be those of iteration 4 (not a later, worse iterate)."""
    torch.manual_seed(0)
    op = youla.RENOperator(ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64))
    scores = iter([3.0, 1.0, 2.0, 5.0])
    snapshots = {}

    def validate():
        snapshots[trainer.iteration] = {k: v.clone() for k, v in op.state_dict().items()}
        return next(scores)

    def loss(it, gen):
        return sum((p ** 2).sum() for p in op.parameters())

    cfg = youla.TrainConfig(iterations=4, lr=1e-2, checkpoint_every=2, checkpoint_dir=str(tmp_path), progress=False,
                            validate_every=2)
    trainer = youla.Trainer(op, loss, cfg, validate=validate)
    trainer.train()
    cfg.iterations = 8
    trainer = youla.Trainer(op, loss, cfg, validate=validate)
    trainer.train()
    assert trainer.best_validation == 1.0 and trainer.best_iteration == 4
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["iteration"] == 4
    for k, v in snapshots[4].items():
        assert torch.equal(best["model"][k], v)
    assert [h.get("validation") for h in trainer.history if "validation" in h] == [3.0, 1.0, 2.0, 5.0]



@pytest.mark.parametrize("start", [0, 3])
def test_trainer_weight_average_is_the_ema_of_the_iterates_everywhere_it_is_used(tmp_path, capsys, start):
    """With weight_average d from iteration s: the raw iterates are those of the run without it (the average never
    steers the optimisation), and what is validated, kept as best.pt, written as the model and its ren payload, and
    left in the module is w̄ = EMA of those iterates, computed here by hand; a resume continues both exactly."""
    from ren.io import from_payload, load_payload
    from verify.certify import main as certify_main
    d = 0.7

    def run(iterations, weight_average, directory, validate_log=None):
        torch.manual_seed(0)
        op = youla.RENOperator(ren.LipschitzREN(2, 3, 4, 1, gamma=1.0, seed=0, dtype=torch.float64))
        iterates = []

        def loss(it, gen):   # noisy, so the iterates wander and the average differs from them
            iterates.append([q.detach().clone() for q in op.parameters()])
            target = torch.randn(1, generator=gen, dtype=torch.float64)
            return sum(((q - target) ** 2).sum() for q in op.parameters())

        def validate():
            score = float(sum(q.sum() for q in op.parameters()))
            if validate_log is not None:
                validate_log.append(([q.detach().clone() for q in op.parameters()], score))
            return score

        cfg = youla.TrainConfig(iterations=iterations, lr=5e-2, checkpoint_every=2, checkpoint_dir=str(directory),
                                progress=False, validate_every=2, weight_average=weight_average,
                                weight_average_start=start)
        trainer = youla.Trainer(op, loss, cfg, validate=validate)
        trainer.train()
        return op, trainer, iterates

    plain_op, plain, plain_iterates = run(8, 0.0, tmp_path / "plain")
    raw_final = [q.detach().clone() for q in plain_op.parameters()]
    log = []
    op, trainer, iterates = run(8, d, tmp_path / "avg", log)
    for a, b in zip(plain_iterates, iterates):   # the same optimisation
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    # by hand: iterate k is the parameters after k steps (iterates[k] for k < 8, raw_final for k = 8)
    walk = iterates + [raw_final]
    avg = [x.clone() for x in walk[start]]
    by_iteration = {start: [x.clone() for x in avg]}
    for k in range(start + 1, 9):
        avg = [d * a + (1 - d) * w for a, w in zip(avg, walk[k])]
        by_iteration[k] = [x.clone() for x in avg]
    assert not all(torch.allclose(a, w) for a, w in zip(avg, raw_final))   # the average is not the last iterate
    for q, a in zip(op.parameters(), avg):   # left in the module
        assert torch.allclose(q, a, atol=1e-12)
    # validated: at iterations 2 (no average yet: the raw iterate), 4, 6, 8 (the average)
    for (params, score), k in zip(log, (2, 4, 6, 8)):
        want = walk[k] if k < start else by_iteration[k]
        assert all(torch.allclose(x, y, atol=1e-12) for x, y in zip(params, want)), k
    latest = torch.load(tmp_path / "avg" / "latest.pt", weights_only=True)
    names = [n for n, _ in op.named_parameters()]
    for n, a, w in zip(names, avg, raw_final):
        assert torch.allclose(latest["model"][n], a, atol=1e-12) and torch.equal(latest["raw_model"][n], w)
    best = torch.load(tmp_path / "avg" / "best.pt", weights_only=True)
    for n, a in zip(names, by_iteration[best["iteration"]] if best["iteration"] >= start else walk[best["iteration"]]):
        assert torch.allclose(best["model"][n], a, atol=1e-12)
    # the ren payload is the average too, and it certifies
    rebuilt = from_payload(load_payload(tmp_path / "avg" / "latest.pt")["ren"]["ren"])
    mine = dict(op.named_parameters())
    assert len(list(rebuilt.parameters())) == len(mine)
    for n, q in rebuilt.named_parameters():
        assert torch.allclose(q.double(), mine["ren." + n], atol=1e-12), n
    assert certify_main([str(tmp_path / "avg" / "best.pt"), "--quiet"]) == 0
    capsys.readouterr()
    # resume: 4 iterations, then on to 8, equals the uninterrupted run (raw and average)
    run(4, d, tmp_path / "resumed")
    op2, _, _ = run(8, d, tmp_path / "resumed")
    for q, a in zip(op2.parameters(), avg):
        assert torch.allclose(q, a, atol=1e-12)
    again = torch.load(tmp_path / "resumed" / "latest.pt", weights_only=True)
    for n, w in zip(names, raw_final):
        assert torch.allclose(again["raw_model"][n], w, atol=1e-12)

def _orthogonal(rng, d):
    q, r = np.linalg.qr(rng.normal(size=(d, d)))
    return q * np.sign(np.diag(r))


def _steppers_give_the_rollout(op, v, y_rollout, numpy_state):
    """The torch stepper over the batch and the numpy stepper on its first row give ``op.rollout(v)``."""
    f, state, ys = op.stepper(torch.float64), op.initial_state(v.shape[0], torch.float64), []
    for t in range(v.shape[1]):
        state, y = f(state, v[:, t])
        ys.append(y)
    assert torch.allclose(torch.stack(ys, 1), y_rollout, atol=1e-10)
    g, s = op.numpy_stepper(), numpy_state
    for t in range(v.shape[1]):
        s, y = g(s, v[0, t].numpy()[None])
    assert np.allclose(y[0], y_rollout[0, -1].numpy(), atol=1e-9)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10 ** 6))
def test_a_framed_operator_keeps_the_lipschitz_bound_and_its_steppers_agree(seed):
    # y = P_out Q(P_in v) with random orthogonal maps: the incremental gain over whole sequences stays ≤ γ of the
    # REN (pairs of nearby inputs, where a too-large gain would show), and the torch stepper, the rollout and the
    # numpy stepper give one output sequence
    rng = np.random.default_rng(seed)
    q = _random_ren(seed, gamma=2.0)
    op = youla.FramedOperator(youla.RENOperator(q, output_scale=1.5), _orthogonal(rng, 2), _orthogonal(rng, 1))
    assert op.lipschitz_bound == pytest.approx(3.0)
    v = torch.as_tensor(rng.normal(size=(8, 40, 2)))
    dv = torch.as_tensor(rng.normal(size=(8, 40, 2)) * 10.0 ** rng.uniform(-4, 0, size=(8, 1, 1)))
    with torch.no_grad():
        y0, y1 = op.rollout(v), op.rollout(v + dv)
        gain = torch.linalg.norm((y1 - y0).flatten(1), dim=1) / torch.linalg.norm(dv.flatten(1), dim=1)
        assert float(gain.max()) <= 3.0 * (1 + 1e-9)
        _steppers_give_the_rollout(op, v, y0, np.zeros((1, 4)))


def test_a_framed_operator_refuses_maps_that_are_not_orthogonal():
    op = youla.RENOperator(_random_ren(0))
    with pytest.raises(ValueError, match="orthogonal"):
        youla.FramedOperator(op, 2 * np.eye(2), np.eye(1))
    with pytest.raises(ValueError, match="orthogonal"):
        youla.FramedOperator(op, np.eye(2), np.eye(2))
    # a reflection is orthogonal and changes the output
    v = torch.randn(1, 10, 2, dtype=torch.float64)
    with torch.no_grad():
        assert not torch.allclose(youla.FramedOperator(op, np.diag([1.0, -1.0]), np.eye(1)).rollout(v), op.rollout(v))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10 ** 6), st.integers(1, 3))
def test_a_group_average_is_the_parallel_combination_of_its_frames_in_every_path(seed, batch):
    # two implementations of (1/k) Σ P_out,j Q(P_in,j v): GroupAverageOperator (one batch of k·B through Q) and
    # ParallelOperator of FramedOperators — torch stepper, rollout and numpy stepper agree; the bound is Q's
    rng = np.random.default_rng(seed)
    q = youla.RENOperator(_random_ren(seed, gamma=2.0), output_scale=1.5)
    maps = [(np.eye(2), np.eye(1)), (_orthogonal(rng, 2), -np.eye(1)), (_orthogonal(rng, 2), np.eye(1))]
    avg = youla.GroupAverageOperator(q, maps)
    ref = youla.ParallelOperator([youla.FramedOperator(q, a, b) for a, b in maps], [1 / 3] * 3)
    assert avg.lipschitz_bound == pytest.approx(3.0) and ref.lipschitz_bound == pytest.approx(3.0)
    v = torch.as_tensor(rng.normal(size=(batch, 25, 2)))
    with torch.no_grad():
        y = avg.rollout(v)
        assert torch.allclose(y, ref.rollout(v), atol=1e-12) and float(y.abs().max()) > 1e-3
        outs = []
        for op in (avg, ref):
            f, s, ys = op.stepper(torch.float64), op.initial_state(batch, torch.float64), []
            for t in range(25):
                s, yt = f(s, v[:, t])
                ys.append(yt)
            outs.append(torch.stack(ys, 1))
        assert torch.allclose(outs[0], y, atol=1e-12) and torch.allclose(outs[1], y, atol=1e-12)
        for op in (avg, ref):
            g = op.numpy_stepper()
            s = op.initial_state(batch, torch.float64)
            s = [si.numpy() for si in s] if isinstance(s, list) else s.numpy()
            for t in range(25):
                s, yn = g(s, v[:, t].numpy())
            assert np.allclose(yn, y[:, -1].numpy(), atol=1e-10)
    with pytest.raises(ValueError, match="at least one"):
        youla.GroupAverageOperator(q, [])
    with pytest.raises(ValueError, match="orthogonal"):
        youla.GroupAverageOperator(q, [(np.eye(2), 2 * np.eye(1))])


def _torch_stage_compiler(fn, sizes, name):
    # the contract of a stage compiler (youla.YoulaController.deploy) without code generation: the function run
    # on (1, n) torch rows; quad.codegen.compile_stage traces the same function to generated C instead
    def run(*rows):
        assert [np.size(r) for r in rows] == list(sizes), name
        with torch.no_grad():
            out = fn(*[torch.as_tensor(np.asarray(r, dtype=np.float64)).reshape(1, -1) for r in rows])
        return (out[0].numpy(),)
    return run


class _BindableStage:
    # a stage that reads and writes arrays in place (the interface of quad.codegen.FastFunction), evaluated in torch
    def __init__(self, fn, sizes, name):
        self.fn, self.inputs, self.outputs = fn, [np.zeros(n) for n in sizes], [None]

    def bind_input(self, i, array):
        self.inputs[i] = array.reshape(-1)

    def bind_output(self, i, array):
        self.outputs[i] = array.reshape(-1)

    def trigger(self):
        with torch.no_grad():
            out = self.fn(*[torch.as_tensor(a.copy()).reshape(1, -1) for a in self.inputs])
        self.outputs[0][:] = out[0].numpy()

    def __call__(self, *rows):
        raise AssertionError("a wired deployment triggers its stages, it does not call them")


@pytest.mark.parametrize("kind", ["ren", "framed", "group_average", "low_pass", "low_pass_group_average"])
@pytest.mark.parametrize("sizes_given", [True, False])
@pytest.mark.parametrize("compiler", ["calls", "in_place"])
def test_a_staged_deployment_flies_the_closed_loop_of_the_plain_one(kind, sizes_given, compiler):
    # staged: Q's core between two compiled stages, its linear maps folded into them (RENOperator.linear_core and
    # the framed and group-averaged forms; a low-pass input filter moved into the core); against the plain
    # single-instance deployment, each in its own loop.
    # "in_place": stages that read and write shared arrays, wired to the core's own (ren.BoundStep)
    q = youla.RENOperator(_random_ren(6), output_scale=1.7)
    flip = (np.diag([1.0, -1.0]), -np.eye(1))
    average = youla.GroupAverageOperator(q, [(np.eye(2), np.eye(1)), flip])
    q = {"ren": q, "framed": youla.FramedOperator(q, *flip), "group_average": average,
         "low_pass": youla.LowPassInputOperator(q, 1, 0.8),
         "low_pass_group_average": youla.LowPassInputOperator(average, 1, 0.8)}[kind]
    plant, ctrl = _pendulum_loop(q, nominal=Pendulum(mass=1.2))
    plain = ctrl.deploy()
    stage_compiler = {"calls": _torch_stage_compiler, "in_place": _BindableStage}[compiler]
    staged = ctrl.deploy(stage_compiler=stage_compiler, sizes=(2, 1, 1) if sizes_given else None)
    assert isinstance(staged, youla.StagedDeployedController) and not isinstance(plain, youla.StagedDeployedController)
    r = np.array([0.4])
    for _ in range(2):   # reset restarts both from the same memory
        plain.reset()
        staged.reset()
        xp_, xs = np.array([0.3, -0.2]), np.array([0.3, -0.2])
        for _ in range(40):
            up, us = plain(xp_, r), staged(xs, r)
            assert np.allclose(us, up, rtol=0, atol=1e-12)
            xp_ = plant.step(torch.as_tensor(xp_)[None], torch.as_tensor(up)[None])[0].numpy()
            xs = plant.step(torch.as_tensor(xs)[None], torch.as_tensor(us)[None])[0].numpy()
        assert abs(xs[0] - 0.4) < abs(0.3 - 0.4) or abs(xs[0] - 0.4) < 0.05   # it tracked the target
    with pytest.raises(ValueError, match="reference"):
        staged(xs, None)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10 ** 6), st.floats(0.0, 0.95))
def test_a_low_pass_on_some_inputs_passes_every_signal_with_gain_at_most_one_and_keeps_the_lipschitz_bound(seed, pole):
    # the filter alone: over whole sequences from the zero state the incremental gain is ≤ 1 for random pairs, and
    # reaches 1 for a constant difference (so the bound is the filter's actual gain: a filter without the (1 − ρ),
    # with gain 1/(1 − ρ) there, fails); the unfiltered channels pass unchanged. Then Q (γ 2 × scale 1.5) behind
    # it: nearby pairs stay within Q's bound 3, and the torch stepper, the rollout and the numpy stepper agree
    rng = np.random.default_rng(seed)
    op = youla.LowPassInputOperator(youla.RENOperator(_random_ren(seed, gamma=2.0), output_scale=1.5), 1, pole)
    assert op.lipschitz_bound == pytest.approx(3.0)
    v = torch.as_tensor(rng.normal(size=(8, 60, 2)))
    dv = torch.as_tensor(rng.normal(size=(8, 60, 2)) * 10.0 ** rng.uniform(-4, 0, size=(8, 1, 1)))
    step = torch.zeros(1, 2000, 2, dtype=torch.float64)
    step[..., 0] = 1.0
    with torch.no_grad():
        w, w1 = op.filter_sequence(v), op.filter_sequence(v + dv)
        assert torch.equal(w[..., 1:], v[..., 1:])
        gain = torch.linalg.norm((w1 - w)[..., 0], dim=1) / torch.linalg.norm(dv[..., 0], dim=1)
        assert float(gain.max()) <= 1 + 1e-12
        f = op.filter_sequence(step)[0, :, 0]
        assert torch.allclose(f, 1 - pole ** torch.arange(1, 2001, dtype=torch.float64), atol=1e-12)   # step response
        assert 0.97 < float(torch.linalg.norm(f) / torch.linalg.norm(step[0, :, 0])) <= 1 + 1e-12
        y0, y1 = op.rollout(v), op.rollout(v + dv)
        gain = torch.linalg.norm((y1 - y0).flatten(1), dim=1) / torch.linalg.norm(dv.flatten(1), dim=1)
        assert float(gain.max()) <= 3.0 * (1 + 1e-9)
        _steppers_give_the_rollout(op, v, y0, [np.zeros((1, 4)), np.zeros((1, 1))])


def test_a_low_pass_cascade_forgets_its_initial_state_and_refuses_a_pole_outside_the_unit_interval():
    # two copies of Q behind the filter, started from different Q and filter states, fed one input: their
    # outputs meet (contraction of the cascade), and the filter's own state difference decays as ρᵗ exactly
    op = youla.LowPassInputOperator(youla.RENOperator(_random_ren(3, gamma=2.0)), 2, 0.9)
    g = op.stepper(torch.float64)
    v = torch.randn(1, 300, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    a = op.initial_state(1, torch.float64)
    b = (torch.full((1, 4), 2.0, dtype=torch.float64), torch.full((1, 2), -3.0, dtype=torch.float64))
    with torch.no_grad():
        for t in range(300):
            (a, ya), (b, yb) = g(a, v[:, t]), g(b, v[:, t])
            if t == 0:
                first = float((ya - yb).abs().max())
            if t == 49:   # 50 steps: the filter states differ by −3 · 0.9⁵⁰
                assert torch.allclose(b[1] - a[1], torch.full((1, 2), -3.0 * 0.9 ** 50, dtype=torch.float64),
                                      rtol=1e-9, atol=0)
    assert float((ya - yb).abs().max()) < 1e-6 * first
    for pole, channels in ((1.0, 1), (-0.1, 1), (0.5, 0), (0.5, 3)):
        with pytest.raises(ValueError, match="pole|channels"):
            youla.LowPassInputOperator(youla.RENOperator(_random_ren(3)), channels, pole)


@pytest.mark.parametrize("kind", ["parallel", "low_pass_behind_a_rotation"])
def test_a_deployment_falls_back_to_the_plain_one_without_a_linear_core(kind):
    # a parallel combination has no linear core, and a low-pass on input 0 behind a rotation that mixes inputs 0
    # and 1 cannot move into the core: the stage compiler is not used, the plain deployment runs
    if kind == "parallel":
        q = youla.ParallelOperator([youla.RENOperator(_random_ren(4)), youla.RENOperator(_random_ren(5))], [0.7, -0.4])
    else:
        c, s_ = math.cos(0.3), math.sin(0.3)
        q = youla.LowPassInputOperator(youla.FramedOperator(youla.RENOperator(_random_ren(4)),
                                                            np.array([[c, -s_], [s_, c]]), np.eye(1)), 1, 0.5)
    _, ctrl = _pendulum_loop(q)
    calls = []
    dep = ctrl.deploy(stage_compiler=lambda *a: calls.append(a), sizes=(2, 1, 1))
    assert type(dep) is youla.DeployedController and calls == []


def _opposed_trainer(rank, out_dir, iterations):
    """A one-weight trainer whose loss pulls w towards +1 (rank 0) or, three times as hard, towards −1 (rank 1)."""
    w = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        w.weight.zero_()
    target, weight = (1.0, 1.0) if rank == 0 else (-1.0, 3.0)   # gradients −2 and +6 at w = 0: the mean is +2

    def loss_fn(iteration, gen):
        torch.rand(3, generator=gen)   # the stream moves on as a batch draw would
        return weight * ((w.weight - target) ** 2).sum()

    cfg = youla.TrainConfig(iterations=iterations, lr=0.1, grad_clip=1e9, log_every=1, checkpoint_every=1,
                            checkpoint_dir=out_dir, progress=False)
    return w, youla.Trainer(w, loss_fn, cfg)


def _trainer_in_a_two_process_group(rank, init_file, out_dir, iterations):
    """One process of :func:`test_trainer_under_torch_distributed_averages_gradients_and_logs_the_mean_loss`."""
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=2)
    try:
        w, trainer = _opposed_trainer(rank, out_dir, iterations)
        history = trainer.train()
        torch.save({"weight": w.weight.detach().clone(), "history": history}, f"{out_dir}/rank{rank}.pt")
        torch.distributed.barrier()   # neither process closes the group while the other still talks to it
    finally:
        torch.distributed.destroy_process_group()


def test_trainer_under_torch_distributed_averages_gradients_and_logs_the_mean_loss(tmp_path):
    """Two processes whose losses pull one weight opposite ways: the averaged gradient moves both the same way
    (Adam's first step is lr against its sign; unaveraged, each would step towards its own target), the log holds the
    mean of the two losses, and latest.pt keeps both processes' generators."""
    import torch.multiprocessing as mp
    mp.spawn(_trainer_in_a_two_process_group, args=(str(tmp_path / "init"), str(tmp_path), 1), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2)]
    for r in ranks:
        assert float(r["weight"]) == pytest.approx(-0.1, rel=1e-5)
    assert ranks[0]["history"][-1]["loss"] == pytest.approx(2.0)   # (1 + 3) / 2
    ck = torch.load(tmp_path / "latest.pt", weights_only=True)
    assert len(ck["rng_per_process"]) == 2 and not torch.equal(*ck["rng_per_process"])
    # a one-process checkpoint resumed on two processes: rank 1 gets a stream of its own, not rank 0's
    single = tmp_path / "single"
    _opposed_trainer(0, str(single), 1)[1].train()
    mp.spawn(_trainer_in_a_two_process_group, args=(str(tmp_path / "init2"), str(single), 2), nprocs=2, join=True)
    ck = torch.load(single / "latest.pt", weights_only=True)
    assert ck["iteration"] == 2 and not torch.equal(*ck["rng_per_process"])


@settings(max_examples=40, deadline=None)
@given(batch=st.integers(1, 70), world=st.integers(1, 9), seed=st.integers(0, 2 ** 31 - 1))
def test_the_batch_shares_of_the_processes_add_up_and_their_weighted_means_average_to_the_whole_batch_mean(
        batch, world, seed):
    import youla.train as yt
    with pytest.MonkeyPatch.context() as patch:
        if batch < world:
            patch.setattr(yt, "process_rank_world", lambda: (0, world))
            with pytest.raises(ValueError, match=f"a batch of {batch} cannot be split over {world} processes"):
                yt.batch_share(batch)
            return
        shares = []
        for rank in range(world):
            patch.setattr(yt, "process_rank_world", lambda rank=rank: (rank, world))
            shares.append(yt.batch_share(batch))
    sizes = [size for size, _ in shares]
    assert sum(sizes) == batch and max(sizes) - min(sizes) <= 1 and min(sizes) >= 1
    x = np.random.default_rng(seed).normal(size=batch)
    parts = np.split(x, np.cumsum(sizes)[:-1])
    # what the trainer's gradient average sees: the mean over processes of each weighted process mean
    averaged = np.mean([weight * part.mean() for (_, weight), part in zip(shares, parts)])
    assert averaged == pytest.approx(x.mean(), rel=1e-9, abs=1e-12)
