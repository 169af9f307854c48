"""Procedural scenes: deterministic, geometrically exact, readable as scene folders and as training data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from structsplat.data.sampling import ViewSample, load_scene_views
from structsplat.data.scenes import read_scene
from structsplat.data.synthetic import (
    SKY_RADIUS,
    SKY_SPAN,
    SyntheticConfig,
    SyntheticScene,
    parse_synthetic_spec,
    write_scene_folder,
)
from structsplat.data.textures import PHOTO_SOURCES, TEXTURE_KINDS, load_photos, make_texture
from structsplat.geometry.pose_encoding import cameras_to_pose_encoding
from structsplat.train.config import DataConfig
from structsplat.train.training_data import TrainingData

SMALL = SyntheticConfig(num_frames=12, size=(56, 98), texture_size=64)


def _find(kind: str, portrait: bool, config: SyntheticConfig = SMALL) -> SyntheticScene:
    for seed in range(200):
        scene = SyntheticScene(seed, config)
        if scene.layout.kind == kind and scene.portrait == portrait:
            return scene
    raise AssertionError(f"no {kind} scene (portrait={portrait}) in 200 seeds")


def test_same_seed_same_scene_other_seed_other_scene():
    a, b, c = SyntheticScene(7, SMALL), SyntheticScene(7, SMALL), SyntheticScene(8, SMALL)
    img_a, dep_a = a.render(3)
    img_b, dep_b = b.render(3)
    assert np.array_equal(img_a, img_b) and np.array_equal(dep_a, dep_b)
    assert torch.equal(a.cameras.extrinsics, b.cameras.extrinsics)
    assert not np.array_equal(img_a, c.render(3)[0])


@pytest.mark.parametrize(("kind", "portrait", "jitter"), [("room", False, 0.0), ("open", False, 0.0), ("room", True, 0.0),
                                                        ("open", True, 0.0), ("room", False, 15.0), ("open", True, 15.0)])
def test_depth_and_cameras_agree_across_views(kind, portrait, jitter):
    """Back-project view 0 with its depth, project into view 1: where the point is visible there, the
    depth rendered in view 1 at that pixel equals the point's z (exact geometry, no learned part);
    also with each frame's own look jitter."""
    scene = _find(kind, portrait, SyntheticConfig(**{**SMALL.__dict__, "look_jitter_deg": jitter}))
    views, depth = scene.views(ViewSample((0, 3)))
    h, w = depth.shape[-2:]
    assert views.images.shape == (2, 3, 56, 98) and depth.shape == (2, 56, 98)  # landscape either way
    assert views.transposed == portrait
    cams = views.cameras
    k0, k1 = cams.intrinsics[0].double(), cams.intrinsics[1].double()
    e0, e1 = cams.extrinsics[0].double(), cams.extrinsics[1].double()
    assert torch.allclose(e0, torch.eye(3, 4, dtype=torch.float64))  # rebased on the first view
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5,
                          indexing="ij")
    d0 = depth[0].double()
    pts_cam0 = torch.stack([(u - k0[0, 2]) / k0[0, 0] * d0, (v - k0[1, 2]) / k0[1, 1] * d0, d0], -1).reshape(-1, 3)
    world = (pts_cam0 - e0[:, 3]) @ e0[:, :3]  # R^T (x - t)
    cam1 = world @ e1[:, :3].T + e1[:, 3]
    z = cam1[:, 2]
    px = cam1[:, 0] / z * k1[0, 0] + k1[0, 2]
    py = cam1[:, 1] / z * k1[1, 1] + k1[1, 2]
    # sample view 1's depth at the nearest pixel centre; keep points landing within 0.1 px of one
    col, row = torch.floor(px), torch.floor(py)
    near_centre = ((px - col - 0.5).abs() < 0.1) & ((py - row - 0.5).abs() < 0.1)
    inside = (z > 0.05) & (col >= 0) & (col < w) & (row >= 0) & (row < h) & near_centre
    assert int(inside.sum()) > 20
    d1 = depth[1].double()[row[inside].long(), col[inside].long()]
    rel = (d1 - z[inside]).abs() / z[inside]
    visible = rel < 0.02  # the rest are occluded in view 1 or sit on a depth edge
    assert visible.float().mean() > 0.6
    assert float(rel[visible].median()) < 2e-3


