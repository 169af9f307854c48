"""Library error types. Each message is one line that names the input and what is wrong.

This module imports nothing heavy, so the command-line tool can report errors without loading torch.
"""

from __future__ import annotations


def first_line(exc: BaseException, limit: int | None = None) -> str:
    """The first line of an exception's message (its type's name where the message is empty), cut to
    ``limit`` characters where one is given."""
    text = str(exc).strip().splitlines()
    line = text[0] if text else type(exc).__name__
    return line if limit is None or not text else line[:limit]


class StructsplatError(Exception):
    """Base of every error the library raises on purpose (bad input or a failed step)."""


class CheckpointError(StructsplatError, ValueError):
    """A checkpoint is missing, unreadable, unsafe, or does not fit the model."""


class PartialOutputError(StructsplatError):
    """The scene is saved, but an optional output could not be made (partial success).

    Raised by ``Reconstruction.save`` after the output folder is published: the fly-through encoder
    failed (``flythrough``), or the Rerun viewer named by ``spawn`` / ``connect`` could not be reached
    (``rerun``). Nothing already written is removed; ``report.json`` lists the failures under ``failed``.

    Args:
        out: the published output folder
        failures: output kind -> one-line reason, e.g. ``{"rerun": "could not send the recording ..."}``
        paths: what was written, output kind -> path (as ``save`` returns it)
    """

    def __init__(self, out: str, failures: dict[str, str], paths: dict[str, str]) -> None:
        self.out = out
        self.failures = dict(failures)
        self.paths = dict(paths)
        what = "; ".join(f"{kind} failed: {reason}" for kind, reason in self.failures.items())
        super().__init__(f"{out}: the scene is saved, but {what}")


class CamerasFileError(ValueError):
    """A camera file that does not follow its format; the message names the file and the problem."""
