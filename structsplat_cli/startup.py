"""The CLI's start-up imports and its exit, with less work for Python's cyclic garbage collector.

Importing typer and the commands, and for a heavy command torch and the pipeline
(:mod:`structsplat_cli.main`), makes about 170,000 objects that live as long as the process. As they are
made, the collector's full passes go over all of them again and again and find nothing to free: 0.4–0.5 s
of CPU for ``import structsplat.pipeline`` on the 2-core machine. :func:`imports_frozen` turns the
collector off for the imports, then moves what they made to the permanent generation (``gc.freeze``), so
that no later pass walks it, and turns the collector back on: the run itself collects as before.

At exit the interpreter runs full passes again while it clears its modules; after a reconstruction of the
demo they took 1.2–1.5 s of the 2-core machine's time, spent walking objects that exit frees anyway.
:func:`freeze_for_exit` freezes everything alive just before, so those passes have nothing to walk
(``atexit`` handlers, ``finally`` blocks and the modules' clearing run as before).
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def imports_frozen() -> Iterator[None]:
    """No cyclic garbage collection inside the ``with`` block; what it made is frozen after it (the collector
    is enabled again where it was)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


def freeze_for_exit() -> None:
    """Freeze every object alive, so that the interpreter's collections at exit walk none of them."""
    gc.freeze()
