"""quad.compare_results: regenerated results against committed ones, leaf by leaf."""
import json
import math
import shutil
import subprocess

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from quad.compare_results import compare_directories, compare_trees, is_machine_measurement, main

RUN = {"controller": "nmpc", "trajectory": "circle_fig3", "mismatch": "force_15N_window", "rmse": 3.7448,
       "crashed": False, "step_time_median_us": 1748.0}


def test_identical_trees_differ_nowhere_and_count_every_number():
    tree = {"runs": [RUN, {**RUN, "controller": "dfbc"}], "_settings": {"knot_dt_s": 0.1, "lr": [1e-3, 2e-3]}}
    report = compare_trees(tree, json.loads(json.dumps(tree)))
    assert report.differences == [] and report.compared == 2 + 1 + 2 and report.ignored == 2


def test_a_moved_number_is_found_with_its_run_and_its_relative_size():
    new = {"runs": [RUN, {**RUN, "controller": "dfbc", "rmse": 3.5715}]}
    report = compare_trees({"runs": [RUN, {**RUN, "controller": "dfbc"}]}, new)
    (d,) = report.differences
    assert d.path == "runs[1]{dfbc, circle_fig3, force_15N_window}.rmse"
    assert d.relative == pytest.approx((3.7448 - 3.5715) / 3.7448) and (d.old, d.new) == (3.7448, 3.5715)


def test_times_and_versions_are_left_out_but_settings_in_seconds_are_compared():
    assert is_machine_measurement("wall_s") and is_machine_measurement("step_time_max_us")
    assert is_machine_measurement("numpy") and not is_machine_measurement("knot_dt_s")
    assert not is_machine_measurement("rmse") and not is_machine_measurement("window_s")
    old = {"wall_s": 93.3, "torch": "2.13.0", "knot_dt_s": 0.1, "solve_time_s": 1.0}
    quiet = compare_trees(old, {**old, "wall_s": 57.9, "torch": "2.14.0", "solve_time_s": 0.5})
    assert quiet.differences == [] and quiet.ignored == 3
    moved = compare_trees(old, {**old, "knot_dt_s": 0.2})
    assert [d.path for d in moved.differences] == ["knot_dt_s"]


@pytest.mark.parametrize("old, new, path", [
    ({"a": 1.0}, {"a": 1.0, "b": 2.0}, "b"),                      # a key on one side only
    ({"a": 1.0, "b": 2.0}, {"a": 1.0}, "b"),
    ({"x": [1.0, 2.0]}, {"x": [1.0, 2.0, 3.0]}, "x (length)"),
    ({"v": "CERTIFIED"}, {"v": "NOT CERTIFIED"}, "v"),
    ({"c": False}, {"c": True}, "c"),                              # a bool is not a number of relative size 1
    ({"c": 0}, {"c": False}, "c"),
    ({"r": 1.0}, {"r": math.inf}, "r"),
    ({"r": math.nan}, {"r": 1.0}, "r"),
    ({"r": {"x": 1.0}}, {"r": 1.0}, "r"),                          # another type
])
def test_anything_but_a_number_that_differs_is_a_difference_of_infinite_size(old, new, path):
    (d,) = compare_trees(old, new).differences
    assert d.path == path and d.relative == math.inf


def test_nan_and_signed_zero_equal_themselves():
    assert compare_trees({"a": math.nan, "b": 0.0, "c": [math.inf]}, {"a": math.nan, "b": -0.0, "c": [math.inf]}
                         ).differences == []


_leaf = st.floats(-1e6, 1e6, allow_nan=False).filter(lambda x: abs(x) > 1e-3)
_trees = st.recursive(_leaf, lambda kids: st.lists(kids, min_size=1, max_size=4)
                      | st.dictionaries(st.sampled_from(["rmse", "beta", "runs", "alpha", "x"]), kids, min_size=1,
                                        max_size=4), max_leaves=25)


def _leaves(tree, path=()):
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            yield from _leaves(v, path + (i,))
    else:
        yield path


def _set(tree, path, value):
    if not path:
        return value
    copy = json.loads(json.dumps(tree))
    node = copy
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return copy


@settings(max_examples=60, deadline=None)
@given(_trees, st.data(), st.floats(1e-9, 0.5), st.booleans())
def test_exactly_the_perturbed_leaf_is_reported_at_its_size_either_way_round(tree, data, rel, shrink):
    """Shrink or grow one leaf of a random tree; the report must name that leaf alone, at its size relative to the
    larger of the two values whichever side is old, and count every number of the tree."""
    paths = list(_leaves(tree))
    target = data.draw(st.sampled_from(paths))
    old = value = tree
    for key in target:
        value = value[key]
    moved = value * (1 - rel) if shrink else value * (1 + rel)
    new = _set(old, target, moved)
    report, backwards = compare_trees(old, new), compare_trees(new, old)
    assert report.compared == backwards.compared == len(paths)
    (d,), (b,) = report.differences, backwards.differences
    expected = rel if shrink else rel / (1 + rel)
    assert d.relative == pytest.approx(expected, rel=1e-6) and d.new == moved and d.old == value
    assert b.relative == d.relative and b.path == d.path


