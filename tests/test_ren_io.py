"""save → load → export round trip, and files that must be refused without running their code."""
import os
import pickle

import numpy as np
import pytest
import torch
from hypothesis import given

import ren
from ren.errors import RENFileError
from conftest import build, ren_specs


@given(spec=ren_specs())
def test_save_load_export_round_trip_is_bit_exact(spec, tmp_path_factory):
    d = tmp_path_factory.mktemp("io")
    model = build(spec, dtype=torch.float32 if spec["seed"] % 2 else torch.float64)
    ren.save(model, d / "m.pt")
    before = torch.random.get_rng_state()
    loaded = ren.load(d / "m.pt")
    assert torch.equal(torch.random.get_rng_state(), before)   # loading drew no random numbers
    assert type(loaded) is type(model) and loaded.config() == model.config()
    for (na, a), (nb, b) in zip(model.named_parameters(), loaded.named_parameters()):
        assert na == nb and a.dtype == b.dtype and torch.equal(a, b)
    ren.export_explicit(model, d / "a.npz")
    ren.export_explicit(loaded, d / "b.npz")
    with np.load(d / "a.npz", allow_pickle=False) as a, np.load(d / "b.npz", allow_pickle=False) as b:
        for name in ren.EXPLICIT_FIELDS:
            assert a[name].dtype == np.float64
            assert np.array_equal(a[name], b[name])
        assert str(a["activation"]) == model.activation
        ref = model.explicit(torch.float64).numpy()
        assert all(np.array_equal(a[k], ref[k]) for k in ren.EXPLICIT_FIELDS)


def test_loading_leaves_torchs_random_generator_alone_and_a_model_built_afterwards_is_still_drawn(tmp_path):
    """A file's model is built without its random initialisation (every parameter is read): a script seeded before
    a load draws the same numbers after it as without the load. The switch ends with the load."""
    for init in ("long_memory", "random"):
        ren.save(ren.LipschitzREN(4, 3, 6, 2, gamma=2.0, init=init, seed=1), tmp_path / f"{init}.pt")
        torch.manual_seed(7)
        expected = torch.randn(5)
        torch.manual_seed(7)
        ren.load(tmp_path / f"{init}.pt")
        assert torch.equal(torch.randn(5), expected)
    a, b = (ren.LipschitzREN(4, 3, 6, 2, gamma=2.0) for _ in range(2))   # after a load: random, and drawn anew
    assert not torch.equal(a.X, b.X) and torch.count_nonzero(a.B2) == a.B2.numel()


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch " + os.environ["NGTC_EVIL_MARKER"],))


def test_malicious_pickle_is_refused_and_not_executed(tmp_path, monkeypatch):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("NGTC_EVIL_MARKER", str(marker))
    path = tmp_path / "evil.pt"
    torch.save({"format": "ngtc-ren", "payload": _Evil()}, path)
    with pytest.raises(RENFileError, match="refused"):
        ren.load(path)
    assert not marker.exists()
    raw = tmp_path / "evil.pkl"
    raw.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(RENFileError):
        ren.load(raw)
    assert not marker.exists()


def _saved(tmp_path):
    model = ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0)
    path = tmp_path / "m.pt"
    ren.save(model, path)
    return model, path


