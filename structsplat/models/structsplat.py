"""The composed StructSplat network: geometry and camera, semantics, texture, Gaussian decoder.

``StructSplat.forward`` runs one feed-forward pass on source views and returns world-space
Gaussians plus the predicted cameras. ``predict_target_cameras`` is the paper's two-stream camera
alignment (section 3.4): the decoder never sees target images; targets only pass through the
geometry encoder and camera head in a second, joint run whose cameras are aligned back onto the
source-only run.

Module names follow the official checkpoints: ``aggregator.*`` and ``camera_head.*`` (VGGT-1B),
``sem_encoder.extractor.*`` (a DINOv3 ConvNeXt backbone, ``structsplat.models.convnext``) and ``gaussian_predictor.*``
(the StructSplat decoder), so each checkpoint loads strictly.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import nn

from structsplat.geometry.alignment import AlignmentResult, align_pose_encodings
from structsplat.geometry.backproject import camera_gaussians_to_world
from structsplat.geometry.pose_encoding import camera_quats_from_pose_encoding, pose_encoding_to_cameras
from structsplat.models.aggregator import Aggregator, AggregatorConfig, AggregatorOutput
from structsplat.models.camera_head import CameraHead, CameraHeadConfig
from structsplat.models.convnext import ConvNextConfig
from structsplat.models.gaussian_head import DecoderTrace, GaussianHead, GaussianHeadConfig, GaussianMaps
from structsplat.models.layers.vision_transformer import VisionTransformerConfig
from structsplat.models.semantic import SemanticEncoder
from structsplat.types import Gaussians

if TYPE_CHECKING:
    from transformers import DINOv3ConvNextConfig


@dataclass(frozen=True)
class SemanticConfig:
    """Architecture of the DINOv3 ConvNeXt backbone (the transformers config fields that matter).

    Args:
        hidden_sizes: channels of the four stages
        depths: blocks per stage
        layer_norm_eps: LayerNorm epsilon
        layer_scale_init_value: initial layer-scale value
    """

    hidden_sizes: tuple[int, int, int, int] = (192, 384, 768, 1536)
    depths: tuple[int, int, int, int] = (3, 3, 27, 3)
    layer_norm_eps: float = 1e-6
    layer_scale_init_value: float = 1e-6

    def backbone_config(self) -> ConvNextConfig:
        """The backbone's architecture, for ``structsplat.models.convnext.ConvNextBackbone``."""
        return ConvNextConfig(hidden_sizes=list(self.hidden_sizes), depths=list(self.depths),
                              hidden_act="gelu", layer_norm_eps=self.layer_norm_eps,
                              layer_scale_init_value=self.layer_scale_init_value, drop_path_rate=0.0)

    def transformers_config(self) -> DINOv3ConvNextConfig:
        """The same architecture as a transformers ``DINOv3ConvNextConfig`` (imports transformers)."""
        from transformers import DINOv3ConvNextConfig

        return DINOv3ConvNextConfig(hidden_sizes=list(self.hidden_sizes), depths=list(self.depths),
                                    hidden_act="gelu", layer_norm_eps=self.layer_norm_eps,
                                    layer_scale_init_value=self.layer_scale_init_value, drop_path_rate=0.0)


@dataclass(frozen=True)
class StructSplatConfig:
    """Everything needed to build a StructSplat network.

    Args:
        image_size: model input (H, W), both multiples of the patch size
        aggregator: geometry encoder
        camera_head: camera decoder
        semantic: DINOv3 ConvNeXt backbone
        head: Gaussian decoder
    """

    image_size: tuple[int, int] = (294, 518)
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig.vggt_1b)
    camera_head: CameraHeadConfig = field(default_factory=CameraHeadConfig.vggt_1b)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    head: GaussianHeadConfig = field(default_factory=GaussianHeadConfig.official)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> StructSplatConfig:
        """Inverse of ``to_dict`` (lists become tuples)."""
        def tup(d: dict) -> dict:
            return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

        agg = tup(data["aggregator"])
        agg["patch_embed"] = VisionTransformerConfig(**tup(agg["patch_embed"]))
        return cls(
            image_size=tuple(data["image_size"]),
            aggregator=AggregatorConfig(**agg),
            camera_head=CameraHeadConfig(**tup(data["camera_head"])),
            semantic=SemanticConfig(**tup(data["semantic"])),
            head=GaussianHeadConfig(**tup(data["head"])),
        )


