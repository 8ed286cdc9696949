"""Every docstring example in the packages runs and shows what it says (the examples are documentation users copy),
the README's python examples run, and its results tables state what `results/` holds."""
import doctest
import importlib
import json
import pkgutil
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = ("dfbc", "nmpc", "ngtc")   # the README tables' controller columns, as results/ names them

PACKAGES = ("ren", "contraction", "youla", "quad", "verify")


def _modules():
    for name in PACKAGES:
        pkg = importlib.import_module(name)
        yield name
        for info in pkgutil.walk_packages(pkg.__path__, prefix=name + "."):
            if not info.name.endswith("__main__"):
                yield info.name


@pytest.mark.parametrize("module", sorted(_modules()))
def test_the_docstring_examples_of_the_module_hold(module):
    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS, report=True)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples in {module} failed"


def test_the_readme_python_examples_run_and_what_they_save_certifies(tmp_path, monkeypatch):
    """Each ```python block of the README runs as written (in a scratch folder, for the files it saves), and a REN
    file it writes is certified by ``verify.certify``, as the README says of such files."""
    from verify.certify import certify
    blocks = re.findall(r"^```python\n(.*?)^```", _readme(),
                        re.S | re.M)
    assert blocks, "the README has no python example"
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {"__name__": "readme_example"})
    saved = sorted(tmp_path.glob("*.pt"))
    assert saved
    for path in saved:
        assert certify(str(path))["verdict"] == "certified", path


README_MISMATCH_ROWS = {"none": "none", "+50 % drag": "drag_x1.5", "+30 % τ_mot": "tau_x1.3",
                        "−30 % mass": "mass_x0.7", "+30 % mass": "mass_x1.3", "10 N force": "force_10N",
                        "15 N force": "force_15N", "half the drag": "drag_x0.5", "no drag": "drag_x0"}


def _readme_tables(heading):
    """The markdown tables under the README heading ``heading`` (up to the next heading of its level), as lists of
    rows of stripped cells, bold marks removed."""
    text = _readme()
    level = heading.split(" ")[0]
    start = text.index(heading + "\n")
    end = text.find("\n" + level + " ", start + len(heading))
    tables, rows = [], []
    for line in text[start:end if end > 0 else None].splitlines():
        if re.match(r"^\|[-| ]+\|$", line):   # the header's separator
            continue
        if line.startswith("|"):
            rows.append([c.strip().replace("**", "") for c in line.strip("|").split("|")])
        elif rows:
            tables.append(rows)
            rows = []
    return tables + ([rows] if rows else [])


def _readme() -> str:
    return (ROOT / "README.md").read_text()


def _result(path):
    return json.loads((ROOT / path).read_text())


def _runs(path):
    return _result(path)["runs"]


def _matches(value, shown):
    """``value`` rounded to as many decimals as ``shown`` has is ``shown``."""
    decimals = len(shown.split(".")[1]) if "." in shown else 0
    return f"{value:.{decimals}f}" == shown


def _matches_or_within(value, shown):
    """:func:`_matches`, or, where ``shown`` is a range "a–b" (a number that moves with the host's rounding, e.g. a
    flight that never recovers), ``value`` rounded to its digits lies in it."""
    if "–" not in shown:
        return _matches(value, shown)
    low, high = shown.split("–")
    decimals = len(high.split(".")[1]) if "." in high else 0
    return float(low) <= round(value, decimals) <= float(high)


def _assert_table2(table, bracket):
    """Table II rows against ``results/table2`` (the 5 m cutoff). ``bracket``: what "(x)" after a cell is —
    "no cutoff" (the run's RMSE over the whole 10 s, ``results/table2_no_cutoff``; only after "crash") or "paper"
    (not ours: not checked). Returns the number of cells checked."""
    controllers = [c.lower() for c in table[0][1:] if c.lower() in CONTROLLERS]
    cut = {(r["controller"], r["trajectory"]): r for r in _runs("results/table2/table2.json")
           if r["mismatch"] == "none"}
    whole = {(r["controller"], r["trajectory"]): r for r in _runs("results/table2_no_cutoff/table2_no_cutoff.json")}
    checked = 0
    for row in table[1:]:
        for ctrl, cell in zip(controllers, row[1:]):
            rec = cut[(ctrl, row[0])]
            ours, _, inside = cell.partition(" (")
            if ours == "crash":
                assert rec["crashed"], (row[0], ctrl)
                if bracket == "no cutoff":
                    assert _matches(whole[(ctrl, row[0])]["rmse"], inside.rstrip(")")), (row[0], ctrl, cell)
            else:
                assert not rec["crashed"] and _matches(rec["rmse"], ours), (row[0], ctrl, cell)
            checked += 1
    return checked


def _assert_table3(table):
    """Table III rows ("m ± s (c %)": mean and population std of the runs that did not crash, crash rate) against
    ``results/table3`` and ``results/table3_drag``, for the table's controller columns. Returns the mismatches."""
    runs = _runs("results/table3/table3.json") + _runs("results/table3_drag/table3_drag.json")
    controllers = [c.lower() for c in table[0][1:] if c.lower() in CONTROLLERS]
    for row in table[1:]:
        mismatch = README_MISMATCH_ROWS[row[0]]
        for ctrl, cell in zip(controllers, row[1:]):
            rs = [r for r in runs if r["controller"] == ctrl and r["mismatch"] == mismatch]
            assert len(rs) == 30, (mismatch, ctrl)
            ok = [r["rmse"] for r in rs if not r["crashed"]]
            mean_s, rest = cell.split(" ± ")
            std_s, rate_s = rest.split(" (")
            assert _matches(np.mean(ok), mean_s) and _matches(np.std(ok), std_s), (mismatch, ctrl, cell)
            assert f"{100 * (len(rs) - len(ok)) / len(rs):.0f} %)" == rate_s, (mismatch, ctrl, cell)
    return {README_MISMATCH_ROWS[row[0]] for row in table[1:]}


