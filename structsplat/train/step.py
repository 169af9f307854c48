"""One training forward pass: sources → Gaussians, two-stream target cameras, renders, loss.

:class:`TrainStep` is the module that ``DistributedDataParallel`` wraps, so everything that
touches trainable parameters runs inside its ``forward``. The Gaussians come from the source
views only; the target cameras come from :meth:`StructSplat.predict_target_cameras` (the joint
run only feeds the frozen aggregator and camera head and is aligned back onto the source-only
frame), so the decoder never sees a target image. Renders cover the sources (with their
predicted cameras) and the targets, at the model resolution, and the loss compares them with
the ground-truth images.

Freezing: the aggregator, camera head and DINOv3 encoder are frozen (``requires_grad=False``,
eval mode) unless listed in ``unfreeze``; the Gaussian decoder always trains. Frozen parts run
under ``torch.no_grad`` when nothing upstream of them trains, so no activations are kept.

Geometry supervision (a deviation from the paper for training from scratch, ``docs/training.md``):
a batch may carry ground-truth pose encodings of all its views and depths of its sources (the
synthetic scenes do). Then the camera loss supervises every refinement iteration of the
source-only run and the joint run's cameras of all views, and the depth loss the decoder's
first-layer depth of each source pixel (:class:`~structsplat.train.losses.GeometryLoss`).
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass

import torch
from torch import nn

from structsplat.geometry.backproject import camera_gaussians_to_world
from structsplat.geometry.pose_encoding import pose_encoding_to_cameras
from structsplat.geometry.quaternions import matrix_to_quat, quat_multiply
from structsplat.models.structsplat import StructSplat, channels_last_maps
from structsplat.render import rasterize, resolve_backend
from structsplat.train.config import RENDER_CAMERAS
from structsplat.train.correspondence import (
    AttentionMatch,
    CorrespondenceHead,
    attention_match_loss,
    correspondence_loss,
    patch_centres,
    same_place_share,
)
from structsplat.train.losses import GeometryLoss, LossTerms, StructSplatLoss

__all__ = ["FROZEN_BY_DEFAULT", "Batch", "TrainStep", "freeze", "gaussians_in_camera", "render_views",
           "trainable_parameters"]

FROZEN_BY_DEFAULT = ("aggregator", "camera_head", "sem_encoder")


@dataclass
class Batch:
    """Images of B samples at the model size, sources first.

    Args:
        sources: source views [B, S, 3, H, W]
        targets: target views [B, T, 3, H, W]
        frame_order: positions into ``cat(sources, targets)`` in frame order [B, S + T]
        gt_pose_enc: ground-truth pose encodings, sources then targets, world = first source, scene
            scale normalised (optional) [B, S + T, 9]
        gt_depth: ground-truth depths of the sources in the same scale (optional) [B, S, H, W]
        gt_corr: each patch centre's position in the first source's image, normalised, sources
            then targets (optional; :mod:`structsplat.train.correspondence`) [B, S + T, P, 2]
        gt_corr_visible: whether it is seen there, 0/1 (optional) [B, S + T, P]
    """

    sources: torch.Tensor
    targets: torch.Tensor
    frame_order: torch.Tensor
    gt_pose_enc: torch.Tensor | None = None
    gt_depth: torch.Tensor | None = None
    gt_corr: torch.Tensor | None = None
    gt_corr_visible: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> Batch:
        def move(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device)

        return Batch(self.sources.to(device), self.targets.to(device), self.frame_order.to(device),
                     move(self.gt_pose_enc), move(self.gt_depth), move(self.gt_corr), move(self.gt_corr_visible))

    def supervision(self) -> dict[str, torch.Tensor]:
        """The ground-truth tensors present, as keyword arguments of :meth:`TrainStep.forward`."""
        out = {"gt_pose_enc": self.gt_pose_enc, "gt_depth": self.gt_depth, "gt_corr": self.gt_corr,
               "gt_corr_visible": self.gt_corr_visible}
        return {k: v for k, v in out.items() if v is not None}


def freeze(model: StructSplat, unfreeze: Sequence[str] = ()) -> list[str]:
    """Freeze the pretrained towers except those named; the decoder always trains.

    Args:
        model: the network
        unfreeze: towers to train too ("aggregator", "camera_head", "sem_encoder")

    Returns:
        Names of the frozen towers.
    """
    frozen = [name for name in FROZEN_BY_DEFAULT if name not in unfreeze]
    for name, module in model.named_children():
        module.requires_grad_(name not in frozen)
    return frozen


def trainable_parameters(model: nn.Module) -> list[tuple[str, nn.Parameter]]:
    """(name, parameter) of every parameter that requires a gradient, in module order."""
    return [(n, p) for n, p in model.named_parameters() if p.requires_grad]


def _viewmats(extrinsics: torch.Tensor) -> torch.Tensor:
    """[C, 3, 4] world-to-camera → [C, 4, 4]."""
    bottom = torch.zeros_like(extrinsics[:, :1, :])
    bottom[:, 0, 3] = 1.0
    return torch.cat([extrinsics, bottom], dim=1)


def gaussians_in_camera(means: torch.Tensor, quats: torch.Tensor, extrinsic: torch.Tensor,
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians moved into a camera's frame, ``x_c = R·x + t`` and ``q_c = q(R) ⊗ q``, differentiably.

    Rendering them with an identity view matrix gives the image of the camera ``[R | t]``.

    Args:
        means: world positions [N, 3]
        quats: rotations w,x,y,z [N, 4]
        extrinsic: one world-to-camera [R | t] [3, 4]

    Returns:
        (camera-frame means [N, 3], camera-frame rotations [N, 4])
    """
    rot, trans = extrinsic[:, :3], extrinsic[:, 3]
    cam_quats = quat_multiply(matrix_to_quat(rot)[None].expand_as(quats), quats)
    return means @ rot.T + trans, cam_quats


