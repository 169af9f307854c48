"""Suite-wide guards: no test may leave global torch state changed for the tests after it.

Also the ``tool`` fixture: a script of ``tools/`` loaded as a module by its name, and ``tests/helpers`` on
``sys.path`` for the modules that many test folders share (``random_objects``, ``headless_chromium``).
"""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

TOOLS = Path(__file__).resolve().parents[1] / "tools"
sys.path.insert(0, str(Path(__file__).resolve().parent / "helpers"))


@pytest.fixture
def tool():
    """``tool("export_lite")``: ``tools/export_lite.py`` loaded as a module (the scripts are not a package)."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(autouse=True)
def _torch_global_state_is_restored():
    grad, dtype, threads = torch.is_grad_enabled(), torch.get_default_dtype(), torch.get_num_threads()
    yield
    leaked = []
    if torch.is_grad_enabled() != grad:
        leaked.append("grad mode")
        torch.set_grad_enabled(grad)
    if torch.get_default_dtype() != dtype:
        leaked.append("default dtype")
        torch.set_default_dtype(dtype)
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)  # restored silently: thread count changes are legitimate in benchmarks
    assert not leaked, f"the test left global torch state changed: {', '.join(leaked)}"


@pytest.fixture(autouse=True, scope="session")
def _structsplat_cache_is_private(tmp_path_factory):
    """structsplat's own cache (the sha256 cache of weight files) goes to a folder of this run, not ~/.cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("STRUCTSPLAT_CACHE", str(tmp_path_factory.mktemp("structsplat-cache")))
        yield
