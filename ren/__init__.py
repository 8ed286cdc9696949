"""Recurrent Equilibrium Networks with certificates by construction.

Every REN type maps free *direct* parameters to an *explicit* model whose certificate LMI holds
for every parameter value:

- :class:`ContractingREN` — contraction with rate bound ᾱ;
- :class:`LipschitzREN` — incremental ℓ2 gain γ;
- :class:`GeneralREN` — incremental (Q, S, R) supply rate; :class:`PassiveREN` its passive case.

``model.explicit()`` gives the matrices, ``model.certificate()`` the closed-form (P, Λ);
:func:`save` / :func:`load` / :func:`export_explicit` move models to files without executing code.
"""
from .contracting import ContractingREN
from .direct import REN, Certificate
from .errors import RENConstructionError, RENError, RENFileError
from .explicit import (EXPLICIT_FIELDS, BoundStep, Explicit, NumpyStepper, equilibrium, equilibrium_unrolled,
                       explicit_rollout, explicit_step, with_input_low_pass)
from .general import GeneralREN, PassiveREN
from .io import export_explicit, load, save
from .lipschitz import LipschitzREN
from ._kernel import kernel_available

__all__ = [
    "REN", "ContractingREN", "LipschitzREN", "GeneralREN", "PassiveREN", "Certificate", "Explicit",
    "EXPLICIT_FIELDS", "NumpyStepper", "BoundStep", "equilibrium", "equilibrium_unrolled", "explicit_rollout",
    "explicit_step", "with_input_low_pass", "save", "load", "export_explicit", "kernel_available",
    "RENError", "RENConstructionError", "RENFileError",
]
__version__ = "0.1.0"
