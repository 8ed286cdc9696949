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
