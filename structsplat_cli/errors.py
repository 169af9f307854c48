"""One place that turns library errors into one clear line and an exit code."""

from __future__ import annotations

import sys
import traceback
from collections.abc import Callable

import typer

EXIT_FAILURE = 1  # something went wrong while running
EXIT_USAGE = 2  # bad usage or bad input


def fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    """Print ``structsplat: error: message`` on stderr and return the Exit to raise."""
    print(f"structsplat: error: {message}", file=sys.stderr)
    return typer.Exit(code)


def classify(exc: BaseException) -> int | None:
    """Exit code for an expected error (2: bad input or usage, 1: failure while running), or None."""
    from structsplat.errors import CheckpointError, StructsplatError
    from structsplat.io.frames import FramesError
    from structsplat.io.video import VideoError
    from structsplat.pipeline import OutOfMemory, OutputExistsError

    if isinstance(exc, OutOfMemory):
        return EXIT_FAILURE
    if isinstance(exc, (FramesError, VideoError, OutputExistsError, CheckpointError)):
        return EXIT_USAGE
    if isinstance(exc, StructsplatError):
        return EXIT_USAGE
    if isinstance(exc, (PermissionError, OSError)):
        return EXIT_FAILURE
    return None


def run_guarded(job: Callable, *, quiet: bool, debug: bool) -> None:
    """Run ``job(reporter)`` with a progress reporter; expected errors become one line and an exit code."""
    from structsplat.progress import Reporter, RichReporter

    reporter = Reporter() if quiet else RichReporter()
    try:
        with reporter:
            job(reporter)
    except typer.Exit:
        raise
    except KeyboardInterrupt:
        raise fail("interrupted; nothing was written under the output name", EXIT_FAILURE) from None
    except Exception as exc:
        code = classify(exc)
        if debug:
            traceback.print_exc()
        if code is None:
            if not debug:
                raise fail(f"unexpected error: {type(exc).__name__}: {exc} (run with --debug for the traceback)",
                           EXIT_FAILURE) from None
            raise typer.Exit(EXIT_FAILURE) from None
        raise fail(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, code) from None
