"""The error convention of the command-line entry points, in one place.

``run_cli(main)`` calls ``main()``; a :class:`~handpose.errors.HandposeError` (a problem the user can fix) is printed
as ``error: <message>`` alone on stderr and the process exits with :data:`~handpose.errors.USER_ERROR_EXIT` (2).
With ``HANDPOSE_VERBOSE=1`` the error is re-raised instead, traceback included. Any other exception is a bug and
keeps its traceback. Use it under ``if __name__ == "__main__":``; ``main`` itself raises, so tests and callers that
import it see the exception.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import TypeVar

from handpose.errors import USER_ERROR_EXIT, HandposeError

T = TypeVar("T")

VERBOSE_ENV = "HANDPOSE_VERBOSE"


def verbose() -> bool:
    """Whether ``HANDPOSE_VERBOSE`` asks for tracebacks (``1``, ``true``, ``yes``, ``on``)."""
    return os.environ.get(VERBOSE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def error_message(err: BaseException) -> str:
    """The user-facing text of ``err``: its message, without the worker traceback that a DataLoader worker wraps
    around an exception it re-raises in the main process ("Caught X in DataLoader worker ... Original Traceback")."""
    text = str(err).strip()
    if "Original Traceback" in text:
        last = [line for line in text.splitlines() if line.strip()][-1]
        name = type(err).__name__
        text = last.split(f"{name}: ", 1)[1] if f"{name}: " in last else last
    return text


def run_cli(main: Callable[[], T]) -> T:
    """``main()``, with a :class:`HandposeError` reported as one ``error: ...`` line and exit status 2."""
    try:
        return main()
    except HandposeError as err:
        if verbose():
            raise
        print(f"error: {error_message(err)}", file=sys.stderr)
        sys.exit(USER_ERROR_EXIT)
