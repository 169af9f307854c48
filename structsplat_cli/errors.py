"""One place that turns library errors into one clear line and an exit code."""

from __future__ import annotations

import sys

import typer

EXIT_FAILURE = 1  # something went wrong while running
EXIT_USAGE = 2  # bad usage or bad input


class UserError(Exception):
    """An error in what the user gave us: printed as one line, exit code 2."""

    exit_code = EXIT_USAGE


class RunError(Exception):
    """A failure while running: printed as one line, exit code 1."""

    exit_code = EXIT_FAILURE


def fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    """Print ``structsplat: error: message`` on stderr and return the Exit to raise."""
    print(f"structsplat: error: {message}", file=sys.stderr)
    return typer.Exit(code)
