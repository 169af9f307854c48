"""One image registered against an SfM it took no part in: real fox photos against the SfM of six others.

The fox photos (``examples/fox``) come with the poses COLMAP gave them at full size (``cameras.json``,
OpenCV camera-to-world); the registered camera's rotation relative to each SfM frame must agree with them.
"""

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from structsplat.cameras.register import MIN_INLIERS, extract_sift, register_image
from structsplat.cameras.sfm import SfmOptions, run_sfm
from structsplat.inputs.frames import load_image

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox"
SFM_FRAMES = (0, 2, 4, 6, 8, 10)
TARGETS = (3, 7)


def _relative_rotation_error(w2c_a: np.ndarray, w2c_b: np.ndarray, c2w_a: np.ndarray, c2w_b: np.ndarray) -> float:
    """Degrees between the estimated and the true rotation from camera a to camera b."""
    r_est = w2c_b[:3, :3] @ w2c_a[:3, :3].T
    r_true = np.linalg.inv(c2w_b)[:3, :3] @ c2w_a[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(r_est.T @ r_true) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def fox():
    frames = json.loads((FOX / "cameras.json").read_text())["frames"]
    images = [load_image(FOX / f["file"]) for f in frames]
    c2w = np.array([f["c2w"] for f in frames], dtype=np.float64)
    sfm = run_sfm([images[i] for i in SFM_FRAMES], [Path(frames[i]["file"]).stem for i in SFM_FRAMES],
                  options=SfmOptions(threads=1))
    return images, c2w, sfm


def test_held_out_fox_photos_register_with_the_true_relative_rotations(fox):
    images, c2w, sfm = fox
    assert sfm.registered == [True] * len(SFM_FRAMES)
    before = copy.deepcopy(sfm)
    for t in TARGETS:
        reg = register_image(sfm, images[t], prior_focal=None)
        assert reg is not None and reg.inliers >= MIN_INLIERS and reg.inliers <= reg.correspondences
        assert reg.size == (360, 640) and reg.intrinsics[0, 2] == 180 and reg.intrinsics[1, 2] == 320
        # the focal length, estimated from 1.2 x 640, lands on the SfM frames' own
        assert abs(reg.intrinsics[0, 0] - sfm.intrinsics[0, 0, 0]) / sfm.intrinsics[0, 0, 0] < 0.05
        errors = [_relative_rotation_error(sfm.extrinsics[k], reg.extrinsics, c2w[f], c2w[t])
                  for k, f in enumerate(SFM_FRAMES)]
        assert max(errors) < 2.0, errors
        # the inliers reproject onto their keypoints
        cam = sfm.points[reg.point_indices] @ reg.extrinsics[:3, :3].T + reg.extrinsics[:3, 3]
        uv = (cam @ reg.intrinsics.T)[:, :2] / cam[:, 2:3]
        assert np.median(np.linalg.norm(uv - reg.xy, axis=1)) < 2.0
    # registering changes nothing of the SfM it is registered against
    for name in ("points", "extrinsics", "intrinsics", "colors"):
        assert np.array_equal(getattr(sfm, name), getattr(before, name), equal_nan=True), name
    assert all(np.array_equal(a, b) for a, b in zip(sfm.descriptors, before.descriptors, strict=True))
    assert sfm.registered == before.registered and len(sfm.observations) == len(before.observations)


def test_a_prior_gives_the_same_pose_and_the_extraction_is_run_sfms(fox):
    images, c2w, sfm = fox
    a = register_image(sfm, images[TARGETS[0]], prior_focal=None)
    b = register_image(sfm, images[TARGETS[0]], prior_focal=float(sfm.intrinsics[0, 0, 0]))
    assert b is not None
    assert _relative_rotation_error(a.extrinsics, b.extrinsics, np.eye(4), np.eye(4)) < 0.2
    # the same pixels give the descriptors the SfM stored for its frames: the first SfM frame's
    # observations are among its own extraction
    xy, desc, size = extract_sift(images[SFM_FRAMES[0]])
    assert size == tuple(sfm.sizes[0]) and desc.dtype == np.uint8 and desc.shape == (len(xy), 128)
    stored = {bytes(d) for d in desc}
    assert all(bytes(d) in stored for d in sfm.descriptors[0])


def test_a_blank_image_does_not_register(fox):
    _, _, sfm = fox
    grey = np.full((640, 360, 3), 0.5, np.float32)
    assert register_image(sfm, grey, prior_focal=None) is None
