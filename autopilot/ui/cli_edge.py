"""The command-line edge shared by the three programs: one parser style, one error line, one exit.

:func:`run` is where a program's :class:`~autopilot.errors.TetheredError` becomes
``prog: error: message`` on stderr and its exit code (2 for bad input); a SIGINT before the
program installed its own handler exits 130. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any, NoReturn

from autopilot.errors import TetheredError

__all__ = ["ArgumentParser", "HelpFormatter", "UsageError", "run"]


class UsageError(TetheredError):
    """A bad command line (unknown flag, malformed value)."""

    def __init__(self, message: str, prog: str | None = None) -> None:
        super().__init__(message)
        self.prog = prog


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` where a default exists and the help text does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if "(default" in text or default is None or default is False or default == argparse.SUPPRESS \
                or default == []:
            return text
        return super()._get_help_string(action) or text


class ArgumentParser(argparse.ArgumentParser):
    """argparse with :class:`HelpFormatter` (its sub-command parsers too) whose usage errors are
    :class:`UsageError` (one line at the edge), not a print and exit."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see --help)", prog=self.prog)


def run(prog: str, body: Callable[[], int]) -> int:
    """``body()``'s exit code; the project's errors become one line ``prog: error: ...`` and their code."""
    try:
        return body()
    except TetheredError as exc:
        where = exc.prog if isinstance(exc, UsageError) and exc.prog else prog
        print(f"{where}: error: {exc}", file=sys.stderr, flush=True)
        return exc.exit_code
    except KeyboardInterrupt:  # SIGINT before the program's own handler was installed
        print(f"{prog}: interrupted while starting", file=sys.stderr, flush=True)
        return 130
