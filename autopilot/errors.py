"""Exceptions of the controller core, built on the builtins so callers may catch either."""

from __future__ import annotations

__all__ = ["ControllerError", "ModelStructureError"]


class ControllerError(ValueError):
    """An input to the controller core is malformed (wrong shape, unknown option)."""


class ModelStructureError(ControllerError):
    """The model does not have the structure a fast path relies on (e.g. a singular target system)."""
