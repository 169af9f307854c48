"""Checking weight files without building the model: shapes against the manifest, and sha256.

``checkpoint_shapes`` reads only headers (safetensors) or memory-maps (torch zip files), so a
1 B-parameter checkpoint is checked in seconds without loading it into memory.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch

from structsplat.weights.loading import (
    CheckpointError,
    KeyReport,
    compare_keys,
    load_state_dict,
    manifest_shapes,
    official_manifest,
)
from structsplat.weights.sources import OFFICIAL, cache_blob_sha256, sha256_file

#: manifest section and key prefixes each official role is checked against
ROLE_CHECKS: dict[str, tuple[str | None, tuple[str, ...]]] = {
    "vggt": ("vggt_1b", ("aggregator.", "camera_head.")),
    "structsplat": ("structsplat_dl3dv", ("gaussian_predictor.",)),
    "dinov3": (None, ()),
}


def checkpoint_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor in a checkpoint, reading as little as possible.

    Args:
        path: a ``.safetensors`` file or a torch file (loaded with ``weights_only=True``)
    """
    path = Path(path)
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
        except (SafetensorError, OSError) as exc:
            raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from None
    if zipfile.is_zipfile(path):
        state = load_state_dict(path, mmap=True)
    else:
        state = load_state_dict(path, mmap=False)
    return {k: tuple(v.shape) for k, v in state.items()}


@dataclass
class VerifyResult:
    """The outcome of verifying one weight file.

    Args:
        role: official role ("vggt", "dinov3", "structsplat") or "custom"
        path: the file checked
        keys: the shape report (None when there is no manifest for this role)
        sha256: the file's sha256
        expected_sha256: the sha256 the hub cache recorded (None when unknown)
        parameters: number of parameters found (restricted to the checked prefixes)
        notes: extra remarks
    """

    role: str
    path: Path
    keys: KeyReport | None
    sha256: str
    expected_sha256: str | None
    parameters: int
    notes: list[str] = field(default_factory=list)

    @property
    def sha_ok(self) -> bool | None:
        return None if self.expected_sha256 is None else self.sha256 == self.expected_sha256

    @property
    def ok(self) -> bool:
        return (self.keys is None or self.keys.ok) and self.sha_ok is not False and not self.notes


def verify_file(path: Path, role: str, *, expected: dict[str, tuple[int, ...]] | None = None,
                hash_file: bool = True) -> VerifyResult:
    """Verify one weight file against the bundled manifest for its role (or ``expected``).

    Args:
        path: the weight file (for "dinov3", the ``model.safetensors`` of the folder)
        role: "vggt", "structsplat", "dinov3", or "custom" with ``expected`` given
        expected: name -> shape to check instead of the manifest
        hash_file: compute the sha256 (slow for multi-GB files) and compare it with the cache's record
    """
    path = Path(path)
    shapes = checkpoint_shapes(path)
    notes: list[str] = []
    if expected is None and role in ROLE_CHECKS:
        section, prefixes = ROLE_CHECKS[role]
        if section is not None:
            expected = manifest_shapes(section)
            shapes = {k: v for k, v in shapes.items() if k.startswith(prefixes)}
    report = compare_keys(expected, shapes, str(path)) if expected is not None else None
    n_params = sum(int(torch.Size(s).numel()) for s in shapes.values())
    if role == "dinov3":
        want = official_manifest()["param_counts"]["dinov3_convnext_large"]
        if n_params != want:
            notes.append(f"{n_params:,} parameters, expected {want:,} for DINOv3 ConvNeXt-L")
        cfg = path.parent / "config.json"
        if not cfg.is_file():
            notes.append(f"{cfg}: config.json missing beside the weights")
        else:
            try:
                json.loads(cfg.read_text())
            except json.JSONDecodeError as exc:
                notes.append(f"{cfg}: not valid JSON ({exc})")
    digest = sha256_file(path) if hash_file else ""
    recorded = cache_blob_sha256(path) if hash_file else None
    return VerifyResult(role, path, report, digest, recorded, n_params, notes)


def official_roles() -> list[str]:
    return list(OFFICIAL)
