"""Where weights come from: local paths, ``hf://`` ids through huggingface_hub and its cache.

A weight spec is either a local path (file or folder) or ``hf://OWNER/REPO[@REVISION][/PATH]``.
Remote files go through ``huggingface_hub`` and its standard cache (``HF_HUB_CACHE``), so weights
downloaded by other tools are reused. Whether the hub is there is asked once, by one metadata
request through huggingface_hub's own HTTP client (:func:`probe_hub`: its proxies, endpoint and token,
a 3 s timeout, no retries). Offline (no answer in time, or ``HF_HUB_OFFLINE=1``, which skips the
request), only the cache is consulted, and a missing file fails at once with the exact file to fetch
and where to place it, instead of huggingface_hub's ~20 s of retries. A 401/403 (the gated DINOv3
repository before its licence is accepted) says where to accept it and how to sign in.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from structsplat.errors import CheckpointError, first_line

HF_SCHEME = "hf://"


class HubUnreachable(CheckpointError):
    """A file is not in the local cache and the hub did not answer (or ``HF_HUB_OFFLINE`` is set)."""

_HF_RE = re.compile(r"^hf://(?P<repo>[\w.\-]+/[\w.\-]+)(?:@(?P<rev>[\w.\-/]+?))?(?:/(?P<path>.+))?$")


@dataclass(frozen=True)
class HubRef:
    """A parsed ``hf://`` reference.

    Args:
        repo_id: ``OWNER/REPO``
        filename: path inside the repository, or None for the whole snapshot
        revision: branch, tag or commit, or None for the default branch
    """

    repo_id: str
    filename: str | None = None
    revision: str | None = None

    def uri(self) -> str:
        rev = f"@{self.revision}" if self.revision else ""
        path = f"/{self.filename}" if self.filename else ""
        return f"{HF_SCHEME}{self.repo_id}{rev}{path}"


@dataclass(frozen=True)
class OfficialWeights:
    """One of the three official checkpoints StructSplat is assembled from.

    Args:
        role: "vggt", "dinov3" or "structsplat"
        repo_id: the Hugging Face repository
        files: files needed from it (all of them)
        alternatives: other file names accepted instead of ``files[0]``
        description: what it is, for messages
        gated: the repository needs its licence accepted on the hub (and a token) before any download
    """

    role: str
    repo_id: str
    files: tuple[str, ...]
    alternatives: tuple[str, ...] = ()
    description: str = ""
    gated: bool = False


OFFICIAL: dict[str, OfficialWeights] = {
    "vggt": OfficialWeights("vggt", "facebook/VGGT-1B", ("model.safetensors",), ("model.pt",),
                            "VGGT-1B geometry encoder and camera head (aggregator.*, camera_head.*)"),
    "dinov3": OfficialWeights("dinov3", "facebook/dinov3-convnext-large-pretrain-lvd1689m",
                              ("config.json", "model.safetensors"), (),
                              "DINOv3 ConvNeXt-L semantic encoder (a transformers folder)", gated=True),
    "structsplat": OfficialWeights("structsplat", "DazzlingSun/structsplat", ("pytorch_model.bin",), (),
                                   "StructSplat Gaussian decoder (gaussian_predictor.* is used)"),
}


def is_hub_spec(spec: str | os.PathLike) -> bool:
    return isinstance(spec, str) and spec.startswith(HF_SCHEME)


def parse_hub_spec(spec: str) -> HubRef:
    """Parse ``hf://OWNER/REPO[@REVISION][/PATH]``."""
    m = _HF_RE.match(spec)
    if not m:
        raise CheckpointError(f"{spec}: not a valid hf:// id (expected hf://OWNER/REPO[@REVISION][/PATH])")
    return HubRef(m["repo"], m["path"], m["rev"])


def cache_dir() -> Path:
    """The huggingface_hub cache folder in force (``HF_HUB_CACHE``, ``HF_HOME`` or the default)."""
    from huggingface_hub import constants

    return Path(os.environ.get("HF_HUB_CACHE") or constants.HF_HUB_CACHE)


#: seconds the hub probe waits for a connection and for each read (huggingface_hub's own timeouts)
PROBE_TIMEOUT = 3.0


def hub_endpoint() -> str:
    """The hub endpoint in force: ``HF_ENDPOINT`` (read now, so a change after import counts) or the default."""
    from huggingface_hub import constants

    return (os.environ.get("HF_ENDPOINT") or constants.ENDPOINT).rstrip("/")


def hub_offline_by_setting() -> bool:
    """Whether ``HF_HUB_OFFLINE`` says offline, now or when huggingface_hub was imported (which then refuses
    every request itself); then nothing is tried at all."""
    from huggingface_hub import constants

    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on") or \
        bool(constants.HF_HUB_OFFLINE)


