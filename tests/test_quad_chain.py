"""quad.chain: the shipped model's lineage as one resumable command — self-contained, in dependency order,
the recipes that made the shipped files, resumable after a failure. The steps themselves are stood in for by a
fake interpreter (the real ones take hours); what is tested is the chain around them."""
import dataclasses
import json
import stat
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from quad import chain
from quad.chain import STEPS, ChainError, chain_configs, run_chain

REPO = Path(__file__).resolve().parent.parent


def test_the_chain_reads_no_shipped_checkpoint_only_earlier_products(tmp_path):
    out = tmp_path / "c"
    configs = chain_configs(out)
    made = set()
    for step in STEPS:
        reads = chain._reads(configs[step.name])
        assert all(Path(p).parent == out / "models" for p in reads), (step.name, reads)
        assert {Path(p).name for p in reads} <= made, f"{step.name} reads a product of a later step"
        assert configs[step.name]["checkpoint_dir"] == str(out / "runs" / step.name)
        made.add(step.product)
    assert STEPS[-1].product == "ngtc.pt"
    # the last step is the shipped model's own recipe
    shipped = json.loads((REPO / "models" / "ngtc_config.json").read_text())
    assert shipped == json.loads((REPO / STEPS[-1].config).read_text())


@pytest.mark.parametrize("key", ["infeasible_fallback", "eight_teacher"])
def test_a_teacher_named_again_by_another_entry_is_rewritten_with_the_teachers_so_it_stays_among_them(tmp_path, key):
    from quad.distill import load_distill_config
    root = tmp_path / "repo"
    (root / "configs").mkdir(parents=True)
    for step in STEPS:
        (root / step.config).write_text((REPO / step.config).read_text())
    step = STEPS[-1]
    raw = json.loads((root / step.config).read_text())
    raw[key] = raw["teachers"][0]    # an earlier product, named by the teachers and by this entry
    if key == "infeasible_fallback":
        assert raw[key] != raw["infeasible_teacher"]
    (root / step.config).write_text(json.dumps(raw))
    rewritten = chain_configs(tmp_path / "c", root=root)[step.name]
    assert rewritten[key] == str(tmp_path / "c" / "models" / Path(raw[key]).name) and rewritten[key] in rewritten["teachers"]
    # and the shipped files themselves (the chain's products are not made here) make the same config valid
    assert getattr(load_distill_config(raw), key) == raw[key]


def test_a_config_that_reads_a_file_outside_the_chain_is_refused(tmp_path):
    root = tmp_path / "repo"
    (root / "configs").mkdir(parents=True)
    for step in STEPS:
        (root / step.config).write_text((REPO / step.config).read_text())
    raw = json.loads((root / "configs" / "ngtc_distill_R.json").read_text())
    raw["teachers"].append("mirror:models/ngtc_distill_copy_B_it100.pt")   # a kept name no step makes
    (root / "configs" / "ngtc_distill_R.json").write_text(json.dumps(raw))
    with pytest.raises(ChainError, match="step R .*ngtc_distill_copy_B_it100.pt"):
        chain_configs(tmp_path / "c", root=root)
    raw = json.loads((REPO / "configs" / "ngtc_distill_J.json").read_text())
    raw["init_from"] = "models/ngtc_distill_R_it500.pt"    # a product, but of a later step
    (root / "configs" / "ngtc_distill_J.json").write_text(json.dumps(raw))
    with pytest.raises(ChainError, match="step J"):
        chain_configs(tmp_path / "c", root=root)


def _filled(step):
    """The step's config with every default filled in, as the trainer sees it."""
    from quad.distill import load_distill_config
    from quad.train import load_config
    raw = json.loads((REPO / step.config).read_text())
    typed = load_distill_config(raw) if raw.get("method") == "distill" else load_config(step.config, raw)
    return dataclasses.asdict(typed)


@pytest.mark.parametrize("step", STEPS, ids=[s.name for s in STEPS])
def test_each_step_is_the_recipe_recorded_in_the_shipped_file_it_replaces(step):
    # every setting the shipped checkpoint recorded, except where files lived, is what the step's config gives
    # now (fields added since are absent from the older records); a changed config or default fails here
    recorded = torch.load(REPO / "models" / step.product, map_location="cpu", weights_only=True)["metadata"]["config"]
    now = _filled(step)
    skip = {"checkpoint_dir", "init_from", "teachers"}
    differ = {k: (v, now.get(k, "<absent>")) for k, v in recorded.items() if k not in skip and now.get(k, "<absent>") != v}
    assert not differ, differ
    assert len(recorded.get("teachers", [])) == len(now.get("teachers", []))
    if step.take == "latest":
        assert torch.load(REPO / "models" / step.product, map_location="cpu",
                          weights_only=True)["iteration"] == step.iterations


