"""The one exception type that command-line programs turn into a one-line message."""

from __future__ import annotations

import sys
from typing import Callable


class FvlaError(Exception):
    """Bad input or configuration: the message says what is wrong and what to do.

    Command-line programs print it on one line and exit with status 2; library callers
    catch it like any other exception.
    """


def run_command(prog: str, body: Callable[[], None]) -> int:
    """Run a command's body; an FvlaError becomes ``prog: error: message`` and exit status 2."""
    try:
        body()
    except FvlaError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0
