"""The end-to-end policy baseline: its file format, its loader's refusals, and the harness controller ``e2e:PATH``."""
import json
import pickle

import numpy as np
import pytest
import torch

from quad import QuadParams
from quad.baselines import EndToEndController, EndToEndPolicy, load_policy, save_policy
from quad.evaluate import fly, main as evaluate_main
from quad.trajectories import TRAJECTORIES
from ren.errors import RENFileError

P = QuadParams()


def _trained_looking(seed=3, hidden=16):
    """A policy whose weights are all non-trivial (the initialisation scales the last layer to ~0)."""
    pi = EndToEndPolicy(P, hidden=hidden, seed=seed)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for prm in pi.parameters():
            prm.add_(0.3 * torch.randn(prm.shape, generator=g))
    return pi


def test_a_saved_policy_loads_back_to_the_same_map_in_float64(tmp_path):
    pi = _trained_looking()
    path = tmp_path / "p.pt"
    save_policy(pi, path, metadata={"note": "x"})
    torch.manual_seed(12345)
    before = torch.get_rng_state()
    back = load_policy(path)
    assert torch.equal(torch.get_rng_state(), before)   # loading leaves a user's random stream where it was
    assert back.hidden == 16 and next(back.parameters()).dtype == torch.float64
    g = torch.Generator().manual_seed(0)
    x, r = torch.randn(64, 17, generator=g), torch.randn(64, 14, generator=g)
    with torch.no_grad():
        want = pi.double()(x.double(), r.double())
        got = back(x.double(), r.double())
    assert torch.equal(got, want)   # float32 weights are exact in float64
    assert float(want.min()) >= 0 and float(want.max()) <= P.u_max
    assert float(want.std()) > 0.1   # the map is not a constant: the comparison above can fail


def test_the_controller_of_an_untrained_policy_commands_hover_thrust_anywhere():
    """Known answer: the initial network's last layer is ~0 with its bias at logit(hover), so u ≈ m g / 4 on every
    rotor whatever the state; a wrong reference slice or feature would still pass this, the harness test below not."""
    pi = EndToEndPolicy(P, seed=0)
    with torch.no_grad():
        pi.net[-1].weight.zero_()
    ctl = EndToEndController(pi, P)
    traj = TRAJECTORIES["hor_loop"]
    rng = np.random.default_rng(0)
    for t in (0.0, 1.23, 7.5):
        u = ctl.control(rng.normal(size=17) * 3, t, traj)
        assert u.shape == (4,) and np.allclose(u, P.mass * P.gravity / 4, rtol=1e-6)  # the bias is float32


def test_the_harness_flies_e2e_path_as_the_policy_itself(tmp_path):
    """``e2e:PATH`` in ``quad.evaluate`` must fly PATH's policy: its RMSE equals a flight of the loaded policy by
    :func:`quad.evaluate.fly` with the reference the policy was trained on (the first 14 DFBC reference entries)."""
    pi = EndToEndPolicy(P, seed=1)
    path = tmp_path / "p.pt"
    save_policy(pi, path)
    out = tmp_path / "e.json"
    assert evaluate_main(["--controllers", f"e2e:{path},dfbc", "--trajectories", "hor_loop", "--crash-error", "30",
                          "--out", str(out), "--workers", "1", "--quiet", "--no-plots"]) == 0
    runs = {r["controller"]: r for r in json.loads(out.read_text())["runs"]}
    traj = TRAJECTORIES["hor_loop"]

    class ByHand:
        def reset(self):
            pass

        def control(self, x, t, tr):
            with torch.no_grad():
                r = torch.as_tensor(tr.reference(np.array([t]))[:, :14])
                return load_policy(path)(torch.as_tensor(x[None]), r)[0].numpy()

    n = int(round(traj.duration / P.dt))
    xs = fly(ByHand(), traj, traj.initial_state(P), np.zeros((n, 3)), P)
    p_ref = traj.sample(np.arange(n + 1) * P.dt)["p"]
    mine = runs[f"e2e:{path}"]
    k = mine["steps"]   # the untrained policy loses the loop; the harness stops at the 30 m rule
    assert k > 200
    rmse = float(np.sqrt(np.mean(np.sum((xs[1:k + 1, :3] - p_ref[1:k + 1]) ** 2, axis=1))))
    assert mine["rmse"] == pytest.approx(rmse, rel=1e-9)
    assert abs(mine["rmse"] - runs["dfbc"]["rmse"]) > 1e-3


