"""Suite-wide guards: no test may leave global torch state changed for the tests after it.

Also the ``tool`` fixture: a script of ``tools/`` loaded as a module by its name, and ``tests/helpers`` on
``sys.path`` for the modules that many test folders share (``random_objects``, ``headless_chromium``).

Under pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup``) each worker computes with one thread
(torch and OpenMP, set here before torch loads and inherited by the processes the tests start; the cpu
rasteriser follows torch's count), so that two workers share two cores without oversubscribing them; the
tests of a file that defines a module- or session-scoped fixture of its own (a Ray cluster, a reconstruction
several tests read) run on one worker, which builds that fixture once. A conftest's shared fixtures (a path, a
small checkpoint) do not group: each worker builds them at most once wherever their tests run; those in
``SHARED_GROUPS`` (a default reconstruction of the fox) group the tests that use them, whatever their file,
and the tests of a folder in ``ONE_WORKER_FOLDERS`` (the rasteriser's) are one group.
"""

import importlib.util
import os
import sys
from pathlib import Path

if os.environ.get("PYTEST_XDIST_WORKER"):
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[_var] = "1"

import pytest  # noqa: E402
import torch  # noqa: E402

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


@pytest.fixture(scope="session")
def default_fox(tmp_path_factory):
    """``examples/fox`` reconstructed with every default (no official weights in the hub cache, so the bundled
    structsplat-lite, refined by ``--refine auto``) and saved without its fly-through:
    ``(Reconstruction, folder, the paths save returned)``. The bundled model's test and the viewer's read it;
    their files run on one worker (``SHARED_GROUPS``), which reconstructs it once."""
    import structsplat

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HF_HUB_CACHE", str(tmp_path_factory.mktemp("empty-hub-cache")))
        rec = structsplat.reconstruct(Path(__file__).resolve().parents[1] / "examples" / "fox")
    out = tmp_path_factory.mktemp("default_fox") / "fox"
    return rec, out, rec.save(out, flythrough=None)


SHARED_GROUPS = {"default_fox"}
"""The conftest fixtures costly enough that the tests which use them, in any file, run on one worker."""

ONE_WORKER_FOLDERS = ("render",)
"""Folders whose tests run on one worker: the rasteriser's tests check its float64 kernels against the torch
reference, and on a fresh checkout the first float64 call compiles them (about 25 s; ``make install`` caches
the float32 ones the product uses). On one worker that is paid once; the other worker's later float64 calls
load the cache."""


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


def pytest_collection_modifyitems(config, items):
    """The xdist groups of the module doc: a shared costly fixture's, a one-worker folder's, or a file's whose
    tests share a fixture of its own wider than a test."""
    here = Path(__file__).resolve().parent
    for item in items:
        shared = SHARED_GROUPS.intersection(getattr(item, "fixturenames", ()))
        if shared:
            item.add_marker(pytest.mark.xdist_group(min(shared)))
            continue
        folder = Path(item.nodeid.split("::", 1)[0]).parent
        if folder.parent.name == "tests" and folder.name in ONE_WORKER_FOLDERS:
            item.add_marker(pytest.mark.xdist_group(f"tests/{folder.name}"))
            continue
        info = getattr(item, "_fixtureinfo", None)
        for defs in (info.name2fixturedefs.values() if info is not None else ()):
            fixture = defs[-1]
            if fixture.scope == "function" or fixture.argname.startswith("_"):
                continue  # per test, or one of this file's own guards
            code = getattr(fixture.func, "__code__", None)
            if code is None or Path(code.co_filename).name == "conftest.py":
                continue  # pytest's, or a conftest's: built at most once a worker wherever its tests run
            if here in Path(code.co_filename).resolve().parents:  # the file's own
                item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
                break