@dataclass
class Prediction:
    """Output of one feed-forward pass on S source views.

    Gaussians are flattened in the official order ``n = ((s·G + g)·H + row)·W + col``.

    Args:
        means: world positions [B, N, 3]
        quats: world rotations, w,x,y,z [B, N, 4]
        scales: linear scales [B, N, 3]
        opacities: opacities in (0, 1) [B, N]
        colors: linear RGB [B, N, 3]
        extrinsics: world-to-camera per view [B, S, 3, 4]
        intrinsics: pixel intrinsics per view [B, S, 3, 3]
        pose_enc: VGGT pose encodings (last refinement iteration) [B, S, 9]
        depth: depth of the first Gaussian layer per pixel [B, S, H, W]
        depth_opacity: opacity of that first layer [B, S, H, W]
        maps: the camera-space maps, when requested
        pose_enc_list: pose encodings of every refinement iteration, each [B, S, 9]
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor
    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    pose_enc: torch.Tensor
    depth: torch.Tensor
    depth_opacity: torch.Tensor
    maps: GaussianMaps | None = None
    pose_enc_list: list[torch.Tensor] = field(default_factory=list)

    def gaussians(self, index: int = 0) -> Gaussians:
        """The Gaussians of batch element ``index`` as a :class:`~structsplat.types.Gaussians`."""
        return Gaussians(self.means[index], self.quats[index], self.scales[index], self.opacities[index],
                         self.colors[index])


@dataclass
class TargetCameras:
    """Target cameras aligned into the source-only frame (two-stream alignment).

    Args:
        extrinsics: aligned world-to-camera per target [B, T, 3, 4]
        intrinsics: pixel intrinsics per target (from the joint run's fields of view) [B, T, 3, 3]
        pose_enc: aligned pose encodings [B, T, 9]
        joint_pose_enc: the joint run's encodings, un-permuted to sources-then-targets [B, S + T, 9]
        alignment: the fitted rotation delta, scale and offset
    """

    extrinsics: torch.Tensor
    intrinsics: torch.Tensor
    pose_enc: torch.Tensor
    joint_pose_enc: torch.Tensor
    alignment: AlignmentResult


@dataclass
class ForwardTrace:
    """Intermediates of one forward pass, filled when a trace is passed (golden checks, debugging).

    Args:
        tokens: the aggregator's per-layer tokens
        sem_input: the semantic encoder's resized, normalised input [B, S, 3, H32, W32]
        sem_features: the four semantic stage maps, each [B, S, C_k, h_k, w_k]
        decoder: the Gaussian decoder's intermediates
    """

    tokens: AggregatorOutput | None = None
    sem_input: torch.Tensor | None = None
    sem_features: tuple[torch.Tensor, ...] = ()
    decoder: DecoderTrace = field(default_factory=DecoderTrace)


def channels_last_maps(x: torch.Tensor) -> torch.Tensor:
    """[B, S, G, c, H, W] -> [B, S, G, H, W, c]."""
    return x.permute(0, 1, 2, 4, 5, 3)


class StructSplat(nn.Module):
    """The StructSplat network.

    Args:
        config: architecture; ``StructSplatConfig()`` is the official dl3dv model
    """

    def __init__(self, config: StructSplatConfig | None = None) -> None:
        super().__init__()
        config = config or StructSplatConfig()
        self.config = config
        layers = tuple(sorted(set(config.head.intermediate_layer_idx)))
        agg_cfg = config.aggregator
        if tuple(agg_cfg.output_layers) != layers:
            agg_cfg = AggregatorConfig(**{**agg_cfg.__dict__, "output_layers": layers})
        self.aggregator = Aggregator.from_config(agg_cfg)
        self.camera_head = CameraHead.from_config(config.camera_head)
        self.sem_encoder = SemanticEncoder.from_config(config.semantic.backbone_config(),
                                                       size_from=config.image_size)
        self.gaussian_predictor = GaussianHead(config.head)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_size

    def to_inference(self, dtype: torch.dtype = torch.float32) -> StructSplat:
        """Prepare the network for inference in ``dtype``, in place: eval mode, no gradients.

        ``torch.float32`` keeps the official numerics (the CPU fast paths of the float32 forward,
        such as the pointwise convolutions as matrix products, are always on). ``torch.bfloat16``
        casts the aggregator, the semantic encoder and the Gaussian head to bfloat16, the head
        channels-last (oneDNN/AMX convolutions); the camera head stays float32, as in the official
        code, and the resizes and the Gaussian activations run in float32. Casting to bfloat16
        replaces the float32 weights (memory then holds the bfloat16 copy only, also for a model
        loaded from a memory-mapped checkpoint); casting back does not restore their precision.

        Args:
            dtype: ``torch.float32`` or ``torch.bfloat16``

        Returns:
            ``self``.
        """
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"to_inference supports float32 and bfloat16, got {dtype}")
        if dtype == torch.float32 and self.aggregator.camera_token.dtype == torch.bfloat16:
            warnings.warn("casting a bfloat16 StructSplat back to float32 keeps the bfloat16-rounded weights; "
                          "reload the model for the official float32 numerics", stacklevel=2)
        self.eval().requires_grad_(False)
        # the normalisation constants stay float32: the images are normalised in float32
        constants = [(m, k, b) for m in (self.aggregator, self.sem_encoder) for k, b in m._buffers.items()
                     if b is not None and b.dtype == torch.float32]
        self.camera_head.float()
        if dtype != torch.float32:
            # Own copies of the float32 camera head: a model loaded from a memory-mapped checkpoint would
            # otherwise keep the whole mapping, with every page the cast below reads, resident.
            for param in self.camera_head.parameters():
                param.data = param.data.clone()
        self.aggregator.to(dtype)
        self.sem_encoder.to(dtype)
        self.gaussian_predictor.to(dtype, memory_format=torch.channels_last if dtype == torch.bfloat16
                                   else torch.contiguous_format)
        for module, key, buf in constants:
            module._buffers[key] = buf
        return self

    def encode_geometry(self, images: torch.Tensor) -> tuple[AggregatorOutput, list[torch.Tensor]]:
        """Geometry tokens and camera pose encodings of every refinement iteration.

        Args:
            images: RGB in [0, 1] [B, S, 3, H, W]
        """
        tokens = self.aggregator(images)
        return tokens, self.camera_head(tokens.last).pose_enc_list

    def forward(self, images: torch.Tensor, *, return_maps: bool = False,
                trace: ForwardTrace | None = None, head_views_per_chunk: int | None = 8) -> Prediction:
        """One feed-forward pass on source views.

        Args:
            images: RGB in [0, 1], H and W multiples of 14 [B, S, 3, H, W]
            return_maps: keep the camera-space Gaussian maps (and raw maps) in the result
            trace: filled with intermediates when given
            head_views_per_chunk: views the Gaussian head decodes at once (8, as the official code). 1
                lowers the peak memory (fp32, 2 views at 294x518: 12.6 -> 9.8 GB) but changes oneDNN's
                rounding: outputs then differ from those of the default chunking by about 1e-6; both stay
                inside the fixture tolerance

        Returns:
            World-space Gaussians and the per-view cameras.
        """
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, S, 3, H, W], got {tuple(images.shape)}")
        b, s, _, h, w = images.shape
        tokens, pose_list = self.encode_geometry(images)
        pose_enc = pose_list[-1]
        extrinsics, intrinsics = pose_encoding_to_cameras(pose_enc, h, w)
        sem = self.sem_encoder(images)
        maps = self.gaussian_predictor(tokens.tokens, images, tokens.patch_start_idx, sem, return_raw=return_maps,
                                       trace=None if trace is None else trace.decoder,
                                       frames_chunk_size=head_views_per_chunk)
        if trace is not None:
            trace.tokens, trace.sem_features = tokens, tuple(sem)
            trace.sem_input = self.sem_encoder.preprocess(images)
        means, quats = camera_gaussians_to_world(
            maps.depth, channels_last_maps(maps.rotation), extrinsics, intrinsics,
            cam_quats=camera_quats_from_pose_encoding(pose_enc))
        return Prediction(
            means=means.reshape(b, -1, 3),
            quats=quats.reshape(b, -1, 4),
            scales=channels_last_maps(maps.scale).reshape(b, -1, 3),
            opacities=maps.opacity.reshape(b, -1),
            colors=channels_last_maps(maps.color).reshape(b, -1, 3),
            extrinsics=extrinsics,
            intrinsics=intrinsics,
            pose_enc=pose_enc,
            depth=maps.depth[:, :, 0],
            depth_opacity=maps.opacity[:, :, 0],
            maps=maps if return_maps else None,
            pose_enc_list=pose_list,
        )

    def predict_target_cameras(self, source_images: torch.Tensor, target_images: torch.Tensor, *,
                               frame_order: torch.Tensor | None = None,
                               source_pose_enc: torch.Tensor | None = None) -> TargetCameras:
        """Cameras of target views in the frame of the source-only prediction, without leakage.

        Run B is the source-only geometry pass (``source_pose_enc`` from ``forward`` may be passed to
        avoid recomputing it); run A feeds sources and targets together in frame order. The target
        cameras of run A are aligned onto run B using the sources as anchors. Gaussians never depend
        on ``target_images``.

        Args:
            source_images: RGB in [0, 1] [B, S, 3, H, W]
            target_images: RGB in [0, 1] [B, T, 3, H, W]
            frame_order: positions into ``cat(sources, targets)`` listing the views in the order fed
                to run A (the official ``sorting_idx``, by frame number); default sources then
                targets [B, S + T] or [S + T]
            source_pose_enc: run B's pose encodings, if already computed [B, S, 9]

        Returns:
            The aligned target cameras.
        """
        b, s, _, h, w = source_images.shape
        t = target_images.shape[1]
        if s < 2:
            raise ValueError(f"camera alignment needs at least 2 source views, got {s}")
        if source_pose_enc is None:
            source_pose_enc = self.encode_geometry(source_images)[1][-1]
        joint = torch.cat([source_images, target_images], dim=1)
        if frame_order is None:
            order = torch.arange(s + t, device=joint.device).expand(b, -1)
        else:
            order = torch.as_tensor(frame_order, device=joint.device).long()
            order = order.expand(b, -1) if order.ndim == 1 else order
            if order.shape != (b, s + t) or not torch.equal(order.sort(dim=1).values,
                                                           torch.arange(s + t, device=joint.device).expand(b, -1)):
                raise ValueError(f"frame_order must be a permutation of 0..{s + t - 1} per batch element")
        sorted_images = torch.gather(joint, 1, order[:, :, None, None, None].expand_as(joint))
        joint_sorted = self.encode_geometry(sorted_images)[1][-1]
        joint_pose_enc = torch.gather(joint_sorted, 1, order.argsort(dim=1)[:, :, None].expand(-1, -1, 9))
        result = align_pose_encodings(source_pose_enc, joint_pose_enc)
        extrinsics, intrinsics = pose_encoding_to_cameras(result.target_pose_enc, h, w)
        return TargetCameras(extrinsics, intrinsics, result.target_pose_enc, joint_pose_enc, result)