_FAKE = textwrap.dedent('''
    import json, os, shutil, sys
    from pathlib import Path
    args = sys.argv[1:]
    assert args[:4] == ["-u", "-m", "quad.train", "--config"], args
    cfg = json.loads(Path(args[4]).read_text())
    iterations = int(args[6]) if len(args) > 6 and args[5] == "--iterations" else cfg["iterations"]
    name = Path(args[4]).stem
    reads = [t.split(":", 1)[-1] for t in [cfg.get("init_from", "")] + cfg.get("teachers", []) if t not in ("", "zero")]
    missing = [p for p in reads if not Path(p).exists()]
    with open(os.environ["CHAIN_ORDER"], "a") as f:
        f.write(json.dumps({"step": name, "missing": missing}) + "\\n")
    if name == os.environ.get("CHAIN_FAIL"):
        sys.exit(3)
    d = Path(cfg["checkpoint_dir"]); d.mkdir(parents=True, exist_ok=True)
    made = Path(os.environ["CHAIN_CHECKPOINTS"])
    if (made / f"{iterations}_latest.pt").exists():
        shutil.copyfile(made / f"{iterations}_latest.pt", d / "latest.pt")
        shutil.copyfile(made / f"{iterations}_best.pt", d / "best.pt")
    else:   # a count the test did not foresee: written here, by torch
        import torch
        torch.save({"iteration": iterations}, d / "latest.pt")
        torch.save({"iteration": max(1, iterations // 2), "best_validation": 0.5}, d / "best.pt")
''')