def test_the_readme_results_tables_are_the_committed_results():
    """The README's Table II and Table III — NGTC's (*Results*) and the baselines' (*Quadrotor*, beside the paper's
    numbers) — state what ``results/`` holds, to the digits shown: a README left stale after the results were
    regenerated (a new model, a new plant) fails here."""
    table2, table3 = _readme_tables("### Results")[:2]
    assert [c.lower() for c in table2[0][1:4]] == [c.lower() for c in table3[0][1:4]] == list(CONTROLLERS)
    assert _assert_table2(table2, "no cutoff") == 18
    assert _assert_table3(table3) == set(README_MISMATCH_ROWS.values())
    baselines2, baselines3 = _readme_tables("## Quadrotor (`quad/`)")[1:3]
    assert _assert_table2(baselines2, "paper") == 12
    assert _assert_table3(baselines3) == set(README_MISMATCH_ROWS.values()) - {"drag_x0.5", "drag_x0"}


def test_the_readme_channels_table_and_certificate_are_the_committed_results():
    """The README's channels table (NGTC section, *Results*) and its certificate paragraph state what
    ``results/channels/channels.json`` and ``results/ngtc_certificate.json`` hold, to the digits shown."""
    channels = _result("results/channels/channels.json")
    table = next(t for t in _readme_tables("### Results") if t[0][1:] == ["DFBC", "NGTC", "reference alone",
                                                                         "surprise alone"])
    rows = ["DFBC", "NGTC", "Q on the reference alone", "Q on the surprise alone"]
    held = {"within": "feasible", "beyond": "beyond_rotor_limit"}
    checked = 0
    for line in table[1:]:
        for row, cell in zip(rows, line[1:]):
            if line[0].startswith("held out"):
                part = held[line[0].split(", ")[1].split(" ")[0]]
                assert _matches(channels["held_out"][row][part], cell), (line[0], row, cell)
            else:
                drag, no_drag = re.fullmatch(r"(\S+) \((\S+)\)", cell).groups()
                flown = channels["trajectories"][line[0]][row]
                assert _matches(flown["drag"], drag) and _matches(flown["no drag"], no_drag), (line[0], row, cell)
            checked += 1
    assert checked == 4 * 7
    cert = _result("results/ngtc_certificate.json")
    text = _readme()
    section = text[text.index("### Certificate\n"):text.index("### Results\n")]
    lam, rel = re.search(r"contraction λ_min = ([\d.]+) \(relative ([\d.]+)", section).groups()
    beta, rate = re.search(r"\|Δx_t\| ≤ ([\d.]+)·([\d.]+)ᵗ", section).groups()
    gamma = re.search(r"Lipschitz γ = ([\d.]+) verified", section).group(1)
    assert cert["verdict"] == "certified" and "**certified**" in section
    assert _matches(cert["margin"]["contraction_lambda_min"], lam)
    assert _matches(cert["margin"]["contraction_relative"], rel)
    assert _matches(cert["certified_bound"]["beta"], beta) and _matches(cert["contraction_rate"], rate)
    assert _matches(cert["lipschitz_bound"], gamma)


def test_the_readme_figure_and_contraction_numbers_are_the_committed_results():
    """The README's Fig. 2 / Fig. 3 RMSEs and the closed-loop contraction fit (NGTC section, *Results*) are those of
    ``results/fig2``, ``results/fig3`` and ``results/contraction``, to the digits shown (Fig. 3's NMPC RMSE as a range:
    that flight never recovers and moves with the host's rounding, and the committed result must lie in it)."""
    text = _readme()
    results = text[text.index("### Results\n"):text.index("### Targets")]
    results = " ".join(results.split())   # the paragraphs' line breaks do not matter
    for fig, pattern in (("fig2", r"\*\*Fig\. 2\*\*[^:]*: DFBC ([\d.]+), NMPC ([\d.]+), NGTC ([\d.]+) m"),
                         ("fig3", r"\*\*Fig\. 3\*\*.*?\(DFBC ([\d.]+), NMPC ([\d.]+(?:–[\d.]+)?), NGTC ([\d.]+) m\)")):
        shown = re.search(pattern, results).groups()
        rmse = {r["controller"]: r["rmse"] for r in _runs(f"results/{fig}/{fig}.json")}
        for ctrl, value in zip(CONTROLLERS, shown):
            assert _matches_or_within(rmse[ctrl], value), (fig, ctrl, value)
    fit = _result("results/contraction/contraction.json")
    ngtc_a, ngtc_b, dfbc_a, dfbc_b = re.search(r"fitted α per 10 ms step \*\*([\d.]+)\*\* \(NGTC, β = ([\d.]+)\) and "
                                               r"([\d.]+) \(DFBC, β = ([\d.]+)\)", results).groups()
    assert _matches(fit["ngtc"]["alpha_per_step"], ngtc_a) and _matches(fit["ngtc"]["beta"], ngtc_b)
    assert _matches(fit["dfbc"]["alpha_per_step"], dfbc_a) and _matches(fit["dfbc"]["beta"], dfbc_b)
