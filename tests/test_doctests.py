"""Every docstring example in the packages runs and shows what it says (the examples are documentation users copy)."""
import doctest
import importlib
import pkgutil

import pytest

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
    import re
    from pathlib import Path

    from verify.certify import certify
    blocks = re.findall(r"^```python\n(.*?)^```", (Path(__file__).resolve().parents[1] / "README.md").read_text(),
                        re.S | re.M)
    assert blocks, "the README has no python example"
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {"__name__": "readme_example"})
    saved = sorted(tmp_path.glob("*.pt"))
    assert saved
    for path in saved:
        assert certify(str(path))["verdict"] == "certified", path
