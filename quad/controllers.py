"""Controllers by name, for the evaluation harness: each makes an object with
``reset()`` and ``control(x17, t, trajectory) -> u (4,)``. New controllers (NGTC) register here
without changing the harness."""
from __future__ import annotations

from typing import Callable, Dict

import numpy as np

from .dfbc import DFBC
from .params import QuadParams

__all__ = ["CONTROLLERS", "register", "make_controller"]

CONTROLLERS: Dict[str, Callable] = {}


def register(name: str):
    def deco(factory):
        CONTROLLERS[name] = factory
        return factory
    return deco


class _DFBCAdapter:
    """DFBC for the harness: generated C by default (``compiled=False``: the numpy path), the
    reference tabulated once per trajectory, as for NGTC."""

    def __init__(self, params, compiled: bool = True):
        from .trajectories import GridReference
        self.ctl = DFBC(params).compiled() if compiled else DFBC(params)
        self._reference = GridReference(lambda tr, t: tr.reference(t), params.dt)

    def reset(self):
        pass

    def control(self, x, t, traj):
        return self.ctl.control(x, self._reference(traj, t))


@register("dfbc")
def _dfbc(params: QuadParams, compiled: bool = True, **_):
    return _DFBCAdapter(params, compiled)


@register("nmpc")
def _nmpc(params: QuadParams, **_):
    from .nmpc import NMPC
    return NMPC(params)


@register("ngtc")
def _ngtc(params: QuadParams, model: str = None, compiled: bool = True, **_):
    import os
    from .ngtc import load_ngtc
    return load_ngtc(model or os.environ.get("NGTC_MODEL", "models/ngtc.pt"), params, compiled)


def make_controller(name: str, params: QuadParams, **options):
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(sorted(CONTROLLERS))}") from None
    return factory(params, **options)