@dataclass(frozen=True)
class HubProbe:
    """What one metadata request to the hub answered.

    Args:
        reachable: the endpoint answered with an HTTP status (any: a 401 or 404 is an answer)
        status: that status, or None when nothing answered in time (or ``HF_HUB_OFFLINE`` is set)
        detail: one line on what happened, for messages
    """

    reachable: bool
    status: int | None = None
    detail: str = ""

    @property
    def denied(self) -> bool:
        """The hub refused the file to this client (401/403: gated or private, licence not accepted here)."""
        return self.status in (401, 403)


def probe_hub(repo_id: str = "DazzlingSun/structsplat", filename: str = "pytorch_model.bin", *,
              revision: str | None = None, timeout: float = PROBE_TIMEOUT) -> HubProbe:
    """One HEAD request for a file's metadata through huggingface_hub, with its timeouts and no retries.

    It goes through huggingface_hub's HTTP client, so ``HTTPS_PROXY``/``HTTP_PROXY``, ``HF_ENDPOINT``,
    certificates and the token (``HF_TOKEN`` or ``hf auth login``) apply as they do to downloads.
    ``HF_HUB_OFFLINE=1`` means offline without a request. Nothing is downloaded.

    Args:
        repo_id: repository of the file asked about
        filename: the file
        revision: branch, tag or commit (default branch when None)
        timeout: seconds for the connection and for each read
    """
    if hub_offline_by_setting():
        return HubProbe(False, None, "HF_HUB_OFFLINE is set")
    from huggingface_hub import get_hf_file_metadata, hf_hub_url
    from huggingface_hub.errors import HfHubHTTPError

    endpoint = hub_endpoint()
    url = hf_hub_url(repo_id, filename, revision=revision, endpoint=endpoint)
    try:
        get_hf_file_metadata(url, timeout=timeout, endpoint=endpoint, retry_on_errors=False)
    except HfHubHTTPError as exc:
        response = getattr(exc, "response", None)
        status = getattr(response, "status_code", None)
        return HubProbe(status is not None, status, first_line(exc, 200))
    except Exception as exc:  # noqa: BLE001 - timeouts, refused connections, proxy and TLS errors: no answer
        return HubProbe(False, None, f"{type(exc).__name__}: {first_line(exc, 200)}")
    return HubProbe(True, 200, "ok")


def hub_reachable(timeout: float = PROBE_TIMEOUT) -> bool:
    """Whether the hub endpoint answers a metadata request within ``timeout`` (see :func:`probe_hub`)."""
    return probe_hub(timeout=timeout).reachable


def access_denied_message(ref: HubRef, filename: str, status: int | None) -> str:
    """One line for a 401/403 from the hub: what to accept where, and how to sign in."""
    page = f"{hub_endpoint()}/{ref.repo_id}"
    gated = next((w for w in OFFICIAL.values() if w.repo_id == ref.repo_id and w.gated), None)
    what = "the repository is gated" if gated else "the repository is gated or private"
    return (f"{ref.uri()}: the hub refused {filename} (HTTP {status}): {what}; accept the licence on the model "
            f"page {page} (signed in to your account), then run 'hf auth login' or set HF_TOKEN to a token of "
            "that account, and run again")


def _denied_status(exc: BaseException) -> int | None:
    """401 or 403 where the hub answered so to this error or to one it was raised from (huggingface_hub
    turns a 403 on the metadata request into a cache miss ``from`` the HTTP error), else None."""
    seen: BaseException | None = exc
    for _ in range(8):
        if seen is None:
            break
        status = getattr(getattr(seen, "response", None), "status_code", None)
        if status in (401, 403):
            return status
        seen = seen.__cause__ or seen.__context__
    return None


def cached_file(ref: HubRef, filename: str, cache: Path | None = None) -> Path | None:
    """The cached copy of one file of a hub repository, or None (no network access)."""
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(ref.repo_id, filename, cache_dir=str(cache or cache_dir()),
                                   revision=ref.revision)
    return Path(found) if isinstance(found, str) else None


def expected_cache_path(ref: HubRef, filename: str, cache: Path | None = None) -> Path:
    """Where huggingface_hub keeps a file once downloaded (the snapshot folder of the revision)."""
    root = (cache or cache_dir()) / ("models--" + ref.repo_id.replace("/", "--"))
    return root / "snapshots" / "<commit>" / filename


