"""The packages' public names: every name a module lists in ``__all__`` exists and ``from module import *`` works.
Two defects this caught: ``quad.ngtc.__all__`` named two functions that had been removed, and ``verify``'s lazy
exports recursed on a first access (``import verify; verify.main`` raised RecursionError) — which only a fresh
interpreter shows, since an earlier import of ``verify.certify`` hides it."""
import importlib
import inspect
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ren", "contraction", "verify", "youla", "quad")


def _submodules():
    names = []
    for package in PACKAGES:
        path = importlib.import_module(package).__path__
        names += [m.name for m in pkgutil.walk_packages(path, prefix=f"{package}.")
                  if not m.name.rsplit(".", 1)[-1].startswith("_")]
    return names


def _assert_exports(module):
    exported = getattr(module, "__all__", ())
    missing = [n for n in exported if not hasattr(module, n)]
    assert not missing, f"{module.__name__}.__all__ names what it does not define: {missing}"
    namespace = {}
    exec(f"from {module.__name__} import *", namespace)
    assert set(exported) <= set(namespace)


@pytest.mark.parametrize("name", _submodules())
def test_every_name_a_module_exports_exists(name):
    _assert_exports(importlib.import_module(name))


def test_every_package_exports_its_names_in_a_fresh_interpreter():
    script = ("import importlib, sys\n"
              "module = importlib.import_module(sys.argv[1])\n"
              "assert module.__all__, sys.argv[1] + ' states no __all__'\n"
              "for n in module.__all__:\n"
              "    getattr(module, n)\n")
    for package in PACKAGES:   # one interpreter each: nothing imported before the package itself
        done = subprocess.run([sys.executable, "-c", script, package], cwd=ROOT, capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, f"{package}: {done.stderr.strip().splitlines()[-1:]}"
    for package in PACKAGES:
        _assert_exports(importlib.import_module(package))


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_a_package_imports_from_itself_is_in_its_all(package):
    # A name a package's __init__ imports from its own modules is promised to users; one left out of __all__
    # (youla.LowPassInputOperator was) is missing from `from youla import *` and from the documented API.
    module = importlib.import_module(package)
    own = [n for n, v in vars(module).items() if not n.startswith("_") and callable(v)
           and getattr(v, "__module__", "").startswith(f"{package}.")]
    unlisted = sorted(set(own) - set(module.__all__))
    assert not unlisted, f"{package} imports but does not export: {unlisted}"


@pytest.mark.parametrize("name", _submodules())
def test_every_public_function_and_class_a_module_defines_is_in_its_all(name):
    # a name without a leading underscore is a promise; one defined here but left out of __all__ was either meant
    # to be private (rename it) or missing from the API (quad.train.beyond_rotor_limit, named in the docs, was)
    module = importlib.import_module(name)
    own = [n for n, v in vars(module).items() if not n.startswith("_") and (inspect.isfunction(v) or inspect.isclass(v))
           and getattr(v, "__module__", None) == module.__name__]
    unlisted = sorted(set(own) - set(getattr(module, "__all__", ())))
    assert not unlisted, f"{name} defines but does not export: {unlisted}"
