import os

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, settings, strategies as st

import ren

torch.set_num_threads(1)
# "default" (make test, CI): the same examples on every run, so a clean clone's verdict is reproducible; "explore"
# (make test-explore): fresh random examples, 300 per test where a test does not fix its own count — how the
# file-mutation test found a singular-matrix crash on 2026-12-25 that the fixed examples had never drawn
settings.register_profile("default", deadline=None, max_examples=25, print_blob=True, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("explore", deadline=None, max_examples=300, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

KINDS = ("contracting", "lipschitz", "general", "passive")


@pytest.fixture(autouse=True)
def _fresh_global_rng():
    """Each test starts from the same global RNG state, whichever tests ran before it (a test that draws
    from torch's or numpy's global generator must not pass or fail by the order of the suite)."""
    torch.manual_seed(0)
    np.random.seed(0)


@st.composite
def ren_specs(draw, kinds=KINDS, max_dim=6, max_hidden=10, scales=(0.1, 0.3, 1.0)):
    """A REN type, sizes (p < m, p = m, p > m, n = 0, q = 0 all reachable), bounds and options."""
    kind = draw(st.sampled_from(kinds))
    m = draw(st.integers(1, max_dim))
    p = m if kind == "passive" else draw(st.integers(1, max_dim))
    spec = dict(kind=kind, m=m, n=draw(st.integers(0, max_dim)), q=draw(st.integers(0, max_hidden)), p=p,
                alpha_bar=draw(st.sampled_from([1.0, 0.95, 0.7, 0.3])),
                polar=draw(st.booleans()), d22_zero=draw(st.booleans()),
                activation=draw(st.sampled_from(["tanh", "relu"])),
                seed=draw(st.integers(0, 2 ** 31 - 1)),
                scale=draw(st.sampled_from(scales)))
    if kind == "lipschitz":
        spec["gamma"] = draw(st.sampled_from([0.1, 1.0, 5.0, 50.0]))
    if kind == "general":
        g = np.random.default_rng(spec["seed"])
        Lq = g.standard_normal((p, p))
        spec["Q"] = -(Lq @ Lq.T + 0.5 * np.eye(p))
        spec["S"] = 0.5 * g.standard_normal((m, p))
        Lr = g.standard_normal((m, m))
        # R − S Q⁻¹ Sᵀ ≻ 0 with R itself possibly indefinite (allowed unless D22 = 0).
        base = spec["S"] @ np.linalg.solve(spec["Q"], spec["S"].T)
        spec["R"] = base + Lr @ Lr.T + 0.1 * np.eye(m)
        if spec["d22_zero"]:
            spec["R"] = spec["R"] - base + 0.0  # R ≻ 0 required without feedthrough
    if kind == "passive":
        spec["rho"] = draw(st.sampled_from([0.05, 0.5, 2.0]))
        spec["nu"] = draw(st.sampled_from([-1.0, 0.0, 0.9 / (4 * spec["rho"])]))
        if spec["d22_zero"]:
            spec["nu"] = -abs(spec["nu"]) - 0.1  # without feedthrough R = −2νI must be ≻ 0
    return spec


def build(spec, dtype=torch.float64, randomise=True):
    """Build the REN of a spec, then overwrite every direct parameter with random values × scale
    (the guarantee must hold for *any* direct parameters, not only the initialisation)."""
    common = dict(alpha_bar=spec["alpha_bar"], polar=spec["polar"], activation=spec["activation"],
                  seed=spec["seed"], dtype=dtype)
    args = (spec["m"], spec["n"], spec["q"], spec["p"])
    kind = spec["kind"]
    if kind == "contracting":
        model = ren.ContractingREN(*args, d22_zero=spec["d22_zero"], **common)
    elif kind == "lipschitz":
        model = ren.LipschitzREN(*args, gamma=spec["gamma"], d22_zero=spec["d22_zero"], **common)
    elif kind == "general":
        model = ren.GeneralREN(*args, Q=spec["Q"], S=spec["S"], R=spec["R"], d22_zero=spec["d22_zero"], **common)
    else:
        model = ren.PassiveREN(*args, rho=spec["rho"], nu=spec["nu"], d22_zero=spec["d22_zero"], **common)
    if randomise:
        gen = torch.Generator().manual_seed(spec["seed"] + 1)
        with torch.no_grad():
            for name, prm in model.named_parameters():
                if name == "polar_scale":
                    prm.fill_(spec["scale"] * max(1.0, prm.item() ** 0.5))
                elif prm.numel():
                    prm.copy_(torch.randn(prm.shape, generator=gen, dtype=torch.float64).to(dtype)
                              * spec["scale"] / max(1.0, prm.shape[-1]) ** 0.5)
    return model


def supply_matrices(cert, m, p):
    """(Q, S, R) of a certificate, Lipschitz included."""
    if cert.gamma is not None:
        return -np.eye(p) / cert.gamma, np.zeros((m, p)), cert.gamma * np.eye(m)
    return cert.Q, cert.S, cert.R


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