def _fake_python(tmp_path, monkeypatch):
    """An interpreter that stands in for each step's training: it records the step and what it reads, and writes the
    checkpoints a run of that many iterations would leave — copied from files made here once, so that no step pays
    for importing torch (~2.6 s a process on this machine, sixteen processes in one test)."""
    made = tmp_path / "checkpoints"
    made.mkdir()
    counts = {json.loads((REPO / s.config).read_text())["iterations"] for s in STEPS}
    for n in counts | {s.iterations for s in STEPS if s.iterations is not None}:
        torch.save({"iteration": n}, made / f"{n}_latest.pt")
        torch.save({"iteration": max(1, n // 2), "best_validation": 0.5}, made / f"{n}_best.pt")
    monkeypatch.setenv("CHAIN_CHECKPOINTS", str(made))
    script = tmp_path / "fake_train.py"
    script.write_text(_FAKE)
    exe = tmp_path / "fakepython"
    exe.write_text(f"#!/bin/sh\nexec {sys.executable} {script} \"$@\"\n")
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    return str(exe)


def test_the_chain_runs_in_order_resumes_after_a_failure_and_takes_the_named_checkpoints(tmp_path, monkeypatch):
    out, order = tmp_path / "c", tmp_path / "order.jsonl"
    monkeypatch.setenv("CHAIN_ORDER", str(order))
    monkeypatch.setenv("CHAIN_FAIL", "J")
    python = _fake_python(tmp_path, monkeypatch)
    with pytest.raises(ChainError, match="step J failed"):
        run_chain(out, workers=2, python=python, say=lambda *_: None)
    ran = [json.loads(line) for line in order.read_text().splitlines()]
    assert all(not r["missing"] for r in ran), ran            # no step started before what it reads existed
    assert {r["step"] for r in ran} == {"stage1", "apg", "L1", "W2", "F", "H", "J"}
    assert not (out / "models" / "ngtc_distill_J_it1400.pt").exists()
    record = json.loads((out / "chain.json").read_text())
    assert len(record["steps"]["J"]["attempts_s"]) == 1 and "product" not in record["steps"]["J"]

    monkeypatch.delenv("CHAIN_FAIL")
    order.write_text("")
    run_chain(out, workers=1, python=python, say=lambda *_: None)
    again = [json.loads(line)["step"] for line in order.read_text().splitlines()]
    # the finished steps are not run again
    assert again == ["J", "R", "V", "copy_A", "copy_F", "copy_O", "split_OV2", "split_OV10", "split_OV18"]
    record = json.loads((out / "chain.json").read_text())
    assert len(record["steps"]["J"]["attempts_s"]) == 2
    for step in STEPS:
        entry = record["steps"][step.name]
        expected = step.iterations if step.take == "latest" else None
        if expected is not None:
            assert entry["iteration"] == expected and "validation" not in entry
        else:   # best.pt of the fake is at half the budget
            budget = json.loads((REPO / step.config).read_text())["iterations"]
            assert entry["iteration"] == max(1, budget // 2) and entry["validation"] == 0.5
        assert (out / "models" / step.product).exists()
    assert record["total_step_s"] >= sum(record["steps"][s.name]["wall_s"] for s in STEPS) - 1e-6


def test_the_command_refuses_bad_arguments_with_one_line(capsys, tmp_path):
    assert chain.main(["--workers", "0", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0
    assert chain.main(["--dry-run", "--out", str(tmp_path / "c")]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in listing] == [s.name for s in STEPS]


def test_a_product_made_by_another_step_or_by_another_config_is_refused_on_resume(tmp_path, monkeypatch):
    # resuming after STEPS changed must not take an old file as a new step's product: here a later version gives
    # the last product's file name to a new step (as ngtc.pt went from split_OV2 to split_OV7, then to
    # split_OV10), then a config changes after its product was made
    out, order = tmp_path / "c", tmp_path / "order.jsonl"
    monkeypatch.setenv("CHAIN_ORDER", str(order))
    python = _fake_python(tmp_path, monkeypatch)
    root = tmp_path / "repo"
    (root / "configs").mkdir(parents=True)
    steps = STEPS[:3]   # stage1 → apg → L1: what the checks need (a product handed on, a config read), 4× faster
    for step in steps:
        (root / step.config).write_text((REPO / step.config).read_text())
    quiet = dict(python=python, say=lambda *_: None, root=root)
    run_chain(out, workers=2, steps=steps, **quiet)
    last = steps[-1]
    later = list(steps[:-1]) + [dataclasses.replace(last, product="moved.pt"),
                                chain.Step("next", last.config, last.product)]
    order.write_text("")
    with pytest.raises(ChainError, match=f"made by step {last.name}, and step next now names"):
        run_chain(out, workers=1, steps=later, **quiet)
    assert order.read_text() == ""                              # refused before any step ran

    raw = json.loads((root / last.config).read_text())
    raw["lr"] = raw["lr"] * 2
    (root / last.config).write_text(json.dumps(raw))
    with pytest.raises(ChainError, match=f"step {last.name}'s config .* changed"):
        run_chain(out, workers=1, steps=steps, **quiet)
    assert order.read_text() == ""
    run_chain(tmp_path / "elsewhere", workers=2, steps=steps, **quiet)   # a fresh folder runs every step anew
    assert len(order.read_text().splitlines()) == len(steps)
    order.write_text("")

    (out / "models" / last.product).unlink()                    # moved aside: that step alone runs again
    run_chain(out, workers=1, steps=steps, **quiet)
    assert [json.loads(line)["step"] for line in order.read_text().splitlines()] == [last.name]
    run_chain(out, workers=1, steps=steps, **quiet)             # and its new product is accepted as done
    assert len(order.read_text().splitlines()) == 1


def test_a_damaged_record_is_refused_before_any_step_runs_not_taken_as_empty(tmp_path, monkeypatch, capsys):
    # an unreadable chain.json taken as "no record" would skip the stale-product check for every product there
    out, order = tmp_path / "c", tmp_path / "order.jsonl"
    monkeypatch.setenv("CHAIN_ORDER", str(order))
    first = STEPS[:2]                                           # the record check does not depend on the length
    quiet = dict(python=_fake_python(tmp_path, monkeypatch), say=lambda *_: None, steps=first)
    run_chain(out, workers=2, **quiet)
    good = (out / "chain.json").read_text()
    (out / "models" / first[-1].product).unlink()               # one step left to run on resume
    for damaged in (good[: len(good) // 2], "[1, 2]", '{"steps": []}', '{"steps": {"%s": 3}}' % first[0].name):
        (out / "chain.json").write_text(damaged)
        order.write_text("")
        with pytest.raises(ChainError, match="chain.json: (unreadable record|not a chain record)"):
            run_chain(out, workers=1, **quiet)
        assert order.read_text() == "", damaged                 # refused before any step ran
    assert chain.main(["--out", str(out)]) == 2                 # the command: one line, before any step
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "chain.json" in err[0], err
    (out / "chain.json").write_text(good)                       # restored: the missing step alone runs
    order.write_text("")
    run_chain(out, workers=1, **quiet)
    assert [json.loads(line)["step"] for line in order.read_text().splitlines()] == [first[-1].name]