def _write(directory, name, obj):
    path = directory / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


def test_command_on_directories_exits_0_within_1_beyond_and_names_the_leaf(tmp_path, capsys):
    old, new = tmp_path / "old", tmp_path / "new"
    _write(old, "fig3/fig3.json", {"runs": [RUN]})
    _write(new, "fig3/fig3.json", {"runs": [{**RUN, "rmse": RUN["rmse"] * (1 + 1e-9), "step_time_median_us": 6.0}]})
    assert main(["--old", str(old), "--new", str(new)]) == 0
    assert "1 within 1e-06 relative, 0 beyond; 1 times and versions left out" in capsys.readouterr().out
    _write(new, "fig3/fig3.json", {"runs": [{**RUN, "rmse": 3.5715}]})
    assert main(["--old", str(old), "--new", str(new)]) == 1
    out = capsys.readouterr().out
    assert "runs[0]{nmpc, circle_fig3, force_15N_window}.rmse: 3.5715, was 3.7448 (relative 0.046)" in out
    assert main(["--old", str(old), "--new", str(new), "--tolerance", "0.05"]) == 0


def test_a_result_file_on_one_side_only_fails_the_comparison(tmp_path, capsys):
    old, new = tmp_path / "old", tmp_path / "new"
    _write(old, "a.json", {"x": 1.0})
    _write(new, "a.json", {"x": 1.0})
    _write(old, "gone/b.json", {"x": 1.0})
    assert main(["--old", str(old), "--new", str(new)]) == 1
    assert "gone/b.json" in capsys.readouterr().out
    shutil.move(str(old / "gone" / "b.json"), str(new / "b.json"))   # now only in the new results
    assert main(["--old", str(old), "--new", str(new)]) == 1


@pytest.mark.parametrize("case", ["not json", "no new dir", "no old dir", "old is a file", "bad tolerance", "empty"])
def test_unusable_input_gets_one_line_and_exit_2(tmp_path, capsys, case):
    old, new = tmp_path / "old", tmp_path / "new"
    _write(old, "a.json", {"x": 1.0})
    _write(new, "a.json", {"x": 1.0})
    args = ["--old", str(old), "--new", str(new)]
    if case == "not json":
        (new / "a.json").write_text("{'x': 1.0,")
    elif case == "no new dir":
        args[3] = str(tmp_path / "missing")
    elif case == "no old dir":
        args[1] = str(tmp_path / "missing")
    elif case == "old is a file":
        args[1] = str(old / "a.json")
    elif case == "bad tolerance":
        args += ["--tolerance", "nan"]
    else:   # nothing to compare on either side
        (new / "a.json").unlink()
        (old / "a.json").unlink()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    if "dir" in case or "file" in case:   # the line says what is wrong with the path
        assert err.rstrip().endswith("not a directory" if case == "old is a file" else "no such directory"), err


def _git(repo, *args):
    subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@example.org", *args],
                   check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_against_a_git_revision_reads_the_committed_file(tmp_path, capsys):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    _write(repo, "results/t2/t2.json", {"runs": [RUN]})
    _write(repo, "results/pend/certificate.json", {"margin": 0.04})     # tracked, though the pattern matches it
    (repo / ".gitignore").write_text("results/demo/\ncertificate.json\n")
    _git(repo, "add", "-A")
    _git(repo, "add", "-f", "results/pend/certificate.json")
    _git(repo, "commit", "-qm", "results")
    _write(repo, "results/demo/certificate.json", {"margin": 1.0})     # `make demo`'s scratch output: ignored
    assert main(["--new", str(repo / "results")]) == 0
    assert "2 files against git HEAD" in capsys.readouterr().out
    _write(repo, "results/pend/certificate.json", {"margin": 0.05})
    assert main(["--new", str(repo / "results")]) == 1 and "margin: 0.05, was 0.04" in capsys.readouterr().out
    _write(repo, "results/pend/certificate.json", {"margin": 0.04})
    _write(repo, "results/t2/t2.json", {"runs": [{**RUN, "rmse": 1.0}]})
    _write(repo, "results/new/n.json", {"x": 1.0})     # not committed: a file on one side only
    assert main(["--new", str(repo / "results")]) == 1
    out = capsys.readouterr().out
    assert "rmse: 1, was 3.7448" in out and "new/n.json: 0 numbers, 1 differ" in out
    assert main(["--new", str(repo / "results"), "--against", "no-such-rev"]) == 2
    (repo / "results" / "pend" / "certificate.json").unlink()   # committed, not regenerated: one side only too
    reports = compare_directories(repo / "results")
    assert [d.path for d in reports[str(repo / "results" / "pend/certificate.json")].differences] == ["(file)"]
    assert compare_directories(repo / "results")[str(repo / "results" / "t2/t2.json")].largest > 0.7
    outside = tmp_path / "outside"
    _write(outside, "a.json", {"x": 1.0})
    if subprocess.run(["git", "-C", str(outside), "rev-parse"], capture_output=True).returncode != 0:
        assert main(["--new", str(outside)]) == 2      # not in a repository, no --old: one line
