"""The project's own errors: one base, built on the builtins so callers may catch either.

Every error a user can cause (a bad flag, file, key, endpoint, parameter or input) is a
:class:`TetheredError` whose message names the problem and the limit. The programs catch it at
one place, their command-line edge (:func:`autopilot.ui.cli_edge.run`), print one line and exit
with :attr:`TetheredError.exit_code`; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

__all__ = ["ControllerError", "ModelStructureError", "TetheredError"]


class TetheredError(Exception):
    """Base of the project's errors; ``exit_code`` is what a program exits with (2: bad input)."""

    exit_code: int = 2


class ControllerError(TetheredError, ValueError):
    """An input to the controller core is malformed (wrong shape, unknown option)."""


class ModelStructureError(ControllerError):
    """The model does not have the structure a fast path relies on (e.g. a singular target system)."""