def test_written_folder_reads_back_as_a_scene(tmp_path):
    scene = _find("open", False)
    folder = write_scene_folder(scene, tmp_path / "scene")
    assert (folder / "transforms.json").is_file()
    real = read_scene(folder)
    assert len(real) == len(scene)
    torch.testing.assert_close(real.cameras.extrinsics, scene.cameras.extrinsics, atol=1e-5, rtol=0)
    torch.testing.assert_close(real.cameras.intrinsics, scene.cameras.intrinsics, atol=1e-4, rtol=0)
    views = load_scene_views(real, ViewSample((0, 2)), (56, 98))
    rendered, _ = scene.views(ViewSample((0, 2)))
    # PNG stores 8 bits: the decoded frames equal the renders within half a level
    assert float((views.images - rendered.images).abs().max()) <= 0.5 / 255 + 1e-6
    depth = np.load(folder / "depth" / "frame_00002.npy")
    assert np.array_equal(depth, scene.render(2)[1])


def test_training_data_gives_normalised_ground_truth():
    data = TrainingData.from_config(DataConfig(roots=["synthetic:100-199"], gap=6, num_targets=2,
                                               synthetic_frames=12), (56, 98))
    assert len(data) == 100 and data.names() == ["synthetic:100-199"]
    batch = data.batch(0, 2)
    assert batch.sources.shape == (2, 2, 3, 56, 98) and batch.targets.shape == (2, 2, 3, 56, 98)
    assert batch.gt_pose_enc.shape == (2, 4, 9) and batch.gt_depth.shape == (2, 2, 56, 98)
    torch.testing.assert_close(batch.gt_depth.mean(dim=(1, 2, 3)), torch.ones(2), atol=1e-5, rtol=0)
    identity = torch.tensor([0.0, 0, 0, 0, 0, 0, 1])
    torch.testing.assert_close(batch.gt_pose_enc[:, 0, :7], identity.expand(2, 7), atol=1e-6, rtol=0)
    # the encodings are those of the scene's cameras, rescaled
    again = data.example(0)
    assert torch.equal(again[3]["gt_pose_enc"], batch.gt_pose_enc[0])
    fov = cameras_to_pose_encoding(torch.eye(3, 4)[None], SyntheticScene(0, data.synthetic[0].config).cameras
                                   .intrinsics[:1], 56, 98)[0, 7:]
    assert torch.all(fov > 0.3) and torch.all(batch.gt_pose_enc[..., 7:] > 0.3)


@pytest.mark.parametrize("portrait", [False, True])
def test_the_sky_bound_is_where_rays_reach_the_dome_and_as_near_as_the_smallest_dome(portrait):
    scene = _find("open", portrait)
    views, depth, near = scene.views([0, 5], rebase=False, with_sky=True)
    (dome,) = [p for p in scene.layout.prims if getattr(p, "inside", False)]
    sky = near > 0
    assert 0.02 < float(sky.float().mean()) < 0.98 and SKY_RADIUS[0] <= dome.radius <= SKY_RADIUS[1]
    k, ext = views.cameras.intrinsics.double(), views.cameras.extrinsics.double()
    h, w = depth.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5,
                            indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1)
    centre = torch.from_numpy(dome.center).double()
    def dist(i: int, z: torch.Tensor) -> torch.Tensor:  # from the dome's centre, the point at depth z on each ray
        return (((pix @ torch.linalg.inv(k[i]).T) * z.double()[..., None] - ext[i][:, 3]) @ ext[i][:, :3]
                - centre).norm(dim=-1)

    for i in range(2):
        off_dome = (dist(i, depth[i]) - dome.radius).abs()
        assert float(off_dome[sky[i]].max()) < 1e-3 * dome.radius
        assert float(off_dome[~sky[i]].min()) > 1e-3 * dome.radius
        # the bound: on the smallest dome the generator draws, nearer than the real one
        on_smallest = dist(i, near[i])[sky[i]]
        torch.testing.assert_close(on_smallest, torch.full_like(on_smallest, SKY_RADIUS[0]), rtol=1e-4, atol=0)
        assert torch.all(near[i][sky[i]] <= depth[i][sky[i]] * (1 + 1e-5))
    same, same_depth = scene.views([0, 5], rebase=False)
    assert torch.equal(same.images, views.images) and torch.equal(same_depth, depth)
    assert not _find("room", False).views([0], with_sky=True)[2].any()


