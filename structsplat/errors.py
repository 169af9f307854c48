"""Library error types. Each message is one line that names the input and what is wrong.

This module imports nothing heavy, so the command-line tool can report errors without loading torch.
"""

from __future__ import annotations


class StructsplatError(Exception):
    """Base of every error the library raises on purpose (bad input or a failed step)."""


class CheckpointError(StructsplatError, ValueError):
    """A checkpoint is missing, unreadable, unsafe, or does not fit the model."""
