"""SfM through pycolmap on the 12 real fox photos, the two-view path, and its failure on textureless frames.

The fox photos (``examples/fox``) come with the poses COLMAP gave them at full size (instant-ngp's
``colmap2nerf``); SfM here sees them at 360×640 and must agree on every relative rotation.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from structsplat.cameras.sfm import SfmError, run_sfm
from structsplat.inputs.frames import load_image

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox"


def _fox():
    doc = json.loads((FOX / "cameras.json").read_text())
    frames = doc["frames"]
    images = [load_image(FOX / f["file"]) for f in frames]
    c2w = np.array([f["c2w"] for f in frames], dtype=np.float64)
    focal = frames[0]["fx"]
    return images, [Path(f["file"]).stem for f in frames], c2w, focal


def _relative_rotation_errors(w2c: np.ndarray, c2w_true: np.ndarray, pairs) -> list[float]:
    errors = []
    for i, j in pairs:
        r_est = w2c[j, :3, :3] @ w2c[i, :3, :3].T
        r_true = np.linalg.inv(c2w_true[j])[:3, :3] @ c2w_true[i][:3, :3]
        cos = (np.trace(r_est.T @ r_true) - 1) / 2
        errors.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
    return errors


@pytest.fixture(scope="module")
def fox():
    return _fox()


def test_sfm_registers_every_fox_photo_with_the_true_relative_rotations(fox):
    images, names, c2w, focal = fox
    sfm = run_sfm(images, names)
    assert sfm.method == "incremental"
    assert sfm.registered == [True] * 12
    errors = _relative_rotation_errors(sfm.extrinsics, c2w, [(i, j) for i in range(12) for j in range(i + 1, 12)])
    assert np.mean(errors) < 0.5 and max(errors) < 1.5, errors
    k = sfm.intrinsics[0]
    assert abs(k[0, 0] - focal) / focal < 0.03  # one shared camera, its focal length close to COLMAP's at full size
    # every observation reprojects onto its keypoint
    for f in range(12):
        idx, xy = sfm.observations[f]
        cam = sfm.points[idx] @ sfm.extrinsics[f, :3, :3].T + sfm.extrinsics[f, :3, 3]
        uv = (cam @ sfm.intrinsics[f].T)[:, :2] / cam[:, 2:3]
        assert np.median(np.linalg.norm(uv - xy, axis=1)) < 1.5  # SIMPLE_RADIAL's k1 left out: small
        assert sfm.descriptors[f].shape == (len(idx), 128)
    cov = sfm.covisibility()
    assert cov[0, 1] > 0 and (np.diag(cov) == [len(np.unique(o[0])) for o in sfm.observations]).all()


def test_two_frames_take_the_two_view_path_with_the_focal_prior(fox):
    images, names, c2w, focal = fox
    sfm = run_sfm([images[0], images[3]], [names[0], names[3]], prior_focal=focal)
    assert sfm.method == "two-view" and sfm.registered == [True, True]
    assert len(sfm.points) > 100
    (err,) = _relative_rotation_errors(sfm.extrinsics, c2w[[0, 3]], [(0, 1)])
    assert err < 2.0, err
    # solved again with another focal prior: the same frames, other points
    again = sfm.with_focal(focal * 1.3)
    assert again.method == "two-view" and len(again.descriptors[0]) == len(again.observations[0][0])
    assert not np.allclose(again.extrinsics, sfm.extrinsics)


def test_the_two_view_path_moves_past_a_pair_without_parallax(fox, tmp_path):
    """The pair with the most matches (a frame and its copy) shows no motion: the next pair is solved."""
    from structsplat.cameras.sfm import SfmOptions, _two_view_from_database, extract_and_match

    images, names, c2w, focal = fox
    frames = [images[0], images[0].copy(), images[3]]
    db, _, files, sizes = extract_and_match(tmp_path, frames, SfmOptions(), video=False, shared_camera=True,
                                            seconds={}, prior_focal=focal)
    sfm = _two_view_from_database(db, files, ["a", "a-copy", "b"], sizes, focal)
    assert sfm.method == "two-view" and sfm.registered[2] and sum(sfm.registered) == 2
    first = sfm.registered.index(True)
    (err,) = _relative_rotation_errors(sfm.extrinsics[[first, 2]], c2w[[0, 3]], [(0, 1)])
    assert err < 2.0, err


def test_a_poor_run_on_the_images_as_they_are_runs_again_on_doubled_ones(fox):
    """Beyond ``upsample_up_to`` frames SIFT starts at octave 0; a run that registers too few runs again at -1."""
    from structsplat.cameras.sfm import SfmOptions

    images, names, _, _ = fox
    four = [images[i] for i in (0, 3, 6, 9)]
    plain = run_sfm(four, names[:4], options=SfmOptions(upsample_up_to=2, upsample_retry_below=0.0))
    assert plain.first_octave == 0 and "extract_octave0" not in plain.seconds
    again = run_sfm(four, names[:4], options=SfmOptions(upsample_up_to=2, upsample_retry_below=1.01))
    assert again.first_octave == -1 and "extract_octave0" in again.seconds  # both runs paid, the better kept
    assert (again.num_registered, len(again.points)) > (plain.num_registered, len(plain.points))
    fixed = run_sfm(four, names[:4], options=SfmOptions(upsample_up_to=2, first_octave=0,
                                                        upsample_retry_below=1.01))
    assert fixed.first_octave == 0  # an octave given is kept


def test_textureless_frames_raise_sfm_error():
    rng = np.random.default_rng(0)
    flat = [np.full((240, 320, 3), 0.5, np.float32) + rng.normal(0, 0.002, (240, 320, 3)).astype(np.float32)
            for _ in range(3)]
    with pytest.raises(SfmError, match="registered no two frames"):
        run_sfm(flat, ["a", "b", "c"])


def test_fewer_than_two_frames_is_an_error(fox):
    with pytest.raises(SfmError, match="two frames"):
        run_sfm(fox[0][:1], ["a"])


def test_png_writing_works_after_pycolmap_is_loaded_through_the_package(tmp_path):
    """pycolmap loaded before OpenCV makes OpenCV's PNG writer abort (a zlib clash); the package imports cv2 first."""
    import subprocess
    import sys

    code = ("import structsplat.cameras.sfm, pycolmap, cv2, numpy as np; "
            f"assert cv2.imwrite({str(tmp_path / 'x.png')!r}, np.zeros((8, 8, 3), np.uint8))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


def _with_exif_focal(src: Path, dst: Path, f35: int | None) -> Path:
    from PIL import Image

    with Image.open(src) as im:
        exif = Image.Exif()
        if f35 is not None:
            exif.get_ifd(0x8769)[0xA405] = f35  # FocalLengthIn35mmFilm
        im.save(dst, quality=95, exif=exif)
    return dst


def test_exif_focal_length_is_the_prior_of_two_photos(tmp_path, fox):
    from structsplat.cameras.prepare import exif_focal, prepare_views
    from structsplat.inputs.frames import gather_frames

    images, names, c2w, focal = fox
    # the fox's true focal length as a phone would write it: 35-mm equivalent, whole millimetres
    f35 = round(focal * 43.2666 / np.hypot(360, 640))
    for name in ("0004", "0012"):
        _with_exif_focal(FOX / "images" / f"{name}.jpg", tmp_path / f"{name}.jpg", f35)
    frames = gather_frames(tmp_path)
    assert exif_focal(frames, (640, 360)) == pytest.approx(f35 * np.hypot(360, 640) / 43.2666)
    prepared = prepare_views(tmp_path, views=2, cameras="sfm")
    sfm = prepared.sfm
    assert sfm.method == "two-view" and sfm.focal_prior == "exif"
    np.testing.assert_allclose(sfm.intrinsics[0, 0, 0], f35 * np.hypot(360, 640) / 43.2666, rtol=1e-6)
    (err,) = _relative_rotation_errors(sfm.extrinsics, c2w[[0, 3]], [(0, 1)])
    assert err < 2.0, err
    # a photo without the tag, or two that disagree: no prior
    _with_exif_focal(FOX / "images" / "0012.jpg", tmp_path / "0012.jpg", None)
    assert exif_focal(gather_frames(tmp_path), (640, 360)) is None
    _with_exif_focal(FOX / "images" / "0012.jpg", tmp_path / "0012.jpg", f35 + 5)
    assert exif_focal(gather_frames(tmp_path), (640, 360)) is None


def _two_view_matches(n: int, seed: int = 0):
    """``n`` exact matches of points 4–8 units in front of two 640×480 cameras 0.5 units and 10° apart."""
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    k = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    a = np.radians(10)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    x1 = (pts @ k.T)[:, :2] / pts[:, 2:3]
    c2 = pts @ rot.T + np.array([-0.5, 0, 0])
    x2 = (c2 @ k.T)[:, :2] / c2[:, 2:3]
    return x1, x2


def test_a_two_view_pose_with_fewer_points_than_a_registration_needs_is_not_kept():
    from structsplat.cameras.register import MIN_INLIERS
    from structsplat.cameras.sfm import MIN_TWO_VIEW_POINTS, two_view_sfm

    assert MIN_TWO_VIEW_POINTS >= MIN_INLIERS  # an image could register against what the pair keeps
    sizes = [(640, 480), (640, 480)]
    x1, x2 = _two_view_matches(MIN_TWO_VIEW_POINTS + 20)
    sfm = two_view_sfm(x1, x2, sizes, 0, 1, ["a", "b"], 500.0)
    assert sfm.registered == [True, True] and len(sfm.points) >= MIN_TWO_VIEW_POINTS
    rot = sfm.extrinsics[1, :3, :3]
    assert abs(np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))) - 10) < 0.1
    x1, x2 = _two_view_matches(MIN_TWO_VIEW_POINTS - 5)
    with pytest.raises(SfmError, match=f"triangulate {MIN_TWO_VIEW_POINTS - 5} points .{MIN_TWO_VIEW_POINTS} needed"):
        two_view_sfm(x1, x2, sizes, 0, 1, ["a", "b"], 500.0)