def test_truncated_missing_and_foreign_files_are_refused(tmp_path):
    _, path = _saved(tmp_path)
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "text.pt").write_text("hello")
    torch.save({"a": torch.zeros(3)}, tmp_path / "other.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    for name in ("trunc.pt", "text.pt", "other.pt", "list.pt", "missing.pt"):
        with pytest.raises(RENFileError):
            ren.load(tmp_path / name)
    with pytest.raises(RENFileError):
        ren.load(tmp_path)
    # a text file says what it is not, rather than the unpickler's bare first-opcode error ("KeyError: 101")
    with pytest.raises(RENFileError, match="not a torch file"):
        ren.load(tmp_path / "text.pt")
    if hasattr(os, "mkfifo"):   # a pipe with no writer would block the read for ever
        os.mkfifo(tmp_path / "pipe.pt")
        with pytest.raises(RENFileError, match="not a regular file"):
            ren.load(tmp_path / "pipe.pt")


@pytest.mark.parametrize("mutate, message", [
    (lambda p: p["direct"].__setitem__("X", torch.zeros(3, 3)), "shape"),
    (lambda p: p["direct"]["X"].__setitem__((0, 0), float("nan")), "NaN"),
    (lambda p: p["direct"].pop("B2"), "missing"),
    (lambda p: p["config"].__setitem__("type", "magic"), "unknown model type"),
    (lambda p: p["config"].__setitem__("gamma", -1.0), "no valid REN"),
    (lambda p: p["config"].__setitem__("state_dim", "4"), "integer"),
    (lambda p: p["config"].pop("alpha_bar"), "lacks"),
    # a field this reader does not know may change the model's function: refused, never ignored
    (lambda p: p["config"].__setitem__("output_scale", 10.0), "fields a lipschitz REN does not have: output_scale"),
    (lambda p: p["config"].__setitem__("rho", 0.5), "does not have: rho"),     # another type's field
    (lambda p: p.__setitem__("format_version", 99), "version"),
])
def test_malformed_payloads_are_refused(tmp_path, mutate, message):
    model, path = _saved(tmp_path)
    payload = torch.load(path, weights_only=True)
    mutate(payload)
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(RENFileError, match=message):
        ren.load(tmp_path / "bad.pt")


def test_a_file_read_again_is_its_bytes_afresh_and_never_shares_tensors_with_an_earlier_read(tmp_path):
    """Reads are remembered by the file's bytes: the same bytes give an equal, independent payload (a
    caller writing into one does not change the next), and a file rewritten in place with the same size and time
    stamp (a tampered copy) is its new bytes, not the remembered ones."""
    from ren.io import load_payload
    model, path = _saved(tmp_path)
    first = load_payload(path)
    first["direct"]["D12"].zero_()
    first["config"]["gamma"] = 99.0
    second = load_payload(path)   # the first read was the file's; this one is remembered
    assert second["config"]["gamma"] == 1.0
    assert torch.equal(second["direct"]["D12"], model.D12.detach())
    second["direct"]["D12"].zero_()
    assert torch.equal(load_payload(path)["direct"]["D12"], model.D12.detach())
    stamp = os.stat(path)
    other = ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=1)
    ren.save(other, path)
    os.utime(path, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    assert os.stat(path).st_size == stamp.st_size and os.stat(path).st_mtime_ns == stamp.st_mtime_ns
    assert torch.equal(ren.load(path).D12, other.D12)
    data = bytearray(path.read_bytes())
    at = data.find(other.D12.detach().numpy().tobytes())   # D12's storage, kept raw in the archive
    assert at > 0
    data[at + 2] ^= 0x01   # one bit of D12[0, 0]: same size, same time stamp
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    tampered = ren.load(path).D12.detach()
    assert tampered[0, 0] != other.D12[0, 0] and torch.equal(tampered.flatten()[1:], other.D12.detach().flatten()[1:])


def test_remembered_reads_stay_within_their_byte_budget_the_oldest_going_first(tmp_path, monkeypatch):
    from ren import io as ren_io
    monkeypatch.setattr(ren_io, "_PAYLOADS", type(ren_io._PAYLOADS)())
    paths = []
    for seed in range(3):
        ren.save(ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=seed), tmp_path / f"m{seed}.pt")
        paths.append(tmp_path / f"m{seed}.pt")
    size = max(p.stat().st_size for p in paths)
    monkeypatch.setattr(ren_io, "_PAYLOADS_BYTES", 2 * size)
    for p in paths:
        ren_io.load_payload(p)
    kept = [len(data) for data in ren_io._PAYLOADS]
    assert len(kept) == 2 and sum(kept) <= 2 * size      # the first file went when the third came
    monkeypatch.setattr(ren_io, "_PAYLOADS_BYTES", size // 2)
    ren_io.load_payload(tmp_path / "m0.pt")
    assert len(ren_io._PAYLOADS) == 2                     # a file above the budget is read, not kept
    assert torch.equal(ren.load(paths[0]).D12, ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=0).D12)


def test_reads_from_several_threads_each_get_the_files_own_model(tmp_path):
    from concurrent.futures import ThreadPoolExecutor
    models = [ren.LipschitzREN(3, 4, 8, 2, gamma=1.0, seed=s) for s in range(6)]
    for s, m in enumerate(models):
        ren.save(m, tmp_path / f"m{s}.pt")
    with ThreadPoolExecutor(4) as pool:
        loaded = list(pool.map(lambda i: ren.load(tmp_path / f"m{i % 6}.pt"), range(48)))
    for i, m in enumerate(loaded):
        assert torch.equal(m.D12, models[i % 6].D12)
