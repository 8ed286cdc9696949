"""Controllers by name, for the evaluation harness: each makes an object with
``reset()`` and ``control(x17, t, trajectory) -> u (4,)``. New controllers (NGTC, the end-to-end policy) register
here without changing the harness."""
from __future__ import annotations

from typing import Callable, Dict

from .dfbc import DFBC
from .params import QuadParams

__all__ = ["CONTROLLERS", "register", "make_controller", "parse_spec", "check_spec_file", "TAKES_FILE"]

CONTROLLERS: Dict[str, Callable] = {}


def register(name: str):
    """Decorator: register ``factory(params) -> controller`` under ``name`` for :func:`make_controller` and the
    evaluation harness (``--controllers name``)."""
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
def _ngtc(params: QuadParams, model: str = None, compiled: bool = True, a_q_radius: float = None, **_):
    import os
    from .ngtc import load_ngtc
    return load_ngtc(model or os.environ.get("NGTC_MODEL", "models/ngtc.pt"), params, compiled, a_q_radius=a_q_radius)


@register("e2e")
def _e2e(params: QuadParams, model: str = None, **_):
    from .baselines import EndToEndController, load_policy
    if model is None:
        raise ValueError("controller e2e needs a policy file, as e2e:PATH "
                         "(python -m quad.experiments prior writes them)")
    return EndToEndController(load_policy(model, params), params)


# controllers that fly a file's weights, named NAME:PATH; e2e has no default file
TAKES_FILE = ("ngtc", "e2e")


def parse_spec(spec: str):
    """``(name, options)`` for a controller spec: a registered name, ``"ngtc:PATH"`` (NGTC with the Q of the
    checkpoint PATH, so several models fly side by side in one harness run) or ``"e2e:PATH"`` (an end-to-end policy
    written by :func:`quad.baselines.save_policy`); ValueError (one line) otherwise.

    Examples
    --------
    >>> parse_spec("ngtc:runs/x/best.pt")
    ('ngtc', {'model': 'runs/x/best.pt'})
    >>> parse_spec("dfbc")
    ('dfbc', {})
    """
    name, sep, model = spec.partition(":")
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {spec!r}; expected one of {', '.join(sorted(CONTROLLERS))}, ngtc:PATH "
                         f"or e2e:PATH")
    if sep and (name not in TAKES_FILE or not model):
        raise ValueError(f"controller {spec!r}: only ngtc and e2e take a file, as ngtc:PATH or e2e:PATH")
    if name == "e2e" and not sep:
        raise ValueError("controller 'e2e' needs a policy file, as e2e:PATH")
    return name, ({"model": model} if sep else {})


def check_spec_file(spec: str) -> None:
    """Load the file a spec names (``ngtc:PATH``, ``e2e:PATH``) once, so that an unusable one is reported in one line
    before anything flies: ValueError or :class:`ren.errors.RENFileError`. Specs without a file pass."""
    name, options = parse_spec(spec)
    if "model" not in options:
        return
    if name == "e2e":
        from .baselines import load_policy
        load_policy(options["model"])
    else:
        from .ngtc import check_checkpoint
        check_checkpoint(options["model"])


def make_controller(name: str, params: QuadParams, **options):
    """The controller of spec ``name`` (:func:`parse_spec`) for the vehicle ``params``."""
    base, spec_options = parse_spec(name)
    return CONTROLLERS[base](params, **{**spec_options, **options})
