"""place_views on a synthetic prediction whose true cameras are known: SfM cameras replace the network's,
Gaussians stay on their pixels, and an unregistered view's network camera is brought onto the SfM ones."""

from types import SimpleNamespace

import numpy as np
import torch

from structsplat.cameras.place import place_views
from structsplat.cameras.sfm import SfmResult
from structsplat.geometry.quaternions import matrix_to_quat


def _rot(axis, deg):
    a = np.radians(deg)
    x, y, z = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def _scene(s=4, h=14, w=20, net_scale=0.5, turn_deg=7.0):
    """True cameras looking at a plane; the network's = the truth seen through a similarity (its own world)."""
    f, cx, cy = 18.0, w / 2, h / 2
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    w2c = []
    for i in range(s):
        r = _rot([0, 1, 0], 6 * i) @ _rot([1, 0, 0], 2 * i)
        c = np.array([0.4 * i, 0.05 * i, 0.0])
        e = np.eye(4)
        e[:3, :3], e[:3, 3] = r, -r @ c
        w2c.append(e)
    w2c = np.stack(w2c)
    # the network's world: the truth turned, moved and scaled (a similarity), as a network would see it
    g = np.eye(4)
    g[:3, :3], g[:3, 3] = _rot([0.3, 1, 0.2], turn_deg), [0.2, -0.1, 0.3]
    net_w2c = np.stack([e @ np.linalg.inv(g) for e in w2c])
    net_w2c[:, :3, 3] *= net_scale
    rows, cols = np.mgrid[0:h, 0:w]
    pix = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5, np.ones(h * w)], 1)
    depth_true = np.full((s, h, w), 3.0)
    means, quats = [], []
    for i in range(s):
        cam = (pix @ np.linalg.inv(k).T) * (net_scale * depth_true[i].reshape(-1, 1))
        world = (cam - net_w2c[i, :3, 3]) @ net_w2c[i, :3, :3]
        means.append(world)
        quats.append(matrix_to_quat(torch.from_numpy(net_w2c[i, :3, :3].T)).expand(h * w, 4))
    # the network back-projects integer pixels: put each Gaussian half a pixel off, as place_views assumes
    kk = k.copy()
    kk[:2, 2] -= 0.5
    pred = SimpleNamespace(
        means=torch.from_numpy(np.concatenate(means))[None].float(),
        quats=torch.cat(quats)[None].float(),
        scales=torch.full((1, s * h * w, 3), 0.01),
        depth=torch.from_numpy(net_scale * depth_true)[None].float(),
        extrinsics=torch.from_numpy(net_w2c[:, :3])[None].float(),
        intrinsics=torch.from_numpy(np.stack([kk] * s))[None].float())
    return pred, w2c, k, (h, w)


def _sfm(w2c, k, size, registered, sfm_scale=2.0):
    """SfM's view of it: the true cameras in a world scaled by sfm_scale, points on the plane."""
    s = len(w2c)
    h, w = size
    e = w2c.copy()
    e[:, :3, 3] *= sfm_scale
    rng = np.random.default_rng(0)
    obs = []
    pts = []
    for i in range(s):
        uv = np.stack([rng.uniform(1, w - 1, 40), rng.uniform(1, h - 1, 40)], 1)
        cam = np.concatenate([uv, np.ones((40, 1))], 1) @ np.linalg.inv(k).T * 3.0 * sfm_scale
        pts.append((cam - e[i, :3, 3]) @ e[i, :3, :3])
        obs.append((np.arange(40 * i, 40 * (i + 1)), uv))
    kk = np.stack([k] * s)
    for i in range(s):
        if not registered[i]:
            kk[i], e[i] = np.nan, np.nan
            obs[i] = (np.zeros(0, np.int64), np.zeros((0, 2)))
    return SfmResult(names=[f"v{i}" for i in range(s)], sizes=[(w, h)] * s, registered=list(registered),
                     intrinsics=kk, extrinsics=e, distortion=[None] * s, points=np.concatenate(pts),
                     colors=np.zeros((40 * s, 3), np.uint8), observations=obs, method="incremental")


def _relative(w2c):
    return np.stack([e @ np.linalg.inv(w2c[0]) for e in w2c])