def offline_message(ref: HubRef, files: list[str], cache: Path | None = None) -> str:
    """One line naming exactly the files to place and where, for an offline machine."""
    wanted = ", ".join(files)
    where = expected_cache_path(ref, files[0], cache).parent.parent
    return (f"{ref.uri()}: not in the local cache and the hub is unreachable (offline); "
            f"download {wanted} from https://huggingface.co/{ref.repo_id} on a connected machine and either "
            f"pass the local path instead of the hf:// id, or copy the cache folder {where.parent} "
            f"to the same place here (HF_HUB_CACHE={cache or cache_dir()})")


def resolve(spec: str | os.PathLike, *, files: tuple[str, ...] | None = None, alternatives: tuple[str, ...] = (),
            cache: Path | None = None, online: bool | None = None, progress: bool = True) -> Path:
    """Turn a weight spec into a local path, downloading through huggingface_hub when online.

    Args:
        spec: a local file or folder, or ``hf://OWNER/REPO[@REV][/PATH]``
        files: for a repository-level hf:// id, the files needed (the folder holding them is returned)
        alternatives: file names accepted in the cache instead of ``files[0]`` (VGGT-1B's ``model.pt``
            for its ``model.safetensors``); a download fetches ``files`` as given
        cache: huggingface_hub cache folder (default: the one in force)
        online: force online/offline; None probes the hub for the first missing file (:func:`probe_hub`)
        progress: show huggingface_hub's download progress

    Returns:
        the local file (for a file spec) or folder (for a repository spec).
    """
    if not is_hub_spec(spec):
        path = Path(spec).expanduser()
        if not path.exists():
            raise CheckpointError(f"{path}: weights not found (no such file or folder)")
        return path
    ref = parse_hub_spec(str(spec))
    wanted = [ref.filename] if ref.filename else list(files or ())
    if not wanted:
        raise CheckpointError(f"{spec}: name a file (hf://OWNER/REPO/FILE) or the files to fetch")
    local = [cached_file(ref, f, cache) for f in wanted]
    if local[0] is None and not ref.filename:
        local[0] = next((p for p in (cached_file(ref, a, cache) for a in alternatives) if p is not None), None)
    if all(p is not None for p in local):
        return local[0] if ref.filename else local[0].parent
    missing = [f for f, p in zip(wanted, local, strict=True) if p is None]
    if online is None:
        probe = probe_hub(ref.repo_id, missing[0], revision=ref.revision)
        if probe.denied:
            raise CheckpointError(access_denied_message(ref, missing[0], probe.status))
        online = probe.reachable
    if not online:
        raise HubUnreachable(offline_message(ref, missing, cache))
    return _download(ref, wanted, cache, progress)


def _download(ref: HubRef, files: list[str], cache: Path | None, progress: bool) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.utils import HfHubHTTPError, disable_progress_bars, enable_progress_bars

    (enable_progress_bars if progress else disable_progress_bars)()
    paths = []
    for name in files:
        try:
            paths.append(Path(hf_hub_download(ref.repo_id, name, revision=ref.revision,
                                              cache_dir=str(cache or cache_dir()), endpoint=hub_endpoint())))
        except (HfHubHTTPError, OSError) as exc:
            status = _denied_status(exc)
            if status is not None:
                raise CheckpointError(access_denied_message(ref, name, status)) from None
            raise CheckpointError(f"{ref.uri()}: download of {name} failed ({first_line(exc, 200)})") from None
    return paths[0] if ref.filename else paths[0].parent


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    """Hex sha256 of a file, read in 4 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def cache_blob_sha256(path: Path) -> str | None:
    """The sha256 huggingface_hub recorded for a cached file, if it is an LFS blob.

    In the cache, a snapshot file links to ``blobs/<etag>``; for LFS files the etag is the
    sha256 of the content, which makes an offline integrity check possible.
    """
    target = Path(os.path.realpath(path))
    if target.parent.name == "blobs" and re.fullmatch(r"[0-9a-f]{64}", target.name):
        return target.name
    return None


def official_cache_status(cache: Path | None = None) -> dict[str, dict[str, Path | None]]:
    """For each official role, file name -> its cached path (None when absent); no network access.

    The first file of a role is satisfied by any of its alternatives (``model.pt`` for VGGT-1B).
    """
    status: dict[str, dict[str, Path | None]] = {}
    for role, spec in OFFICIAL.items():
        ref = HubRef(spec.repo_id)
        found: dict[str, Path | None] = {}
        for i, name in enumerate(spec.files):
            path = cached_file(ref, name, cache)
            if path is None and i == 0:
                for alt in spec.alternatives:
                    path = cached_file(ref, alt, cache)
                    if path is not None:
                        name = alt
                        break
            found[name] = path
        status[role] = found
    return status
