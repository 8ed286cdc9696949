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
    def __init__(self, params):
        self.ctl = DFBC(params)

    def reset(self):
        pass

    def control(self, x, t, traj):
        return self.ctl.control(x, traj.reference(np.array(t)))


@register("dfbc")
def _dfbc(params: QuadParams, **_):
    return _DFBCAdapter(params)


@register("nmpc")
def _nmpc(params: QuadParams, **_):
    from .nmpc import NMPC
    return NMPC(params)


@register("ngtc")
def _ngtc(params: QuadParams, model: str = None, **_):
    import os
    from .ngtc import load_ngtc
    return load_ngtc(model or os.environ.get("NGTC_MODEL", "models/ngtc.pt"), params)


def make_controller(name: str, params: QuadParams, **options):
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(sorted(CONTROLLERS))}") from None
    return factory(params, **options)