def _write(path, obj):
    torch.save(obj, path)
    return path


def _payload(pi):
    return {"kind": "end-to-end-policy", "hidden": pi.hidden,
            "state_dict": {k: v.double() for k, v in pi.net.state_dict().items()}, "metadata": {}}


def test_the_loader_refuses_what_is_not_a_usable_policy_in_one_line(tmp_path):
    pi = EndToEndPolicy(P, hidden=8)
    good = _payload(pi)
    bad = {
        "other kind": {**good, "kind": "ren"},
        "a REN file": None,
        "hidden not an int": {**good, "hidden": "8"},
        "hidden a bool": {**good, "hidden": True},
        "hidden of other sizes": {**good, "hidden": 9},
        "a weight missing": {**good, "state_dict": {k: v for k, v in good["state_dict"].items() if k != "0.bias"}},
        "a weight of the wrong shape": {**good, "state_dict": {**good["state_dict"], "2.weight": torch.zeros(8, 7)}},
        "a NaN weight": {**good, "state_dict": {**good["state_dict"], "4.bias": torch.full((4,), float("nan"))}},
        "an integer weight": {**good, "state_dict": {**good["state_dict"],
                                                    "4.bias": torch.zeros(4, dtype=torch.int64)}},
        "not a dict": [1, 2],
    }
    import ren
    for name, obj in bad.items():
        path = tmp_path / f"{name.replace(' ', '_')}.pt"
        if obj is None:
            ren.save(ren.ContractingREN(2, 3, 4, 1, seed=0), path)
        else:
            _write(path, obj)
        with pytest.raises(RENFileError) as info:
            load_policy(path)
        assert "\n" not in str(info.value) and str(path) in str(info.value), name
    with pytest.raises(RENFileError):
        load_policy(tmp_path / "missing.pt")


class _Boom:
    def __reduce__(self):
        return (exec, ("import pathlib; pathlib.Path('BOOM').write_text('ran')",))


def test_loading_a_policy_file_never_runs_code_from_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.pt"
    with open(path, "wb") as fh:
        pickle.dump({"kind": "end-to-end-policy", "hidden": 8, "state_dict": _Boom()}, fh, protocol=2)
    with pytest.raises(RENFileError):
        load_policy(path)
    assert not (tmp_path / "BOOM").exists()


@pytest.mark.parametrize("args", [["--controllers", "e2e"], ["--controllers", "e2e:"],
                                  ["--controllers", "e2e:no/such.pt"], ["--controllers", "e2e:models/ngtc.pt"],
                                  ["--controllers", "e2e:README.md"]])
def test_evaluate_refuses_an_unusable_policy_in_one_line_before_any_flight(tmp_path, capsys, args):
    code = evaluate_main(args + ["--trajectories", "hor_loop", "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:"), err
    assert not (tmp_path / "x.json").exists()


def test_ngtc_refuses_a_policy_file_as_its_checkpoint(tmp_path, capsys):
    path = tmp_path / "p.pt"
    save_policy(EndToEndPolicy(P, hidden=8), path)
    code = evaluate_main(["--controllers", f"ngtc:{path}", "--trajectories", "hor_loop",
                          "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:"), err


def test_certify_says_a_policy_file_has_nothing_to_certify_in_one_line(tmp_path, capsys):
    """An end-to-end policy is not 'not certified' (no certificate failed): it is unusable input, exit 2, one line."""
    from verify.certify import main as certify_main
    path = tmp_path / "p.pt"
    save_policy(EndToEndPolicy(P, hidden=8), path)
    code = certify_main([str(path)])
    out = capsys.readouterr()
    err = out.err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "end-to-end policy" in err[0] and "CERTIFIED" not in out.out, err
