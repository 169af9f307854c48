"""The ``structsplat`` entry point: the allocator's re-run first, then the typer application.

The heavy commands run once more under a preloaded allocator (:mod:`structsplat.runtime.allocator`).
Whether to do so needs the argument list only, so it is decided before typer and the commands' modules
(:mod:`structsplat_cli.app`) are imported: the process that re-runs itself imports neither. The re-run
process imports them, and a heavy command the pipeline (torch) too, with the garbage collector paused,
and freezes what is alive when the command ends (:mod:`structsplat_cli.startup`). The pipeline is
imported up front because every heavy command needs it and its first import would otherwise fall in an
option check, outside the pause.
``python -m structsplat_cli.main`` (as under ``torchrun``) runs :func:`main` too.
"""

from __future__ import annotations

import sys


def main() -> None:
    """Run ``structsplat`` with ``sys.argv``: a heavy command re-runs under the allocator first."""
    from structsplat.runtime.allocator import HEAVY_COMMANDS, rerun_under_preload

    args = sys.argv[1:]
    heavy = bool(args) and args[0] in HEAVY_COMMANDS
    if heavy:
        rerun_under_preload(args)
    from structsplat_cli.startup import freeze_for_exit, imports_frozen

    with imports_frozen():
        if heavy:
            import structsplat.pipeline  # noqa: F401  (torch, the models, the stages)
        from structsplat_cli.app import app
    try:
        app()
    finally:
        freeze_for_exit()


if __name__ == "__main__":
    main()
