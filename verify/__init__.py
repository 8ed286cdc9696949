"""The certificate command: ``python -m verify.certify PATH [--json OUT] [--sdp] [--empirical]``."""

__all__ = ["certify", "main", "render", "InputError", "LoadedModel", "load_model"]


def __getattr__(name):  # lazy, so ``python -m verify.certify`` does not import the module twice
    if name in ("certify", "main", "render"):
        from . import certify as _c
        return getattr(_c, name)
    if name in ("InputError", "LoadedModel", "load_model"):
        from . import loading as _l
        return getattr(_l, name)
    raise AttributeError(name)
