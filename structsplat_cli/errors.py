"""The one map from exceptions to a one-line message and an exit code, used by every command.

Exit codes (the same for ``reconstruct``, ``render``, ``batch``, ``eval``, ``train``, ``weights``, ``info``,
``view``):

- 0: success.
- 2: bad usage or bad input, which the user can fix: an option value (:class:`UsageError`, click's
  ``BadParameter``), an input that is missing, unreadable or unsuitable, an output folder that exists,
  a checkpoint that does not fit, a config key. These are the library's deliberate errors
  (``StructsplatError`` and its subclasses, ``FramesError``, ``VideoError``, ``ConfigError``), any
  other ``ValueError``, and ``FileNotFoundError`` / ``NotADirectoryError`` / ``IsADirectoryError`` /
  ``FileExistsError`` (a path the user named).
- 1: failure while running: out of memory, any other ``OSError`` (disk full, permission denied,
  broken pipe), an interrupt, and anything unexpected (a bug: the line says "unexpected error" and
  names the exception type).
- 3: partial success: the output folder is saved, but an optional output could not be made (a
  fly-through encoder error, no Rerun viewer listening for ``--rerun spawn`` / ``connect``); the
  line names what is missing and why (``PartialOutputError``). ``batch`` exits 3 when every input
  is done and some lack such an output, 1 when any input failed.

The message is one line on stderr, ``structsplat: error: ...``; the traceback is printed only with
``--debug``. Commands raise :func:`fail` for errors they detect themselves, and run their work under
:func:`guard` (or :func:`run_guarded`, or the :func:`guarded` decorator), which applies this map.
"""

from __future__ import annotations

import functools
import sys
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import click
import typer

EXIT_FAILURE = 1  # something went wrong while running
EXIT_USAGE = 2  # bad usage or bad input
EXIT_PARTIAL = 3  # the outputs are saved, but an optional one (fly-through, rerun viewer) failed

INTERRUPTED = "interrupted; nothing was written under the output name"


class UsageError(Exception):
    """A bad option value or combination, found before any work starts (exit 2).

    The message names the option and the value, e.g. ``--frames 0: give at least 1 frame``.
    """


def fail(message: str, code: int = EXIT_USAGE) -> typer.Exit:
    """Print ``structsplat: error: message`` on stderr and return the Exit to raise."""
    print(f"structsplat: error: {message}", file=sys.stderr)
    return typer.Exit(code)


def _is_out_of_memory(exc: BaseException) -> bool:
    if isinstance(exc, MemoryError):
        return True
    torch = sys.modules.get("torch")
    oom = getattr(torch, "OutOfMemoryError", None) if torch is not None else None
    return oom is not None and isinstance(exc, oom)


def _usage_types() -> tuple[type[BaseException], ...]:
    from structsplat.errors import StructsplatError

    return (UsageError, click.ClickException, StructsplatError, ValueError, FileNotFoundError,
            NotADirectoryError, IsADirectoryError, FileExistsError)


def exit_code(exc: BaseException) -> int:
    """The exit code for an exception: 2 for bad usage or input, 1 for a failure while running, 3 for
    a saved result that lacks an optional output."""
    from structsplat.errors import PartialOutputError

    if isinstance(exc, KeyboardInterrupt) or _is_out_of_memory(exc):
        return EXIT_FAILURE
    if isinstance(exc, PartialOutputError):
        return EXIT_PARTIAL
    if isinstance(exc, _usage_types()):
        return EXIT_USAGE
    return EXIT_FAILURE


def expected(exc: BaseException) -> bool:
    """Whether the exception is one the map names (False: unexpected, i.e. a bug)."""
    return (isinstance(exc, (KeyboardInterrupt, OSError, *_usage_types())) or _is_out_of_memory(exc))


def message(exc: BaseException, *, interrupted: str = INTERRUPTED) -> str:
    """The one line that describes the exception."""
    if isinstance(exc, KeyboardInterrupt):
        return interrupted
    if isinstance(exc, click.ClickException):
        text = exc.format_message()
    elif isinstance(exc, KeyError) and len(exc.args) == 1:
        text = str(exc.args[0])
    else:
        text = str(exc)
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    if not expected(exc):
        return f"unexpected error: {type(exc).__name__}: {first} (run with --debug for the traceback)"
    if _is_out_of_memory(exc) and "memory" not in first.lower():
        return f"out of memory: {first}"
    return first


def report(exc: BaseException, *, debug: bool = False, interrupted: str = INTERRUPTED) -> typer.Exit:
    """Print the exception's line (and, with ``debug``, its traceback first); return the Exit to raise."""
    if debug and not isinstance(exc, KeyboardInterrupt):
        traceback.print_exception(type(exc), exc, exc.__traceback__)
    return fail(message(exc, interrupted=interrupted), exit_code(exc))


@contextmanager
def guard(*, debug: bool = False, interrupted: str = INTERRUPTED) -> Iterator[None]:
    """Turn any exception raised inside into the map's line and exit code (``typer.Exit`` passes)."""
    try:
        yield
    except (typer.Exit, click.exceptions.Abort, SystemExit):
        raise
    except (Exception, KeyboardInterrupt) as exc:
        raise report(exc, debug=debug, interrupted=interrupted) from None


def guarded(command: Callable | None = None, *, interrupted: str = INTERRUPTED) -> Callable:
    """Decorate a command so that everything it raises goes through :func:`guard`.

    The command's ``debug`` keyword (its ``--debug`` option), when it has one, turns tracebacks on.
    The signature is kept (``functools.wraps``), so typer sees the same options.
    """

    def wrap(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def inner(*args, **kwargs):
            with guard(debug=bool(kwargs.get("debug", False)), interrupted=interrupted):
                return fn(*args, **kwargs)

        return inner

    return wrap(command) if command is not None else wrap


def run_guarded(job: Callable, *, quiet: bool, debug: bool, interrupted: str = INTERRUPTED) -> None:
    """Run ``job(reporter)`` with a progress reporter (silent when ``quiet``) under :func:`guard`."""
    from structsplat.runtime.progress import Reporter, RichReporter

    with guard(debug=debug, interrupted=interrupted):
        reporter = Reporter() if quiet else RichReporter()
        with reporter:
            job(reporter)
