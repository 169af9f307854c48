"""Render tests: make the shared helpers importable and expose the scene loader as a fixture."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from raster_helpers import get_scene  # noqa: E402


@pytest.fixture(scope="session")
def scene_loader():
    return get_scene