def test_training_without_the_sky_depth_gives_the_sky_a_band_that_holds_every_dome():
    config = DataConfig(roots=["synthetic:100-199"], gap=6, num_targets=2, synthetic_frames=12,
                        synthetic_sky_depth=False)
    data = TrainingData.from_config(config, (56, 98))
    with_sky = TrainingData.from_config(DataConfig(**{**config.__dict__, "synthetic_sky_depth": True}), (56, 98))
    seen = 0
    for index in range(40):
        images, _, _, gt = data.example(index)
        old = with_sky.example(index)
        depth, surface = gt["gt_depth"], gt["gt_depth"] > 0
        assert torch.equal(images, old[0]) and torch.equal(gt["gt_pose_enc"], old[3]["gt_pose_enc"])
        assert torch.equal(depth[surface], old[3]["gt_depth"][surface])  # the same scale: the mean over all
        if surface.all():
            continue
        near, dome = -depth[~surface], old[3]["gt_depth"][~surface]
        # the drawn dome lies in the band the loss allows ([near, SKY_SPAN·near], to a few per cent)
        assert torch.all(near > 0) and torch.all(near <= dome * (1 + 1e-5))
        assert torch.all(dome <= near * SKY_SPAN * 1.05)
        seen += 1
    assert seen >= 3


def test_spec_parsing():
    assert parse_synthetic_spec("synthetic:0-9") == (0, 10)
    assert parse_synthetic_spec("synthetic:1000000+50") == (1000000, 50)
    for bad in ("synthetic:abc", "synthetic:5-1", "synthetic:-3+2"):
        with pytest.raises(ValueError, match="synthetic"):
            parse_synthetic_spec(bad)


def test_textures_of_every_kind_and_only_licensed_photos():
    rng = np.random.default_rng(0)
    for kind in TEXTURE_KINDS:
        tex = make_texture(rng, 32, kind)
        assert tex.shape == (32, 32, 3) and tex.dtype == np.float32
        assert 0.0 <= tex.min() and tex.max() <= 1.0 and tex.std() > 0.01
    photos = load_photos()
    assert len(photos) == len(PHOTO_SOURCES)  # scikit-image is a dev dependency: every licensed photo is read
    assert all(lic in ("public domain", "CC0") for lic, _ in PHOTO_SOURCES.values())


def test_mip_pyramid_keeps_the_mean_and_level_zero_is_the_texture():
    from structsplat.data.raycast import mip_pyramid, sample_texture, sample_texture_lod

    tex = make_texture(np.random.default_rng(3), 64, "checkers")
    levels = mip_pyramid(tex)
    assert [lv.shape[0] for lv in levels] == [64, 32, 16, 8, 4, 2, 1]
    for lv in levels:
        np.testing.assert_allclose(lv.mean(axis=(0, 1)), tex.mean(axis=(0, 1)), atol=1e-5)
    uv = np.random.default_rng(0).random((500, 2)).astype(np.float32) * 3
    np.testing.assert_allclose(sample_texture_lod(levels, uv, np.zeros(500)), sample_texture(tex, uv), atol=1e-6)
    far = sample_texture_lod(levels, uv, np.full(500, 20.0))  # beyond the last level: the average colour
    np.testing.assert_allclose(far, np.broadcast_to(tex.mean(axis=(0, 1)), far.shape), atol=1e-5)


def test_mipmapped_frames_are_close_to_a_supersampled_render_and_point_sampled_ones_are_not():
    """Far and grazing textured surfaces: one mipmapped ray a pixel is within half the error of point
    sampling against 6×6 rays a pixel (what a camera records); depth is unchanged by the filtering."""
    scene_cfg = dict(num_frames=12, size=(56, 98), texture_size=256)
    errors = {True: [], False: []}
    for seed in (4, 5, 33, 44):
        ref, ref_depth = SyntheticScene(seed, SyntheticConfig(**scene_cfg, mipmap=False, supersample=6)).render(2)
        for mip in (True, False):
            img, depth = SyntheticScene(seed, SyntheticConfig(**scene_cfg, mipmap=mip)).render(2)
            errors[mip].append(float(np.abs(img - ref).mean()))
            assert np.array_equal(depth, SyntheticScene(seed, SyntheticConfig(**scene_cfg, mipmap=not mip)).render(2)[1])
    assert np.mean(errors[True]) < 0.5 * np.mean(errors[False]), errors


