"""Safe checkpoint loading and readable key reports.

Checkpoints are read with safetensors (memory-mapped) or ``torch.load(weights_only=True)``; a file
whose unpickling would need to import or call code is refused, never executed. ``load_into``
loads a state dict into a module with ``strict`` semantics and, on mismatch, raises a
``CheckpointError`` whose message names the checkpoint and the first offending keys.
"""

from __future__ import annotations

import io
import json
import math
import pickle
import pickletools
import warnings
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import torch

from structsplat.errors import CheckpointError, first_line

__all__ = ["CheckpointError", "KeyReport", "compare_keys", "load_into", "load_state_dict"]

SAFE_SUFFIXES = (".safetensors",)
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt")


def load_state_dict(path: str | Path, *, prefix: str | None = None, strip_prefix: bool = False,
                    mmap: bool = True) -> dict[str, torch.Tensor]:
    """Read a checkpoint file into a flat name -> tensor dict, without running any pickled code.

    Args:
        path: a ``.safetensors`` file, or a ``.bin``/``.pt``/``.pth``/``.ckpt`` torch file
        prefix: keep only keys starting with this prefix (e.g. ``"gaussian_predictor."``)
        strip_prefix: remove ``prefix`` from the kept keys
        mmap: memory-map the file so tensors are not copied into RAM until used

    Returns:
        the state dict; tensors keep the stored dtype and live on the CPU.

    Raises:
        CheckpointError: the file is missing, corrupt, needs unpickling of code, or is not a state dict.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: checkpoint file is empty")
    if path.suffix in SAFE_SUFFIXES:
        state = _load_safetensors(path)
    else:
        state = _load_torch(path, mmap=mmap)
    if prefix is not None:
        state = {k: v for k, v in state.items() if k.startswith(prefix)}
        if not state:
            raise CheckpointError(f"{path}: no tensors with prefix {prefix!r} (is this the right checkpoint?)")
        if strip_prefix:
            state = {k[len(prefix):]: v for k, v in state.items()}
    return state


def _load_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file ({first_line(exc, 200)})") from None


def _load_torch(path: Path, *, mmap: bool) -> dict[str, torch.Tensor]:
    try:
        with warnings.catch_warnings():  # the refusal below is the one line the user sees
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            obj = torch.load(str(path), map_location="cpu", weights_only=True, mmap=mmap and zipfile.is_zipfile(path))
    except pickle.UnpicklingError as exc:
        code = [g for g in _pickle_globals(path) if not g.startswith(_TORCH_SAFE_PREFIXES)]
        if code:
            raise CheckpointError(
                f"{path}: refused: loading it would unpickle code ({', '.join(code[:3])}); "
                "convert it to safetensors from a trusted environment") from None
        raise CheckpointError(f"{path}: not a readable torch checkpoint (the weights-only unpickler "
                              f"rejected it: {_reason(str(exc))})") from None
    except Exception as exc:  # torch's unpickler raises arbitrary errors (IndexError, KeyError, ...) on garbage
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({first_line(exc, 200)})") from None
    return _flatten_state(obj, path)


def _flatten_state(obj: object, path: Path) -> dict[str, torch.Tensor]:
    """Accept a plain state dict, or one nested under a common wrapper key."""
    if isinstance(obj, Mapping):
        for wrapper in ("state_dict", "model", "module"):
            inner = obj.get(wrapper)
            if isinstance(inner, Mapping) and inner and all(isinstance(v, torch.Tensor) for v in inner.values()):
                obj = inner
                break
        tensors = {k: v for k, v in obj.items() if isinstance(v, torch.Tensor)}
        if tensors and all(isinstance(k, str) for k in tensors):
            return tensors
    raise CheckpointError(f"{path}: does not hold a state dict (name -> tensor mapping)")


_TORCH_SAFE_PREFIXES = ("torch.", "collections.OrderedDict", "builtins.set", "_codecs.encode", "numpy.")


def _pickle_globals(path: Path, limit: int = 1 << 24) -> list[str]:
    """Names of the globals a pickle would import, found by reading its opcodes (never executed).

    Only used to explain a refusal; the decision itself is ``torch.load(weights_only=True)``'s.
    """
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                name = next((n for n in zf.namelist() if n.endswith("data.pkl")), None)
                data = zf.read(name)[:limit] if name else b""
        else:
            with open(path, "rb") as f:
                data = f.read(limit)
    except (OSError, zipfile.BadZipFile):
        return []
    found: list[str] = []
    stream = io.BytesIO(data)
    strings: list[str] = []
    try:
        while stream.tell() < len(data):  # a legacy torch file is several pickles in a row
            for op, arg, _ in pickletools.genops(stream):
                if op.name == "GLOBAL":
                    found.append(str(arg).replace(" ", "."))
                elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                    found.append(f"{strings[-2]}.{strings[-1]}")
                elif isinstance(arg, str):
                    strings.append(arg)
    except (ValueError, EOFError, IndexError, KeyError):
        pass
    return found


def _reason(detail: str) -> str:
    """The informative line of torch's long weights-only error message."""
    for line in detail.splitlines():
        line = line.strip()
        if line.startswith(("Unsupported", "Trying to", "Can only", "Invalid", "Expected")):
            return line[:200]
    return detail.strip().splitlines()[-1][:200] if detail.strip() else "unknown reason"


