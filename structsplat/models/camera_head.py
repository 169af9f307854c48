"""The camera decoder: VGGT's camera head (adaLN-modulated trunk with iterative refinement).

It reads the camera token (token 0) of the aggregator's last layer, [B, S, 2C], and predicts the
9-number pose encoding ``absT_quaR_FoV`` per view: ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h,
fov_w]`` (world-to-camera translation, raw scalar-last quaternion, field of view in radians; see
``docs/conventions.md`` and ``structsplat.geometry.pose_encoding``).

Each of the ``num_iterations`` refinement steps:

1. embeds the previous *raw* accumulated estimate (``empty_pose_tokens`` the first time) with
   ``embed_pose`` and turns it into ``shift, scale, gate`` with ``poseLN_modulation``
   (SiLU then Linear(2C, 3*2C));
2. modulates the fixed, normalised camera tokens:
   ``x = gate * (LN_noaffine(tokens) * (1 + scale) + shift) + tokens``;
3. runs the trunk (plain blocks over the S views of each batch element; no qk-norm, no RoPE),
   ``trunk_norm`` and the ``pose_branch`` MLP (2C -> C -> 9) to get a delta;
4. accumulates the delta and appends the activated encoding (translation and quaternion linear,
   FoV ReLU by default) to the outputs.

The head always runs in its parameter dtype with autocast disabled (float32 under a bf16 autocast
region), like the official code. Parameter names match the checkpoint keys ``camera_head.*``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from structsplat.models.layers.transformer import Block, Mlp, init_linear_weights

__all__ = ["POSE_ENCODING_DIM", "CameraHead", "CameraHeadConfig", "CameraHeadOutput", "activate_pose"]

POSE_ENCODING_DIM = 9
_ACTIVATIONS = ("linear", "relu", "exp", "inv_log")


@dataclass(frozen=True)
class CameraHeadConfig:
    """Constructor arguments of :class:`CameraHead`.

    Args:
        dim_in: width of the aggregator tokens 2C.
        trunk_depth: number of trunk blocks.
        num_heads: attention heads of the trunk.
        mlp_ratio: trunk MLP hidden width as a multiple of ``dim_in``.
        init_values: initial LayerScale value of the trunk.
        num_iterations: refinement iterations.
        trans_act: activation of the translation (``linear``, ``relu``, ``exp``, ``inv_log``).
        quat_act: activation of the quaternion.
        fov_act: activation of the two fields of view.
    """

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4
    trans_act: str = "linear"
    quat_act: str = "linear"
    fov_act: str = "relu"

    @classmethod
    def vggt_1b(cls) -> CameraHeadConfig:
        """The VGGT-1B camera head (216,174,610 parameters)."""
        return cls()

    @classmethod
    def vggt_small_fixture(cls) -> CameraHeadConfig:
        """The camera head of the ``vggt_small`` fixture (width 192, 2 trunk blocks, 4 heads)."""
        return cls(dim_in=192, trunk_depth=2, num_heads=4)


@dataclass
class CameraHeadOutput:
    """Pose encodings of every refinement iteration.

    Args:
        pose_enc_list: activated encodings, one per iteration, the last is the final estimate;
            each [B, S, 9]
    """

    pose_enc_list: list[torch.Tensor]

    @property
    def pose_enc(self) -> torch.Tensor:
        """The final (last-iteration) pose encoding [B, S, 9]."""
        return self.pose_enc_list[-1]


def _activate(x: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "linear":
        return x
    if kind == "relu":
        return F.relu(x)
    if kind == "exp":
        return torch.exp(x)
    if kind == "inv_log":
        return torch.sign(x) * torch.expm1(torch.abs(x))
    raise ValueError(f"unknown activation {kind!r}; expected one of {_ACTIVATIONS}")


def activate_pose(
    pose_enc: torch.Tensor, trans_act: str = "linear", quat_act: str = "linear", fov_act: str = "relu"
) -> torch.Tensor:
    """Apply the per-part activations to a raw pose encoding.

    Args:
        pose_enc: raw encoding ``[t(3), q(4), fov(2)]`` [..., 9]
        trans_act: activation of the translation.
        quat_act: activation of the quaternion.
        fov_act: activation of the fields of view.

    Returns:
        The activated encoding [..., 9].
    """
    t, q, fov = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7:]
    return torch.cat([_activate(t, trans_act), _activate(q, quat_act), _activate(fov, fov_act)], dim=-1)


class CameraHead(nn.Module):
    """VGGT camera head.

    Args:
        dim_in: width of the aggregator tokens 2C.
        trunk_depth: number of trunk blocks.
        num_heads: attention heads of the trunk.
        mlp_ratio: trunk MLP hidden width as a multiple of ``dim_in``.
        init_values: initial LayerScale value.
        num_iterations: default number of refinement iterations.
        trans_act: activation of the translation.
        quat_act: activation of the quaternion.
        fov_act: activation of the fields of view.
    """

    def __init__(
        self,
        dim_in: int = 2048,
        trunk_depth: int = 4,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        num_iterations: int = 4,
        trans_act: str = "linear",
        quat_act: str = "linear",
        fov_act: str = "relu",
    ) -> None:
        super().__init__()
        for act in (trans_act, quat_act, fov_act):
            if act not in _ACTIVATIONS:
                raise ValueError(f"unknown activation {act!r}; expected one of {_ACTIVATIONS}")
        self.num_iterations = num_iterations
        self.acts = {"trans_act": trans_act, "quat_act": quat_act, "fov_act": fov_act}

        self.trunk = nn.Sequential(
            *(
                Block(dim_in, num_heads, mlp_ratio=mlp_ratio, init_values=init_values)
                for _ in range(trunk_depth)
            )
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_ENCODING_DIM))
        self.embed_pose = nn.Linear(POSE_ENCODING_DIM, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_ENCODING_DIM)
        init_linear_weights(self)

    @classmethod
    def from_config(cls, config: CameraHeadConfig) -> CameraHead:
        """Build from a :class:`CameraHeadConfig`."""
        return cls(**asdict(config))

    def forward(self, tokens: torch.Tensor, num_iterations: int | None = None) -> CameraHeadOutput:
        """Predict pose encodings from the aggregator's last layer.

        Args:
            tokens: last-layer aggregator tokens (camera token at index 0), or the camera tokens
                alone [B, S, P, 2C] or [B, S, 2C]
            num_iterations: refinement iterations; defaults to the constructor's value.

        Returns:
            The activated pose encoding of every iteration, each [B, S, 9].
        """
        iterations = self.num_iterations if num_iterations is None else num_iterations
        if iterations < 1:
            raise ValueError(f"num_iterations must be >= 1, got {iterations}")
        cam = tokens[:, :, 0] if tokens.ndim == 4 else tokens
        dtype = self.token_norm.weight.dtype
        with torch.autocast(device_type=cam.device.type, enabled=False):
            cam = self.token_norm(cam.to(dtype))  # fixed across iterations
            cam_normed = self.adaln_norm(cam)
            b, s, _ = cam.shape
            pred: torch.Tensor | None = None
            outputs: list[torch.Tensor] = []
            for _ in range(iterations):
                if pred is None:
                    cond = self.embed_pose(self.empty_pose_tokens.expand(b, s, -1))
                else:
                    cond = self.embed_pose(pred.detach())
                shift, scale, gate = self.poseLN_modulation(cond).chunk(3, dim=-1)
                x = gate * (cam_normed * (1 + scale) + shift) + cam
                delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
                pred = delta if pred is None else pred + delta
                outputs.append(activate_pose(pred, **self.acts))
        return CameraHeadOutput(pose_enc_list=outputs)
