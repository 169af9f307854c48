"""The package layout (docs/architecture.md): the layer order, no import circle, a small package root.

The import graph is read statically (``ast``) from every module of ``structsplat``: module-level and
function-level imports alike, ``TYPE_CHECKING`` blocks included, since a reader follows them all.
``importlib.import_module`` strings (the lazy public names of ``structsplat/__init__.py`` and
``structsplat/train/__init__.py``) are not edges.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import warnings
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "structsplat"

#: Lowest first. A module may import modules of its own layer and of the layers below it, never above.
#: ``structsplat`` is the package root (``__version__``; its public names are lazy and not edges).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("structsplat", "errors", "types", "runtime"),
    ("geometry",),
    ("formats",),
    ("inputs",),
    ("render",),
    ("weights",),
    ("models",),
    ("cameras",),
    ("refine",),
    ("outputs",),
    ("pipeline",),
    ("batch",),
    ("data",),
    ("train",),
)

#: Upward imports the layout still has, each with its reason. An entry goes when its import goes (a test
#: fails on an entry whose import is gone, so the list cannot outlive it).
KNOWN_UPWARD: dict[tuple[str, str], str] = {}

#: What the package root may hold besides the packages: the public API and the composition.
ROOT_MODULES = {"__init__.py", "types.py", "errors.py", "pipeline.py"}

#: Deprecated aliases kept for one release (CHANGELOG.md, 2026-12-25): old path -> new modules.
ALIASES = {
    "structsplat.compat": ("structsplat.models.compat",),
    "structsplat.flythrough": ("structsplat.outputs.flythrough",),
    "structsplat.metrics": ("structsplat.render.metrics",),
    "structsplat.io": ("structsplat.formats.cameras", "structsplat.formats.ply"),
    "structsplat.io.atomic": ("structsplat.runtime.atomic",),
    "structsplat.io.cameras": ("structsplat.formats.cameras",),
    "structsplat.io.colmap": ("structsplat.formats.colmap",),
    "structsplat.io.depth": ("structsplat.formats.depth",),
    "structsplat.io.exports": ("structsplat.outputs.exports",),
    "structsplat.io.frames": ("structsplat.inputs.frames", "structsplat.inputs.selection"),
    "structsplat.io.gzip_parallel": ("structsplat.formats.gzip_parallel",),
    "structsplat.io.nerfstudio": ("structsplat.formats.nerfstudio",),
    "structsplat.io.ply": ("structsplat.formats.ply",),
    "structsplat.io.preprocess": ("structsplat.inputs.preprocess",),
    "structsplat.io.preview": ("structsplat.outputs.preview",),
    "structsplat.io.rerun": ("structsplat.outputs.rerun",),
    "structsplat.io.sampling": ("structsplat.inputs.selection",),
    "structsplat.io.sog": ("structsplat.formats.sog",),
    "structsplat.io.spz": ("structsplat.formats.spz",),
    "structsplat.io.video": ("structsplat.formats.depth", "structsplat.inputs.video", "structsplat.outputs.video"),
    "structsplat.io.viewer": ("structsplat.outputs.viewer",),
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path) -> set[str]:
    """The structsplat modules ``name`` imports (``from pkg import submodule`` counts as the submodule)."""
    known = _modules()
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".")
                anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # "import structsplat.a.b" names a module; keep the longest known
                target = target.rpartition(".")[0]
            if target.startswith("structsplat") and target != name:
                found.add(target)
    return found


@cache
def _graph() -> dict[str, set[str]]:
    return {name: _imports(name, path) for name, path in _modules().items()}


def _is_alias(name: str) -> bool:
    return name in ALIASES


def _layer(name: str) -> int:
    parts = name.split(".")
    key = parts[1] if len(parts) > 1 else parts[0]
    for i, layer in enumerate(LAYERS):
        if key in layer:
            return i
    raise AssertionError(f"{name}: its package {key!r} is in no layer of LAYERS")


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of ``graph`` as a path that ends where it starts, or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_graph_sees_known_edges():
    graph = _graph()
    assert "structsplat.inputs.frames" in graph["structsplat.inputs.selection"]  # module level
    assert "structsplat.outputs.rerun" in graph["structsplat.outputs.folder"]  # function level (rerun is lazy)
    assert "structsplat.models.presets" in graph["structsplat.pipeline"]


def test_cycle_finder_reports_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_circle():
    graph = {n: {t for t in ts if not _is_alias(t)} for n, ts in _graph().items() if not _is_alias(n)}
    cycle = _cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def _upward(graph: dict[str, set[str]], known) -> list[str]:
    """The imports of ``graph`` that reach a higher layer and are not in ``known``, one line each."""
    return [f"{name} ({LAYERS[_layer(name)][0]}) imports {target} ({LAYERS[_layer(target)][0]})"
            for name, targets in sorted(graph.items()) if not _is_alias(name)
            for target in sorted(targets) if not _is_alias(target) and _layer(target) > _layer(name)
            and (name, target) not in known]


def _gone(graph: dict[str, set[str]], known) -> list[str]:
    """The entries of ``known`` whose import ``graph`` no longer has."""
    return [f"{a} -> {b}" for a, b in known if b not in graph.get(a, ())]


def test_the_upward_check_reports_an_unlisted_upward_import():
    graph = {"structsplat.refine.saved": {"structsplat.pipeline", "structsplat.formats.scene"}}
    assert _upward(graph, {}) == ["structsplat.refine.saved (refine) imports structsplat.pipeline (pipeline)"]
    listed = {("structsplat.refine.saved", "structsplat.pipeline"): "why"}
    assert _upward(graph, listed) == [] and _gone(graph, listed) == []
    assert _gone({"structsplat.refine.saved": set()}, listed) == ["structsplat.refine.saved -> structsplat.pipeline"]


def test_no_module_imports_a_higher_layer():
    upward = _upward(_graph(), KNOWN_UPWARD)
    assert not upward, "\n".join(upward)


def test_known_upward_imports_still_exist():
    gone = _gone(_graph(), KNOWN_UPWARD)
    assert not gone, f"remove from KNOWN_UPWARD: {gone}"


def test_nothing_imports_a_deprecated_alias():
    through = [f"{name} imports {target}" for name, targets in sorted(_graph().items()) if not _is_alias(name)
               for target in sorted(targets) if _is_alias(target)]
    assert not through, "\n".join(through)


def test_no_module_level_getattr_outside_the_lazy_roots():
    """``structsplat`` and ``structsplat.train`` keep ``import structsplat`` torch-free (PEP 562); no other
    module re-exports by ``__getattr__``."""
    lazy = {"structsplat", "structsplat.train"}
    found = [name for name, path in _modules().items()
             if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__"
                    for n in ast.parse(path.read_text(encoding="utf-8")).body)]
    assert sorted(found) == sorted(lazy)


def test_the_package_root_holds_the_api_and_the_composition_only():
    alias_files = {n.split(".")[1] + ".py" for n in ALIASES if n.count(".") == 1 and n != "structsplat.io"}
    files = {p.name for p in PACKAGE.glob("*.py")}
    assert files == ROOT_MODULES | alias_files
    packages = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    in_layers = {key for layer in LAYERS for key in layer}
    assert packages - {"io"} <= in_layers, f"packages in no layer: {packages - {'io'} - in_layers}"


def test_every_package_says_its_job_and_layer():
    for path in sorted(PACKAGE.glob("*/__init__.py")):
        doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8")))
        assert doc and len(doc) > 40, f"{path.relative_to(ROOT)} has no docstring saying its job"


def test_the_aliases_are_what_the_layout_test_lists():
    alias_modules = {n for n, p in _modules().items()
                     if "Deprecated alias of" in (ast.get_docstring(ast.parse(p.read_text(encoding="utf-8"))) or "")}
    assert alias_modules == set(ALIASES)


@pytest.mark.parametrize("old", sorted(ALIASES))
def test_alias_warns_and_gives_the_same_objects(old):
    for name in [m for m in sys.modules if m == old or m.startswith(old + ".")]:
        del sys.modules[name]
    parent = old.rpartition(".")[0]
    if parent in ALIASES:  # an alias package's own warning is its own case, whichever case runs first
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            importlib.import_module(parent)
    with pytest.warns(DeprecationWarning, match=f"{old} is deprecated: import .*{ALIASES[old][0]}"):
        module = importlib.import_module(old)
    tree = ast.parse(_modules()[old].read_text(encoding="utf-8"))
    exported = [(node.module, a.name, a.asname or a.name) for node in tree.body if isinstance(node, ast.ImportFrom)
                and (node.module or "").startswith("structsplat.") for a in node.names]
    assert exported and {m for m, _, _ in exported} == set(ALIASES[old])
    for source, attr, old_name in exported:
        assert getattr(module, old_name) is getattr(importlib.import_module(source), attr), f"{old}.{old_name}"


def test_the_old_name_of_load_scene_views_warns_and_forwards(monkeypatch):
    import structsplat.data.sampling as sampling

    monkeypatch.setattr(sampling, "load_scene_views", lambda *a, **k: ("called", a, k))
    with pytest.warns(DeprecationWarning, match="load_views is deprecated: use load_scene_views"):
        assert sampling.load_views("scene", [0], rebase=False) == ("called", ("scene", [0]), {"rebase": False})


def test_importing_every_module_imports_no_alias():
    """Every module imported in a fresh interpreter, a deprecation warning of ours as an error."""
    names = sorted(n for n in _modules() if not _is_alias(n) and not n.endswith("__main__"))
    code = ("import importlib, sys, warnings\n"
            "warnings.filterwarnings('error', message=r'structsplat\\..* is deprecated', category=DeprecationWarning)\n"
            f"for name in {names!r}:\n    importlib.import_module(name)\n"
            f"loaded = sorted(set(sys.modules) & {set(ALIASES)!r})\n"
            "assert not loaded, loaded\n")
    with warnings.catch_warnings():
        done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