@dataclass
class KeyReport:
    """How a state dict fits a set of expected names and shapes.

    Args:
        checkpoint: what is being checked (a file name or a description)
        missing: expected names absent from the state dict
        unexpected: names in the state dict that nothing expects
        mismatched: (name, expected shape, found shape) triples
    """

    checkpoint: str
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def message(self, limit: int = 5) -> str:
        """One readable paragraph naming the checkpoint and the first offending keys."""
        if self.ok:
            return f"{self.checkpoint}: all keys match"
        parts = []
        if self.missing:
            parts.append(f"{len(self.missing)} missing ({_head(self.missing, limit)})")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected ({_head(self.unexpected, limit)})")
        if self.mismatched:
            shown = ", ".join(f"{n}: expected {list(e)}, found {list(f)}" for n, e, f in self.mismatched[:limit])
            more = "" if len(self.mismatched) <= limit else f", … {len(self.mismatched) - limit} more"
            parts.append(f"{len(self.mismatched)} with the wrong shape ({shown}{more})")
        return f"{self.checkpoint}: keys do not fit: " + "; ".join(parts)


def _head(names: list[str], limit: int) -> str:
    shown = ", ".join(names[:limit])
    return shown if len(names) <= limit else f"{shown}, … {len(names) - limit} more"


def compare_keys(expected: Mapping[str, Iterable[int]], found: Mapping[str, torch.Tensor | Iterable[int]],
                 checkpoint: str) -> KeyReport:
    """Compare expected names/shapes with a state dict (or a name -> shape mapping).

    Args:
        expected: name -> shape the model needs
        found: name -> tensor (or shape) the checkpoint holds
        checkpoint: label used in the report
    """
    def shape(v: torch.Tensor | Iterable[int]) -> tuple[int, ...]:
        return tuple(v.shape) if isinstance(v, torch.Tensor) else tuple(int(x) for x in v)

    exp = {k: tuple(int(x) for x in v) for k, v in expected.items()}
    report = KeyReport(checkpoint)
    report.missing = sorted(k for k in exp if k not in found)
    report.unexpected = sorted(k for k in found if k not in exp)
    report.mismatched = [(k, exp[k], shape(found[k])) for k in sorted(exp) if k in found and shape(found[k]) != exp[k]]
    return report


def load_into(module: torch.nn.Module, state: Mapping[str, torch.Tensor], checkpoint: str, *,
              assign: bool = True) -> None:
    """Load ``state`` into ``module`` strictly, with a readable error on any mismatch.

    ``assign=True`` makes the module adopt the given tensors (no copy), so a model built on the
    meta device takes the memory-mapped checkpoint tensors directly and weights sit in memory once.

    Args:
        module: the target module
        state: name -> tensor, already in the module's naming
        checkpoint: label for error messages (usually the file path)
        assign: adopt the tensors instead of copying into existing parameters
    """
    expected = {k: tuple(v.shape) for k, v in module.state_dict(keep_vars=True).items()}
    report = compare_keys(expected, state, checkpoint)
    if not report.ok:
        raise CheckpointError(report.message())
    module.load_state_dict(state, strict=True, assign=assign)


def official_manifest() -> dict:
    """The bundled names and shapes of the official checkpoints (see ``weights/bundled/README.md``)."""
    text = resources.files("structsplat.weights").joinpath("bundled/official_manifest.json").read_text()
    return json.loads(text)


def manifest_shapes(section: str) -> dict[str, tuple[int, ...]]:
    """Name -> shape for one manifest section (``"vggt_1b"`` or ``"structsplat_dl3dv"``)."""
    data = official_manifest()
    if section not in data:
        raise KeyError(f"no manifest section {section!r}; have {[k for k in data if isinstance(data[k], dict)]}")
    return {name: tuple(shape) for name, shape in data[section]["tensors"]}


def count_parameters(shapes: Mapping[str, Iterable[int]], prefix: str = "") -> int:
    """Total number of elements of the named shapes that start with ``prefix``.

    Args:
        shapes: name -> shape
        prefix: only names with this prefix are counted
    """
    return sum(math.prod(s) for k, s in shapes.items() if k.startswith(prefix))
