"""Typed exceptions of the REN library."""

__all__ = ["RENError", "RENConstructionError", "RENFileError"]


class RENError(Exception):
    """Base class of every error raised by :mod:`ren`."""


class RENConstructionError(RENError, ValueError):
    """A REN cannot be built as asked (sizes, bounds, or a supply rate it cannot certify)."""


class RENFileError(RENError):
    """A file is not a usable REN file (missing, truncated, malformed, or unsafe)."""