def test_training_and_held_out_scenes_follow_the_runs_mipmap_setting():
    """``data.synthetic_mipmap`` reaches the training scenes and the held-out ones; off reproduces the
    point-sampled frames of the runs before it existed."""
    from structsplat.train.loop import held_out_cases

    cfg = dict(roots=["synthetic:100-199"], gap=6, num_targets=2, synthetic_frames=12)
    mip = TrainingData.from_config(DataConfig(**cfg), (56, 98))
    point = TrainingData.from_config(DataConfig(**cfg, synthetic_mipmap=False), (56, 98))
    assert mip.synthetic[0].config.mipmap and not point.synthetic[0].config.mipmap
    scene = SyntheticScene(mip.synthetic[0].first, SyntheticConfig(num_frames=12, size=(56, 98), mipmap=False))
    assert np.array_equal(point.synthetic[0][0].render(0)[0], scene.render(0)[0])
    assert not np.array_equal(mip.synthetic[0][0].render(0)[0], scene.render(0)[0])
    for flag in (True, False):
        case = held_out_cases(["synthetic:1000000+1"], 6, 12, (56, 98), mipmap=flag)[0]
        assert case.scene.config.mipmap is flag


def test_look_jitter_turns_each_camera_about_its_centre_and_nothing_else():
    plain = SyntheticScene(9, SMALL)
    turned = SyntheticScene(9, SyntheticConfig(**{**SMALL.__dict__, "look_jitter_deg": 10.0}))
    assert turned.layout.kind == plain.layout.kind and turned.path_kind == plain.path_kind
    torch.testing.assert_close(turned.cameras.intrinsics, plain.cameras.intrinsics)

    def centres(cams):
        r, t = cams.extrinsics[:, :, :3].double(), cams.extrinsics[:, :, 3].double()
        return -(r.transpose(1, 2) @ t[..., None])[..., 0]

    torch.testing.assert_close(centres(turned.cameras), centres(plain.cameras), atol=1e-5, rtol=0)
    rel = turned.cameras.extrinsics[:, :, :3].double() @ plain.cameras.extrinsics[:, :, :3].double().transpose(1, 2)
    angles = torch.rad2deg(torch.arccos(((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert float(angles.max()) <= 10.0 * 1.5 and float(angles.mean()) > 2.0  # ≤ √(1 + 1 + 1/9)·10°, and not zero
    assert len(set(np.round(angles.numpy(), 3))) == len(angles)  # each frame its own turn



def test_training_scaled_on_surfaces_sets_their_mean_to_one_and_leaves_rooms_alone():
    config = DataConfig(roots=["synthetic:100-199"], gap=6, num_targets=2, synthetic_frames=12,
                        synthetic_sky_depth=False, synthetic_scale="surfaces")
    data = TrainingData.from_config(config, (56, 98))
    every = TrainingData.from_config(DataConfig(**{**config.__dict__, "synthetic_scale": "all"}), (56, 98))
    skies = rooms = 0
    for index in range(30):
        images, _, _, gt = data.example(index)
        old = every.example(index)[3]
        assert torch.equal(images, every.example(index)[0])
        depth, surface = gt["gt_depth"], gt["gt_depth"] > 0  # with the sky as a band, < 0 marks it
        assert abs(float(depth[surface].mean()) - 1.0) < 1e-4
        factor = float(depth[surface][0] / old["gt_depth"][surface][0])
        # one factor on every depth (the sky's band too) and on every camera's move; turns and fields
        # of view as they were
        torch.testing.assert_close(depth, old["gt_depth"] * factor, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(gt["gt_pose_enc"][:, :3], old["gt_pose_enc"][:, :3] * factor, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(gt["gt_pose_enc"][:, 3:], old["gt_pose_enc"][:, 3:])
        if surface.all():
            assert abs(factor - 1.0) < 1e-5  # no sky: the same scale either way
            rooms += 1
        else:
            assert factor > 1.2  # the dome is far: the mean over every pixel is mostly its radius
            skies += 1
    assert skies >= 3 and rooms >= 3
