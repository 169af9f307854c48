import hashlib

import pytest


def _make_hub_cache(root, repo_id, files, commit="a" * 40):
    """A local stand-in of the huggingface_hub cache layout: blobs named by sha256, snapshot links."""
    repo = root / ("models--" + repo_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    snap = repo / "snapshots" / commit
    snap.mkdir(parents=True)
    (repo / "blobs").mkdir()
    for name, data in files.items():
        digest = hashlib.sha256(data).hexdigest()
        (repo / "blobs" / digest).write_bytes(data)
        (snap / name).symlink_to(f"../../blobs/{digest}")
    return snap


@pytest.fixture
def make_hub_cache():
    return _make_hub_cache
