"""Dense correspondence supervision of the geometry stage: targets, head, loss and a resumable run."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from structsplat.data.synthetic import SyntheticConfig, SyntheticScene
from structsplat.errors import CheckpointError
from structsplat.train.checkpoint import CORRESPONDENCE_HEAD, load_correspondence_head
from structsplat.train.config import load_config
from structsplat.train.correspondence import (
    CorrespondenceHead,
    correspondence_loss,
    correspondence_targets,
    patch_centres,
)
from structsplat.train.loop import train
from structsplat.train.runtime import read_metrics


def _pinhole(f: float, h: int, w: int) -> torch.Tensor:
    return torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def test_patch_centres_are_the_centre_pixels_in_row_major_order():
    rows, cols, own = patch_centres(28, 42, 14)
    assert rows.tolist() == [[7, 7, 7], [21, 21, 21]] and cols.tolist() == [[7, 21, 35]] * 2
    assert torch.allclose(own[1], torch.tensor([21.5 / 42, 7.5 / 28]))
    with pytest.raises(ValueError, match="multiple of the patch size"):
        patch_centres(30, 42, 14)


def test_targets_of_a_fronto_parallel_wall_are_the_textbook_shift():
    h, w, f = 28, 56, 40.0
    k = _pinhole(f, h, w).expand(2, 3, 3)
    ext = torch.zeros(2, 3, 4)
    ext[:, :, :3] = torch.eye(3)
    ext[1, 0, 3] = -0.5  # the second camera sits 0.5 to the right: p_cam = p_world - (0.5, 0, 0)
    depth = torch.full((2, h, w), 2.0)
    pos, vis = correspondence_targets(depth, ext, k, 14)
    _, _, own = patch_centres(h, w, 14)
    assert torch.allclose(pos[0], own, atol=1e-6) and vis[0].all()
    # a point seen by the second camera at column u is at u + f * 0.5 / 2 = u + 10 pixels in the first
    assert torch.allclose(pos[1, :, 0], own[:, 0] + 10.0 / w, atol=1e-6)
    assert torch.allclose(pos[1, :, 1], own[:, 1], atol=1e-6)
    # the right-most patch centre (column 49.5 + 10 = 59.5) leaves the first image: not visible
    assert vis[1].view(2, 4)[:, :3].all() and not vis[1].view(2, 4)[:, 3].any()


def test_targets_respect_occlusion_by_the_reference_surface():
    h, w = 28, 28
    k = _pinhole(30.0, h, w).expand(2, 3, 3)
    ext = torch.zeros(2, 3, 4)
    ext[:, :, :3] = torch.eye(3)
    depth = torch.stack([torch.full((h, w), 1.0), torch.full((h, w), 2.0)])  # the reference sees a nearer wall
    _, vis = correspondence_targets(depth, ext, k, 14)
    assert vis[0].all() and not vis[1].any()


def test_targets_on_procedural_frames_point_at_the_same_colour():
    scene = SyntheticScene(1_000_002, SyntheticConfig(size=(112, 196)))
    views, depth = scene.views([0, 3, 6, 10])
    pos, vis = correspondence_targets(depth, views.cameras.extrinsics, views.cameras.intrinsics, 14)
    rows, cols, _ = patch_centres(112, 196, 14)
    mine = views.images[:, :, rows, cols].reshape(4, 3, -1)
    there = F.grid_sample(views.images[:1].expand(4, -1, -1, -1), (pos * 2 - 1)[:, None], align_corners=False)[:, :, 0]
    matched = ((there - mine).abs().mean(1) * vis).sum(1) / vis.sum(1)
    unmatched = (views.images[:1, :, rows, cols].reshape(1, 3, -1) - mine).abs().mean(1).mean(1)
    assert vis[1:].mean() > 0.3
    # measured: matched 0.02-0.04, the same pixel of the reference 0.12-0.15
    assert torch.all(matched[1:] < 0.5 * unmatched[1:]), (matched, unmatched)


def test_an_untrained_head_starts_at_no_motion_and_the_loss_is_zero_at_the_truth():
    head = CorrespondenceHead(16, hidden=8)
    torch.nn.init.zeros_(head.fc2.weight)
    torch.nn.init.zeros_(head.fc2.bias)
    _, _, own = patch_centres(28, 28, 14)
    with torch.no_grad():
        pos, logits = head(torch.randn(2, 3, 4, 16), own)
    assert pos.shape == (2, 3, 4, 2) and logits.shape == (2, 3, 4)
    assert torch.equal(pos, own.expand(2, 3, 4, 2))
    vis = torch.ones(2, 3, 4)
    perfect = correspondence_loss(pos, torch.full_like(logits, 30.0), pos, vis)
    assert float(perfect) == pytest.approx(0.0, abs=1e-9)
    off = correspondence_loss(pos + torch.tensor([0.1, -0.2]), torch.full_like(logits, 30.0), pos, vis)
    assert float(off) == pytest.approx(0.3, abs=1e-6)
    hidden = correspondence_loss(pos + 5.0, torch.full_like(logits, 30.0), pos, torch.zeros(2, 3, 4))
    assert float(hidden) > 1.0  # only the visibility term counts where nothing is visible (BCE of 30 vs 0)


def _run(tmp_path, *overrides):
    return load_config(None, [
        "model.preset=structsplat-small", "model.weights=random", "model.render_backend=cpu",
        "model.unfreeze=[aggregator,camera_head]", "model.geometry_only=true",
        "data.roots=[synthetic:0-99]", "data.gap=6", "data.num_targets=2", "data.synthetic_frames=12",
        "loss.lpips=0", "loss.camera=1", "loss.correspondence=1", "batch_size=1", "steps=4", "log_every=1",
        "ckpt_every=2", "keep_checkpoints=3", "device=cpu", "precision=fp32", "tensorboard=false",
        f"output_dir={tmp_path / 'run'}", *overrides])


@pytest.mark.slow
def test_a_geometry_stage_with_correspondence_logs_it_saves_its_head_and_resumes_exactly(tmp_path):
    from safetensors.torch import load_file

    torch.manual_seed(0)
    straight = train(_run(tmp_path / "a"), quiet=True)
    rows = [r for r in read_metrics(tmp_path / "a" / "run") if "loss" in r]
    assert all(r["loss"] == pytest.approx(r["camera"] + r["correspondence"], rel=1e-5) for r in rows)
    ckpt = tmp_path / "a" / "run" / "checkpoints" / "step_0000004"
    head = load_file(str(ckpt / CORRESPONDENCE_HEAD))
    assert {"fc1.weight", "fc2.weight", "norm.weight"} <= set(head)
    assert not any(k.startswith("correspondence") for k in load_file(str(ckpt / "model.safetensors")))

    torch.manual_seed(0)
    train(_run(tmp_path / "b", "stop_after=2"), quiet=True)
    resumed = train(_run(tmp_path / "b"), resume=True, quiet=True)
    for k, v in straight.model.state_dict().items():
        assert torch.equal(v, resumed.model.state_dict()[k]), k
    head_b = load_file(str(tmp_path / "b" / "run" / "checkpoints" / "step_0000004" / CORRESPONDENCE_HEAD))
    assert all(torch.equal(head[k], head_b[k]) for k in head)


def test_correspondence_outside_the_geometry_stage_and_resume_without_a_head_are_refused(tmp_path):
    from structsplat.models.presets import create_model
    from structsplat.train.losses import GeometryLoss
    from structsplat.train.step import TrainStep

    model = create_model("structsplat-small", random_init=True).model
    with pytest.raises(ValueError, match="geometry_only"):
        TrainStep(model, torch.nn.Module(), geometry_loss=GeometryLoss(1.0, 0.0), correspondence=1.0)
    step = TrainStep(model, torch.nn.Module(), geometry_loss=GeometryLoss(1.0, 0.0), geometry_only=True,
                     correspondence=1.0)
    views = torch.rand(1, 2, 3, *model.image_size)
    with pytest.raises(ValueError, match="correspondence targets"):
        step(views, views[:, :0], torch.arange(2)[None], torch.zeros(1, 2, 9))
    with pytest.raises(CheckpointError, match="without loss.correspondence"):
        load_correspondence_head(step.correspondence_head, tmp_path)


class _Crafted(torch.nn.Module):
    """An attention whose head 0 keys are one-hot token ids and queries point at chosen tokens."""

    def __init__(self, pointers: torch.Tensor, total: int) -> None:
        super().__init__()
        self.pointers, self.total = pointers, total

    def project(self, x, rope=None):
        b = x.shape[0]
        k = torch.eye(self.total).expand(b, 1, -1, -1) * 20.0
        q = torch.zeros(b, 1, self.total, self.total)
        for i, j in self.pointers.tolist():
            q[:, 0, i, j] = 20.0
        return q, k, k


def test_attention_match_counts_a_query_right_only_when_it_attends_to_the_true_reference_patch():
    from structsplat.train.correspondence import attention_match_loss

    grid, start, views = (2, 2), 1, 2
    n = start + 4  # tokens per view: 1 special + 4 patches
    gt = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])  # reference patch centres 0..3
    gt_pos = torch.stack([gt, gt.flip(0)])[None]  # view 1's patch p sits in reference patch 3 - p
    vis = torch.ones(1, 2, 4)
    right = torch.tensor([[n + start + p, start + 3 - p] for p in range(4)])
    loss, acc = attention_match_loss(_Crafted(right, 2 * n), torch.zeros(1, 2 * n, 8), None, gt_pos, vis,
                                     views=views, patch_start=start, grid=grid)
    assert float(acc) == 1.0 and float(loss) < 1e-3
    self_match = torch.tensor([[n + start + p, n + start + p] for p in range(4)])  # each attends to itself
    loss, acc = attention_match_loss(_Crafted(self_match, 2 * n), torch.zeros(1, 2 * n, 8), None, gt_pos, vis,
                                     views=views, patch_start=start, grid=grid)
    assert float(acc) == 0.0 and float(loss) > 10
    vis[0, 1, :2] = 0  # hidden queries do not count
    wrong_first_two = torch.cat([self_match[:2], right[2:]])
    loss, acc = attention_match_loss(_Crafted(wrong_first_two, 2 * n), torch.zeros(1, 2 * n, 8), None, gt_pos, vis,
                                     views=views, patch_start=start, grid=grid)
    assert float(acc) == 1.0 and float(loss) < 1e-3
    # a point halfway between reference patches 0 and 1 is shared by them: attending to one of the two
    # loses only the other's half of the target, attending to a third loses all of it
    halfway = gt_pos.clone()
    halfway[0, 1, 0] = torch.tensor([0.5, 0.25])
    vis = torch.zeros(1, 2, 4)
    vis[0, 1, 0] = 1
    one = torch.tensor([[n + start, start + 1]])
    loss, _ = attention_match_loss(_Crafted(one, 2 * n), torch.zeros(1, 2 * n, 8), None, halfway, vis,
                                   views=views, patch_start=start, grid=grid)
    assert float(loss) > 10
    third = torch.tensor([[n + start, start + 3]])
    worse, _ = attention_match_loss(_Crafted(third, 2 * n), torch.zeros(1, 2 * n, 8), None, halfway, vis,
                                    views=views, patch_start=start, grid=grid)
    assert float(worse) == pytest.approx(2 * float(loss), rel=0.01)


def test_same_place_share_is_what_attending_to_the_same_place_scores():
    from structsplat.train.correspondence import same_place_share

    grid = (2, 2)
    gt = torch.tensor([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])  # reference patch centres 0..3
    moved = gt.clone()
    moved[:2] += torch.tensor([0.3, 0.0])  # patch 0 moves onto patch 1; patch 1, at the edge, stays nearest 1
    pos = torch.stack([gt, moved])[None]
    vis = torch.ones(1, 2, 4)
    assert float(same_place_share(pos, vis, grid)) == pytest.approx(3 / 4)
    vis[0, 1, 0] = 0  # the moved one hidden: every visible query stayed
    assert float(same_place_share(pos, vis, grid)) == 1.0
    assert float(same_place_share(pos, torch.zeros(1, 2, 4), grid)) == 0.0


@pytest.mark.slow
def test_a_geometry_stage_with_attention_matching_logs_its_terms(tmp_path):
    torch.manual_seed(0)
    train(_run(tmp_path, "loss.correspondence=0", "loss.attention_match=1", "loss.attention_match_layer=0",
               "steps=2"), quiet=True)
    rows = [r for r in read_metrics(tmp_path / "run") if "loss" in r]
    assert len(rows) == 2
    for r in rows:
        assert r["loss"] == pytest.approx(r["camera"] + r["attention_match"], rel=1e-5)
        assert 0.0 <= r["attention_match_acc"] <= 1.0 and "correspondence" not in r
        assert 0.0 <= r["attention_match_prior"] <= 1.0
    with pytest.raises(ValueError, match="global block index"):
        train(_run(tmp_path / "bad", "loss.attention_match=1", "loss.attention_match_layer=9"), quiet=True)
