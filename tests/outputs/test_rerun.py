"""structsplat.outputs.rerun: write a small scene with ``save:``, or stream it with ``connect=`` to a real rerun
receiver, and read the .rrd back with rerun's reader."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import time
import warnings
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun_cli
import torch

from structsplat.outputs import rerun as rrio
from structsplat.outputs.rerun import ELLIPSOID_SIGMAS, log_reconstruction, parse_target
from structsplat.runtime.atomic import atomic_path
from structsplat.types import Cameras, Gaussians

S, H, W = 3, 6, 8
NAMES = ["img 01.jpg", "b/c", "plain"]  # a space and a slash must stay inside one path part
RDF = [3, 2, 5]  # rerun's ViewDir codes for Right, Down, Forward
PARENT_FROM_CHILD = 1


def _rot(axis: str, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "y":
        return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _cameras(n: int, names: list[str] | None = None, width: int = W, height: int = H) -> Cameras:
    """Cameras with non-symmetric rotations and distinct translations (world-to-camera)."""
    ext, ks = [], []
    for i in range(n):
        r = _rot("y", 0.3 * i) @ _rot("z", 0.2 + 0.1 * i)
        t = torch.tensor([[0.5 * i - 0.2], [0.1 * i + 0.3], [1.0 + 0.25 * i]], dtype=torch.float64)
        ext.append(torch.cat([r, t], dim=1))
        ks.append(torch.tensor([[10.0 + i, 0.0, width / 2], [0.0, 11.0 + i, height / 2 + 0.5], [0.0, 0.0, 1.0]],
                               dtype=torch.float64))
    return Cameras(torch.stack(ext).float(), torch.stack(ks).float(), width, height, names=names or [])


def _gaussians(n: int, seed: int = 0, equal_opacity: bool = False) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1)
    quats[:, 0] = quats[:, 0].abs()
    opac = torch.full((n,), 0.5) if equal_opacity else torch.randperm(n, generator=g).float().add(1.0) / (n + 2)
    return Gaussians(
        means=torch.randn(n, 3, generator=g),
        quats=quats,
        scales=torch.rand(n, 3, generator=g) * 0.05 + 0.01,
        opacities=opac,
        colors=torch.rand(n, 3, generator=g) * 1.4 - 0.2,  # leaves [0, 1]: must be clamped
    )


def _scene(n_gauss: int = 40, n_fly: int = 4) -> dict:
    rng = np.random.default_rng(1)
    depths = rng.uniform(0.5, 3.0, (S, H, W)).astype(np.float32)
    depths[0, 0, 0] = np.nan
    depths[1, 2, 3] = -1.0
    fly = _cameras(n_fly, width=5, height=4)
    return dict(
        images=rng.integers(0, 256, (S, H, W, 3), dtype=np.uint8),
        cameras=_cameras(S, NAMES),
        depths=depths,
        gaussians=_gaussians(n_gauss),
        flythrough_frames=[rng.integers(0, 256, (4, 5, 3), dtype=np.uint8) for _ in range(n_fly)],
        flythrough_cameras=fly,
    )


def _read(path: Path, *, footer: bool = True) -> tuple[dict, dict, set]:
    """{entity: {column: [rows]}}, {entity: {column: [frame per row]}} and the timeline names.

    ``footer``: the file must end with rerun's footer (a stream closed by its writer); a receiver that
    is stopped writes none, and the reader then reads up to the last complete message.
    """
    with warnings.catch_warnings():
        if not footer:
            warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = rr.chunk.RrdReader(path)
    if footer:
        reader.store()  # needs the footer: proves the stream was closed before the file got its name
    cols: dict = defaultdict(lambda: defaultdict(list))
    frames: dict = defaultdict(lambda: defaultdict(list))
    timelines: set = set()
    for chunk in reader.stream():
        rb = chunk.to_record_batch()
        timelines.update(chunk.timeline_names)
        frame = rb.column("frame").to_pylist() if "frame" in rb.schema.names else [None] * rb.num_rows
        for name in rb.schema.names:
            if ":" in name:
                cols[chunk.entity_path][name] += rb.column(name).to_pylist()
                frames[chunk.entity_path][name] += frame
    return cols, frames, timelines


def _cam_path(name: str) -> str:
    return "/world/cameras/" + rr.escape_entity_path_part(name)


def _col_major(flat: list[float], n: int) -> np.ndarray:
    return np.asarray(flat, dtype=np.float64).reshape(n, n).T


def test_saved_recording_round_trips(tmp_path: Path) -> None:
    scene = _scene()
    out = tmp_path / "sub" / "scene.rrd"
    assert log_reconstruction(f"save:{out}", max_points=25, max_ellipsoids=7, **scene) == out
    assert sorted(p.name for p in out.parent.iterdir()) == ["scene.rrd"]  # no temporary left
    _check_scene(*_read(out), scene)


def _check_scene(cols: dict, frames: dict, timelines: set, scene: dict) -> None:
    """Every logged part of ``scene`` (max_points=25, max_ellipsoids=7) is in the recording, exactly."""
    assert timelines == {"frame"}
    assert cols["/world"]["ViewCoordinates:xyz"] == [[RDF]]

    cams: Cameras = scene["cameras"]
    c2w = cams.c2w_4x4.double().numpy()
    for i, name in enumerate(NAMES):
        p = _cam_path(name)
        (trans,) = cols[p]["Transform3D:translation"]
        np.testing.assert_allclose(trans[0], c2w[i, :3, 3], atol=1e-5)
        np.testing.assert_allclose(trans[0], cams.centers[i].double().numpy(), atol=1e-5)
        (mat,) = cols[p]["Transform3D:mat3x3"]
        np.testing.assert_allclose(_col_major(mat[0], 3), c2w[i, :3, :3], atol=1e-6)
        assert cols[p]["Transform3D:relation"] == [[PARENT_FROM_CHILD]]
        (k,) = cols[p]["Pinhole:image_from_camera"]
        np.testing.assert_allclose(_col_major(k[0], 3), cams.intrinsics[i].double().numpy(), atol=1e-6)
        assert cols[p]["Pinhole:resolution"] == [[[float(W), float(H)]]]
        assert cols[p]["Pinhole:camera_xyz"] == [[RDF]]
        (img,) = cols[p + "/image"]["Image:buffer"]
        np.testing.assert_array_equal(np.asarray(img[0], np.uint8), scene["images"][i].reshape(-1))
        fmt = cols[p + "/image"]["Image:format"][0][0]
        assert (fmt["width"], fmt["height"]) == (W, H)
        (dep,) = cols[p + "/depth"]["DepthImage:buffer"]
        got = np.frombuffer(np.asarray(dep[0], np.uint8).tobytes(), np.float32).reshape(H, W)
        want = scene["depths"][i].copy()
        want[~(np.isfinite(want) & (want > 0))] = 0.0
        np.testing.assert_array_equal(got, want)
        assert cols[p + "/depth"]["DepthImage:meter"] == [[1.0]]

    g: Gaussians = scene["gaussians"]
    top25 = torch.sort(torch.argsort(g.opacities, descending=True)[:25]).values
    (pos,) = cols["/world/gaussians/points"]["Points3D:positions"]
    assert len(pos) == 25
    np.testing.assert_allclose(np.asarray(pos), g.means[top25].numpy(), atol=1e-6)
    (colors,) = cols["/world/gaussians/points"]["Points3D:colors"]
    rgb = np.round(g.colors[top25].clamp(0, 1).numpy() * 255).astype(np.uint32)
    packed = (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | 255  # rerun's 0xRRGGBBAA
    assert colors == packed.tolist()
    (radii,) = cols["/world/gaussians/points"]["Points3D:radii"]
    np.testing.assert_allclose(radii, g.scales[top25].mean(1).numpy(), rtol=1e-6)

    top7 = torch.sort(torch.argsort(g.opacities, descending=True)[:7]).values
    ell = cols["/world/gaussians/ellipsoids"]
    assert len(ell["Ellipsoids3D:centers"][0]) == 7
    np.testing.assert_allclose(ell["Ellipsoids3D:centers"][0], g.means[top7].numpy(), atol=1e-6)
    np.testing.assert_allclose(ell["Ellipsoids3D:half_sizes"][0], ELLIPSOID_SIGMAS * g.scales[top7].numpy(),
                               rtol=1e-6)
    q = g.quats[top7].numpy()
    np.testing.assert_allclose(ell["Ellipsoids3D:quaternions"][0], q[:, [1, 2, 3, 0]], atol=1e-6)

    fly: Cameras = scene["flythrough_cameras"]
    fp = "/world/flythrough"
    assert frames[fp]["Transform3D:translation"] == [0, 1, 2, 3]
    np.testing.assert_allclose([t[0] for t in cols[fp]["Transform3D:translation"]], fly.centers.numpy(), atol=1e-5)
    assert frames[fp]["Pinhole:image_from_camera"] == [0, 1, 2, 3]
    assert cols[fp]["Pinhole:resolution"] == [[[5.0, 4.0]]] * 4
    assert frames[fp + "/image"]["Image:buffer"] == [0, 1, 2, 3]
    for f, buf in enumerate(cols[fp + "/image"]["Image:buffer"]):
        np.testing.assert_array_equal(np.asarray(buf[0], np.uint8), scene["flythrough_frames"][f].reshape(-1))


def test_subsampling_is_deterministic_and_optional_parts_are_skipped(tmp_path: Path) -> None:
    scene = _scene()
    g = _gaussians(2000, seed=3, equal_opacity=True)
    g.opacities[::7] = 0.9  # 286 clear winners, then ties at 0.5 that must be broken by input order
    out = tmp_path / "ties.rrd"
    log_reconstruction(f"save:{out}", images=scene["images"], cameras=scene["cameras"], depths=None,
                       gaussians=g, max_points=400, max_ellipsoids=0)
    cols, _, timelines = _read(out)
    (pos,) = cols["/world/gaussians/points"]["Points3D:positions"]
    winners = torch.arange(0, 2000, 7)
    ties = torch.tensor([i for i in range(2000) if i % 7][: 400 - len(winners)])
    want = torch.sort(torch.cat([winners, ties])).values
    np.testing.assert_allclose(pos, g.means[want].numpy(), atol=1e-6)
    assert "/world/gaussians/ellipsoids" not in cols
    assert "/world/flythrough" not in cols and timelines == set()
    assert not any(p.endswith("/depth") for p in cols)
    assert len(cols[_cam_path("plain")]["Transform3D:translation"]) == 1


def test_file_is_complete_before_it_is_renamed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    checked = []

    @contextlib.contextmanager
    def checking_atomic_path(path, **kwargs):
        with atomic_path(path, **kwargs) as tmp:
            yield tmp
            assert not Path(path).exists()
            checked.append(len(rr.chunk.RrdReader(tmp).store()))  # the footer is already written

    monkeypatch.setattr(rrio, "atomic_path", checking_atomic_path)
    log_reconstruction(f"save:{tmp_path / 'a.rrd'}", **_scene())
    assert len(checked) == 1 and checked[0] > 0


def test_two_recordings_do_not_interfere(tmp_path: Path) -> None:
    a, b = _scene(n_gauss=12), _scene(n_gauss=20)
    log_reconstruction(f"save:{tmp_path / 'a.rrd'}", max_points=100, **a)
    log_reconstruction(f"save:{tmp_path / 'b.rrd'}", max_points=100, **b)
    assert len(_read(tmp_path / "a.rrd")[0]["/world/gaussians/points"]["Points3D:positions"][0]) == 12
    assert len(_read(tmp_path / "b.rrd")[0]["/world/gaussians/points"]["Points3D:positions"][0]) == 20
    assert rr.get_global_data_recording() is None


def test_non_finite_gaussians_are_dropped(tmp_path: Path) -> None:
    g = _gaussians(10)
    g.means[3, 1] = float("nan")
    g.scales[5, 0] = float("inf")
    log_reconstruction(f"save:{tmp_path / 'n.rrd'}", images=_scene()["images"], cameras=_cameras(S), depths=None,
                       gaussians=g, max_points=100, max_ellipsoids=100)
    cols = _read(tmp_path / "n.rrd")[0]
    keep = [i for i in range(10) if i not in (3, 5)]
    np.testing.assert_allclose(cols["/world/gaussians/points"]["Points3D:positions"][0], g.means[keep].numpy())
    assert len(cols["/world/gaussians/ellipsoids"]["Ellipsoids3D:centers"][0]) == 8


def _free_port() -> int:
    with socket.socket() as sock:  # a free local port, so that no other viewer is disturbed
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


RERUN_EXE = Path(rerun_cli.__file__).parent / "rerun"  # the viewer/server binary of rerun-sdk
RECEIVER_TIMEOUT_S = 30.0


@contextlib.contextmanager
def _receiver(tmp_path: Path) -> Iterator[tuple[str, Path, subprocess.Popen]]:
    """A real rerun gRPC receiver: ``rerun --save`` on 127.0.0.1, writing what it receives to a file.

    Its home, config and data folders are in ``tmp_path`` (nothing of the user's is touched, and a
    first session sends no usage data); it is stopped and reaped on the way out.
    """
    port = _free_port()
    rrd, log = tmp_path / "received.rrd", tmp_path / "receiver.log"
    home = tmp_path / "home"
    env = {**os.environ, "HOME": str(home), "XDG_CONFIG_HOME": str(home / "config"),
           "XDG_DATA_HOME": str(home / "data"), "RERUN_ANALYTICS": "0"}
    with open(log, "wb") as sink:
        proc = subprocess.Popen([str(RERUN_EXE), "--bind", "127.0.0.1", "--port", str(port), "--save", str(rrd),
                                 "--threads", "1"], env=env, stdin=subprocess.DEVNULL, stdout=sink,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + RECEIVER_TIMEOUT_S
        while True:
            assert proc.poll() is None, f"rerun receiver exited {proc.returncode}: {log.read_text()[-2000:]}"
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline, f"rerun receiver not listening: {log.read_text()[-2000:]}"
                time.sleep(0.05)
        yield f"rerun+http://127.0.0.1:{port}/proxy", rrd, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def _received(rrd: Path, scene: dict) -> tuple[dict, dict, set] | None:
    """What the receiver has written so far, once the last logged part (the fly-through) is all there."""
    if not rrd.is_file():
        return None
    got = _read(rrd, footer=False)
    if len(got[0]["/world/flythrough/image"]["Image:buffer"]) < len(scene["flythrough_frames"]):
        return None
    return got


def _recordings(rrd: Path) -> list:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        return rr.chunk.RrdReader(rrd).recordings()


def test_connect_streams_everything_to_a_real_receiver(tmp_path: Path) -> None:
    scene = _scene()
    with _receiver(tmp_path) as (url, rrd, proc):
        assert log_reconstruction(f"connect={url}", max_points=25, max_ellipsoids=7, **scene) is None
        deadline = time.monotonic() + RECEIVER_TIMEOUT_S
        while (got := _received(rrd, scene)) is None:
            assert proc.poll() is None and time.monotonic() < deadline, "the receiver did not get the recording"
            time.sleep(0.1)
    assert proc.returncode is not None  # stopped and reaped
    (store,) = _recordings(rrd)  # one recording, ours
    assert store.application_id == "structsplat"
    _check_scene(*got, scene)


@pytest.mark.slow
def test_connect_to_no_viewer_raises_connection_error() -> None:
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"  # nothing listens there (about 10 s)
    with pytest.raises(ConnectionError, match="could not send"):
        log_reconstruction(f"connect={url}", max_points=10, **_scene(n_gauss=5))


@pytest.mark.parametrize("target", ["", "save:", "save", "spawn:", "spawn=x", "connect=", "connect:x", "view",
                                    "file:x.rrd"])
def test_bad_target_raises(tmp_path: Path, target: str) -> None:
    with pytest.raises(ValueError, match="rerun target"):
        log_reconstruction(target, **_scene())


def test_parse_target() -> None:
    assert parse_target("save:out/a b.rrd") == ("save", "out/a b.rrd")
    assert parse_target("spawn") == ("spawn", None)
    assert parse_target("connect") == ("connect", None)
    assert parse_target("connect=rerun+http://127.0.0.1:9876/proxy") == ("connect", "rerun+http://127.0.0.1:9876/proxy")


@pytest.mark.parametrize("broken", ["images", "depths", "fly_count", "fly_shape", "dtype"])
def test_inconsistent_inputs_raise_before_writing(tmp_path: Path, broken: str) -> None:
    scene = _scene()
    if broken == "images":
        scene["images"] = scene["images"][:, :, :-1]
    elif broken == "depths":
        scene["depths"] = scene["depths"][:2]
    elif broken == "fly_count":
        scene["flythrough_frames"] = scene["flythrough_frames"][:-1]
    elif broken == "fly_shape":
        scene["flythrough_frames"][2] = scene["flythrough_frames"][2][:3]
    else:
        scene["images"] = scene["images"].astype(np.float32)
    with pytest.raises(ValueError):
        log_reconstruction(f"save:{tmp_path / 'x.rrd'}", **scene)
    assert list(tmp_path.iterdir()) == []


def test_failure_midway_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def failing_ellipsoids(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("boom")

    # Images, depths and points are already in the temporary file when this raises.
    monkeypatch.setattr(rrio.rr, "Ellipsoids3D", failing_ellipsoids)
    out = tmp_path / "x.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        log_reconstruction(f"save:{out}", **_scene())
    assert calls == [1]
    assert list(tmp_path.iterdir()) == []

    out.write_bytes(b"previous")
    with pytest.raises(RuntimeError, match="boom"):
        log_reconstruction(f"save:{out}", **_scene())
    assert [p.name for p in tmp_path.iterdir()] == ["x.rrd"] and out.read_bytes() == b"previous"