def render_views(means: torch.Tensor, quats: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor,
                 colors: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor, height: int, width: int,
                 backend: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """Render one sample's Gaussians into C cameras in float32 (autocast off).

    Cameras that carry gradients (an unfrozen camera head) are handled on every backend: the
    Gaussians are moved into each camera's frame and rendered from the origin, which gives the
    same image with gradients to the extrinsics. The intrinsics get gradients only with the
    "torch" backend (the cpu and gsplat kernels do not differentiate K; there K is detached).

    Args:
        means: world positions [N, 3]
        quats: rotations w,x,y,z [N, 4]
        scales: linear scales [N, 3]
        opacities: opacities [N]
        colors: RGB [N, 3]
        extrinsics: world-to-camera [C, 3, 4]
        intrinsics: pixel intrinsics [C, 3, 3]
        height: image height
        width: image width
        backend: rasterizer backend

    Returns:
        (rgb [C, 3, H, W], expected depth [C, H, W])
    """
    dev_type = means.device.type
    ctx = torch.autocast(dev_type, enabled=False) if dev_type in ("cpu", "cuda") else nullcontext()
    with ctx:
        g = [t.float() for t in (means, quats, scales, opacities, colors)]
        ext, k = extrinsics.float(), intrinsics.float()
        name = resolve_backend(backend, means.device)
        if name == "torch" or not (ext.requires_grad or k.requires_grad):
            out, _, _ = rasterize(*g, _viewmats(ext), k, width, height, mode="RGB+ED", backend=name)
        else:
            eye = torch.eye(4, dtype=ext.dtype, device=ext.device)[None]
            views = []
            for c in range(ext.shape[0]):
                cam_means, cam_quats = gaussians_in_camera(g[0], g[1], ext[c])
                views.append(rasterize(cam_means, cam_quats, *g[2:], eye, k[c:c + 1].detach(), width, height,
                                       mode="RGB+ED", backend=name)[0])
            out = torch.cat(views)
    return out[..., :3].permute(0, 3, 1, 2), out[..., 3]


class TrainStep(nn.Module):
    """Model + loss: ``forward(batch)`` returns the loss terms of a batch.

    Args:
        model: the network (its towers frozen or not by :func:`freeze`)
        loss: the loss module
        render_backend: rasterizer backend
        autocast_dtype: dtype of autocast around the network (None: full precision)
        geometry_loss: camera and depth supervision, used when a batch carries ground truth
        render_camera_grad: let the rendering loss reach the predicted cameras (False: the cameras
            are detached before rendering; they then learn from the camera loss alone)
        render_cameras: "predicted" (the paper) or "ground_truth": the Gaussians are placed with the
            batch's true source cameras and rendered into its true cameras, so the decoder learns depth
            and appearance for right cameras while the camera head is still learning (needs
            ``gt_pose_enc``; the camera head then learns from the camera loss alone)
        geometry_only: run only the aggregator and camera head on all views and train them by the
            camera loss (a curriculum's geometry stage; see :meth:`geometry_terms`)
        correspondence: weight of the dense correspondence loss of the geometry stage (0 off; needs
            ``geometry_only``); its head, :attr:`correspondence_head`, trains with the towers and is
            not part of the model
        attention_match: weight of the attention-matching loss of the geometry stage (0 off; needs
            ``geometry_only``; :func:`~structsplat.train.correspondence.attention_match_loss`)
        attention_match_layer: the global-attention block whose first head it supervises
    """

    def __init__(self, model: StructSplat, loss: StructSplatLoss, render_backend: str = "auto",
                 autocast_dtype: torch.dtype | None = None, geometry_loss: GeometryLoss | None = None,
                 render_camera_grad: bool = True, render_cameras: str = "predicted", geometry_only: bool = False,
                 correspondence: float = 0.0,
                 attention_match: float = 0.0, attention_match_layer: int = 1) -> None:
        super().__init__()
        if render_cameras not in RENDER_CAMERAS:
            raise ValueError(f"render_cameras must be one of {', '.join(RENDER_CAMERAS)}, got {render_cameras!r}")
        if geometry_only and (geometry_loss is None or geometry_loss.camera_weight <= 0):
            raise ValueError("geometry_only training needs the camera loss (loss.camera > 0)")
        if (correspondence > 0 or attention_match > 0) and not geometry_only:
            raise ValueError("loss.correspondence and loss.attention_match act in the geometry stage: "
                             "set model.geometry_only: true")
        depth = len(model.aggregator.global_blocks)
        if attention_match > 0 and not 0 <= attention_match_layer < depth:
            raise ValueError(f"loss.attention_match_layer must be a global block index 0..{depth - 1}, "
                             f"got {attention_match_layer}")
        self.attention_match_weight = float(attention_match)
        self.attention_match_layer = int(attention_match_layer)
        self.geometry_only = geometry_only
        self.correspondence_weight = float(correspondence)
        self.correspondence_head = CorrespondenceHead(model.camera_head.token_norm.normalized_shape[0]) \
            if correspondence > 0 else None
        self.model = model
        self.loss = loss
        self.render_backend = render_backend
        self.autocast_dtype = autocast_dtype
        self.geometry_loss = geometry_loss
        self.render_camera_grad = render_camera_grad
        self.render_cameras = render_cameras

    def train(self, mode: bool = True) -> TrainStep:
        """Train mode for the trainable parts; frozen towers (and LPIPS) stay in eval mode."""
        super().train(mode)
        for module in self.model.children():
            if not any(p.requires_grad for p in module.parameters()):
                module.eval()
        self.loss.eval()
        return self

    def _autocast(self, device: torch.device):
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(device.type, dtype=self.autocast_dtype)

    def forward(self, sources: torch.Tensor, targets: torch.Tensor, frame_order: torch.Tensor,
                gt_pose_enc: torch.Tensor | None = None, gt_depth: torch.Tensor | None = None,
                gt_corr: torch.Tensor | None = None, gt_corr_visible: torch.Tensor | None = None) -> LossTerms:
        """Loss of one batch.

        Args:
            sources: source views [B, S, 3, H, W]
            targets: target views [B, T, 3, H, W]
            frame_order: positions into ``cat(sources, targets)`` in frame order [B, S + T]
            gt_pose_enc: ground-truth pose encodings, sources then targets (optional) [B, S + T, 9]
            gt_depth: ground-truth source depths (optional) [B, S, H, W]
            gt_corr: correspondence targets, sources then targets (optional) [B, S + T, P, 2]
            gt_corr_visible: their visibility (optional) [B, S + T, P]

        Returns:
            The loss terms (``total`` has the gradient).
        """
        if self.geometry_only:
            return self.geometry_terms(sources, targets, frame_order, gt_pose_enc, gt_corr, gt_corr_visible)
        m = self.model
        b, s, _, h, w = sources.shape
        geometry_trains = any(p.requires_grad for p in m.aggregator.parameters()) or \
            any(p.requires_grad for p in m.camera_head.parameters())
        with self._autocast(sources.device):
            pred = m(sources, return_maps=True)
            cams_ctx = nullcontext() if geometry_trains else torch.no_grad()
            with cams_ctx:
                tc = m.predict_target_cameras(sources, targets, frame_order=frame_order,
                                              source_pose_enc=pred.pose_enc) if targets.shape[1] else None
        assert pred.maps is not None
        means, quats = pred.means, pred.quats
        if self.render_cameras == "ground_truth":
            if gt_pose_enc is None:
                raise ValueError("model.render_cameras 'ground_truth' needs ground-truth poses: use procedural data "
                                 "(synthetic:...)")
            gt_ext, gt_k = pose_encoding_to_cameras(gt_pose_enc[:, :s + targets.shape[1]].float(), h, w)
            maps = pred.maps
            means, quats = camera_gaussians_to_world(maps.depth.float(), channels_last_maps(maps.rotation).float(),
                                                     gt_ext[:, :s], gt_k[:, :s])
            means, quats = means.reshape(b, -1, 3), quats.reshape(b, -1, 4)
        renders = []
        for i in range(b):
            if self.render_cameras == "ground_truth":
                ext, k = gt_ext[i], gt_k[i]
            else:
                ext, k = pred.extrinsics[i], pred.intrinsics[i]
                if tc is not None:
                    ext = torch.cat([ext, tc.extrinsics[i].to(ext.dtype)])
                    k = torch.cat([k, tc.intrinsics[i].to(k.dtype)])
            if not self.render_camera_grad:
                ext, k = ext.detach(), k.detach()
            rgb, _ = render_views(means[i], quats[i], pred.scales[i], pred.opacities[i], pred.colors[i],
                                  ext, k, h, w, self.render_backend)
            renders.append(rgb)
        rendered = torch.cat(renders)
        truth = torch.cat([sources, targets], dim=1).reshape(-1, 3, h, w)
        terms = self.loss(rendered, truth, pred.maps.depth)
        if self.geometry_loss is not None and (gt_pose_enc is not None or gt_depth is not None):
            joint = tc.joint_pose_enc if tc is not None else None
            terms = self.geometry_loss.add_to(terms, pred.pose_enc_list, joint, pred.depth, gt_pose_enc, gt_depth)
        return terms

    def geometry_terms(self, sources: torch.Tensor, targets: torch.Tensor, frame_order: torch.Tensor,
                       gt_pose_enc: torch.Tensor | None, gt_corr: torch.Tensor | None = None,
                       gt_corr_visible: torch.Tensor | None = None) -> LossTerms:
        """Camera loss of the aggregator and camera head alone, on every view in frame order.

        The views go in as the joint run of :meth:`StructSplat.predict_target_cameras` feeds them (the
        first in frame order, the first source, is the reference camera of the ground truth); each
        refinement iteration is weighted as in :class:`GeometryLoss`. With a correspondence weight, the
        :class:`~structsplat.train.correspondence.CorrespondenceHead` reads the last layer's patch
        tokens and :func:`~structsplat.train.correspondence.correspondence_loss` is added; with an
        attention-matching weight, :func:`~structsplat.train.correspondence.attention_match_loss` on
        the first head of global block ``attention_match_layer``. The rendering terms are absent
        (None): nothing is decoded or rendered.

        Args:
            sources: source views [B, S, 3, H, W]
            targets: target views [B, T, 3, H, W]
            frame_order: positions into ``cat(sources, targets)`` in frame order [B, S + T]
            gt_pose_enc: ground-truth pose encodings, sources then targets [B, S + T, 9]
            gt_corr: correspondence targets, sources then targets [B, S + T, P, 2]
            gt_corr_visible: their visibility [B, S + T, P]
        """
        if gt_pose_enc is None:
            raise ValueError("geometry_only training needs ground-truth poses: use procedural data (synthetic:...)")
        head = self.correspondence_head
        match = self.attention_match_weight > 0
        if (head is not None or match) and (gt_corr is None or gt_corr_visible is None):
            raise ValueError("loss.correspondence and loss.attention_match need correspondence targets: use "
                             "procedural data (synthetic:...)")
        images = torch.cat([sources, targets], dim=1)
        order = torch.as_tensor(frame_order, device=images.device).long()
        order = order.expand(images.shape[0], -1) if order.ndim == 1 else order
        images = torch.gather(images, 1, order[:, :, None, None, None].expand_as(images))
        gt = torch.gather(gt_pose_enc, 1, order[:, :, None].expand(-1, -1, gt_pose_enc.shape[-1]))
        agg = self.model.aggregator
        capture = AttentionMatch(agg.global_blocks[self.attention_match_layer].attn) if match else nullcontext()
        with self._autocast(sources.device), capture:
            tokens, pose_list = self.model.encode_geometry(images)
            if head is not None:
                _, _, own = patch_centres(images.shape[-2], images.shape[-1], agg.patch_size)
                positions, logits = head(tokens.last[:, :, tokens.patch_start_idx:], own)
        assert self.geometry_loss is not None
        cam = self.geometry_loss.iterations_loss(pose_list, gt)
        total = self.geometry_loss.camera_weight * cam
        corr = attn = attn_acc = attn_prior = None
        if head is not None or match:
            assert gt_corr is not None and gt_corr_visible is not None
            if bool((order[:, 0] != 0).any()):
                raise ValueError("correspondence targets refer to the first source, which must come first in frame order")
            idx = order[:, :, None].expand(-1, -1, gt_corr.shape[2])
            corr_pos = torch.gather(gt_corr, 1, idx[..., None].expand(-1, -1, -1, 2))
            corr_vis = torch.gather(gt_corr_visible, 1, idx)
        if head is not None:
            corr = correspondence_loss(positions, logits, corr_pos, corr_vis)
            total = total + self.correspondence_weight * corr
        if match:
            assert isinstance(capture, AttentionMatch) and capture.inputs is not None
            with self._autocast(sources.device):
                attn, attn_acc = attention_match_loss(capture.attention, *capture.inputs, corr_pos, corr_vis,
                                                      views=images.shape[1], patch_start=tokens.patch_start_idx,
                                                      grid=tokens.patch_grid)
            attn_prior = same_place_share(corr_pos, corr_vis, tokens.patch_grid)
            total = total + self.attention_match_weight * attn
        return LossTerms(total=total, mse=None, ssim=None, lpips=None, depth=None, psnr=None, camera=cam.detach(),
                         correspondence=None if corr is None else corr.detach(),
                         attention_match=None if attn is None else attn.detach(), attention_match_acc=attn_acc,
                         attention_match_prior=attn_prior)
