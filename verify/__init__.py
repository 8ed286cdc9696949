"""The certificate command, ``python -m verify.certify PATH [--json OUT] [--sdp] [--empirical]``, and its parts.

``verify.certify`` is the command's module (``verify.certify.certify(path)`` returns the report as a dict,
``verify.certify.main(argv)`` is the command), ``verify.loading`` identifies and reads model files without executing
anything in them. ``main``, ``render``, ``load_model``, ``InputError`` and ``LoadedModel`` are re-exported here.
``verify.small_gain`` is a second command, ``python -m verify.small_gain LOOP.npz --q Q_FILE``: whether a Q's
certified Lipschitz bound proves the small-gain condition on a linear loop's model error.

Examples
--------
>>> import verify
>>> report = verify.certify.certify("models/ngtc.pt")       # doctest: +SKIP
>>> report["verdict"]                                        # doctest: +SKIP
'certified'
"""
import importlib

__all__ = ["certify", "loading", "small_gain", "main", "render", "InputError", "LoadedModel", "load_model"]

_SUBMODULES = ("certify", "loading", "small_gain")
_REEXPORTED = {"main": "certify", "render": "certify", "InputError": "loading", "LoadedModel": "loading",
               "load_model": "loading"}


def __getattr__(name):
    # lazy, so that ``python -m verify.certify`` does not import its module twice; import_module (not
    # ``from . import``, which asks this hook again for the submodule's name) so that a first access works
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _REEXPORTED:
        return getattr(importlib.import_module(f"{__name__}.{_REEXPORTED[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