def test_registered_views_take_the_sfm_cameras_and_an_unregistered_one_is_aligned_onto_them():
    pred, w2c, k, size = _scene()
    sfm = _sfm(w2c, k, size, [True, True, True, False])
    placed = place_views(pred, sfm, [0, 1, 2, 3], transposed=False)
    assert placed.camera_sources == ["sfm", "sfm", "sfm", "network"]
    ext = placed.extrinsics.double().numpy()
    ext4 = np.concatenate([ext, np.tile([[[0, 0, 0, 1.0]]], (4, 1, 1))], 1)
    truth = _relative(w2c)
    scale = placed.units_per_sfm * 2.0  # model units per true unit
    truth[:, :3, 3] *= scale
    np.testing.assert_allclose(ext4[:, :3, :3], truth[:, :3, :3], atol=1e-5)  # the unregistered one too
    np.testing.assert_allclose(ext4[:, :3, 3], truth[:, :3, 3], atol=1e-4)
    # every Gaussian of a registered view lies on its pixel's ray through the pixel centre
    s, h, w = 4, *size
    means = placed.means.double().numpy().reshape(s, h * w, 3)
    rows, cols = np.mgrid[0:h, 0:w]
    for i in range(3):
        cam = means[i] @ ext[i, :, :3].T + ext[i, :, 3]
        uv = (cam @ k.T)[:, :2] / cam[:, 2:]
        np.testing.assert_allclose(uv, np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], 1), atol=1e-3)
    # and the unregistered view's depth is the network's times the similarity's scale: the plane at 3
    np.testing.assert_allclose(placed.depth[3].numpy(), 3.0 * scale, rtol=1e-4)


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def test_the_alignment_uses_every_registered_view_not_only_the_reference():
    """The network's camera of the reference view is 6° off: relative to it the unregistered view would be
    6° off too; the similarity fitted on the three registered views spreads that error (about 2°)."""
    pred, w2c, k, size = _scene()
    ext = pred.extrinsics[0].double().numpy().copy()
    ext[0, :, :3] = _rot([0, 0, 1], 6.0) @ ext[0, :, :3]
    ext[0, :, 3] = _rot([0, 0, 1], 6.0) @ ext[0, :, 3]
    pred.extrinsics = torch.from_numpy(ext)[None].float()
    sfm = _sfm(w2c, k, size, [True, True, True, False])
    placed = place_views(pred, sfm, [0, 1, 2, 3], transposed=False)
    truth = _relative(w2c)
    aligned = _angle(placed.extrinsics[3, :, :3].double().numpy(), truth[3, :3, :3])
    net4 = np.concatenate([ext, np.tile([[[0, 0, 0, 1.0]]], (4, 1, 1))], 1)
    off_ref = _angle((net4[3] @ np.linalg.inv(net4[0]))[:3, :3], truth[3, :3, :3])
    assert off_ref > 5.5 and aligned < 3.0, (off_ref, aligned)


def test_with_one_registered_view_the_others_are_placed_relative_to_it():
    pred, w2c, k, size = _scene(net_scale=1.0, turn_deg=0.0)
    sfm = _sfm(w2c, k, size, [True, False, False, False])
    placed = place_views(pred, sfm, [0, 1, 2, 3], transposed=False)
    assert placed.camera_sources == ["sfm", "network", "network", "network"]
    ext = placed.extrinsics.double().numpy()
    truth = _relative(w2c)
    np.testing.assert_allclose(ext[1:, :, :3], truth[1:, :3, :3], atol=1e-5)


def test_refinement_frames_take_the_cameras_the_views_were_placed_with():
    """Every registered SfM frame comes into the placed scene's world by the same map as the views, given
    as the reference view or as the similarity between the worlds (a saved scene)."""
    from structsplat.inputs.frames import Frame
    from structsplat.refine.frames import Similarity, frames_from_sfm

    pred, w2c, k, size = _scene(s=4)
    sfm = _sfm(w2c, k, size, [True, True, True, True])
    placed = place_views(pred, sfm, [0, 1, 2, 3], transposed=False)
    frames = [Frame(source=f"v{i}.png", index=i, timestamp=None, name=f"v{i}") for i in range(4)]
    images = [np.full((size[0], size[1], 3), 0.5, np.float32)] * 4
    fr = frames_from_sfm(sfm, frames, placed.reference, placed.units_per_sfm, size, view_positions=[1, 3],
                         images=images)
    assert placed.reference == 0
    assert fr.names == ["v0", "v1", "v2", "v3"] and fr.views == [False, True, False, True]
    np.testing.assert_allclose(fr.extrinsics.numpy(), placed.extrinsics.numpy(), atol=1e-5)
    truth = _relative(w2c)
    truth[:, :3, 3] *= placed.units_per_sfm * 2.0
    np.testing.assert_allclose(fr.extrinsics.numpy(), truth[:, :3], atol=1e-4)
    # the SfM points a frame sees lie at their depth in the placed units
    uv, z = fr.points[0]
    np.testing.assert_allclose(z.numpy(), 3.0 * 2.0 * placed.units_per_sfm, rtol=1e-5)
    # the points no view observes (frames 0 and 2 see their own 40 each) come as seeds in the scene's world
    seeds, colours = fr.seeds
    assert seeds.shape == (80, 3) and colours.shape == (80, 3)
    cam0 = seeds[:40] @ fr.extrinsics[0, :, :3].T + fr.extrinsics[0, :, 3]
    np.testing.assert_allclose(cam0[:, 2].numpy(), 3.0 * 2.0 * placed.units_per_sfm, rtol=1e-4)
    proj = cam0 @ fr.intrinsics[0].T
    np.testing.assert_allclose((proj[:, :2] / proj[:, 2:]).numpy(), uv.numpy(), atol=1e-3)
    sim = Similarity.from_reference(sfm.extrinsics[0], placed.units_per_sfm)
    again = frames_from_sfm(sfm, frames, sim, placed.units_per_sfm, size, images=images, view_positions=[1, 3])
    np.testing.assert_allclose(again.extrinsics.numpy(), fr.extrinsics.numpy(), atol=1e-6)
    np.testing.assert_allclose(again.seeds[0].numpy(), seeds.numpy(), atol=1e-5)
