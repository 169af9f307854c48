"""The ``structsplat`` command: a thin typer layer over the library."""
