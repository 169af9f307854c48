"""Image metrics for training losses and evaluation: PSNR, SSIM and LPIPS (AlexNet or VGG16).

All functions take images as float tensors ``[..., C, H, W]`` (any leading dims, typically
``[B, 3, H, W]``) with values in ``[0, data_range]`` and return one value per image (the leading
dims). Everything is plain torch and differentiable with respect to the images.

SSIM border handling. Two forms are in use. The classic definition (Wang et al. 2004; their
MATLAB code filters with ``'valid'``), scikit-image and pytorch-msssim average the SSIM map over
the windows that lie wholly inside the image (**valid**). The 3DGS code (and gsplat's examples)
convolve with zero padding and average over all ``H×W`` positions (**same**): the border windows
then see black pixels that are in neither image, which biases their means and variances. We
default to ``"valid"``: it is the standard definition, and it is what the official StructSplat
code computes in both places it uses SSIM: the training loss calls torchmetrics (which pads by
reflection and then crops the padded border, i.e. valid) and the evaluation calls
``skimage.metrics.structural_similarity`` (valid). ``"same"`` exists to reproduce 3DGS-style
losses.

Covariance normalisation. ``skimage.metrics.structural_similarity`` with its default
``use_sample_covariance=True`` multiplies the (Gaussian-weighted) variances and covariance by
``NP / (NP - 1)`` with ``NP = 11·11``, even with Gaussian weights. The official evaluation calls it
that way, so ``ssim(..., sample_covariance=True)`` reproduces the official SSIM numbers; the
default ``False`` is Wang et al.'s definition (as torchmetrics, pytorch-msssim and 3DGS).

LPIPS (Zhang et al. 2018, version 0.1) is rebuilt here without torchvision or the ``lpips``
package: the backbone layers are plain ``nn.Conv2d``/``nn.ReLU``/``nn.MaxPool2d`` laid out with
torchvision's indices, so its state dict loads as saved. Weights come from local files only:

- backbone: torchvision's ImageNet state dict, keys ``features.N.weight`` / ``features.N.bias``
  (``alexnet-owt-7be5be79.pth`` or ``vgg16-397923af.pth``; ``classifier.*`` keys are ignored);
- linear layers: the ``lpips`` package's ``weights/v0.1/alex.pth`` or ``vgg.pth``, keys
  ``lin0.model.1.weight`` ... ``lin4.model.1.weight``, each ``[1, C, 1, 1]``.

Which net: the official StructSplat evaluation uses ``lpips.LPIPS(net="vgg")`` on inputs in
[0, 1] (``normalize=True``); its training loss uses torchmetrics' LPIPS with the default AlexNet.
So ``LPIPS_EVAL_NET = "vgg"`` and ``LPIPS_TRAIN_NET = "alex"``. Without the files there is no
LPIPS: :func:`load_lpips` returns None and says why once, callers then run with the LPIPS loss
weight at 0 and report LPIPS as unavailable; no number is ever made up.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "LPIPS",
    "LPIPS_EVAL_NET",
    "LPIPS_DIR_ENV",
    "LPIPS_FILES",
    "LPIPS_TRAIN_NET",
    "LpipsUnavailable",
    "gaussian_window",
    "load_lpips",
    "lpips_available",
    "lpips_from_features",
    "lpips_missing_message",
    "lpips_paths",
    "psnr",
    "ssim",
]

LPIPS_EVAL_NET = "vgg"
LPIPS_TRAIN_NET = "alex"
# (torchvision backbone file, lpips linear-layer file) per net, as their projects name them.
LPIPS_FILES: dict[str, tuple[str, str]] = {
    "alex": ("alexnet-owt-7be5be79.pth", "alex.pth"),
    "vgg": ("vgg16-397923af.pth", "vgg.pth"),
}
# lpips v0.1 input scaling, applied to images in [-1, 1]: (x - shift) / scale.
_LPIPS_SHIFT = (-0.030, -0.088, -0.188)
_LPIPS_SCALE = (0.458, 0.448, 0.450)
_NORM_EPS = 1e-10


def _flatten(pred: torch.Tensor, target: torch.Tensor, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    if pred.shape != target.shape:
        raise ValueError(f"{name}: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    if pred.ndim < 3:
        raise ValueError(f"{name}: expected images [..., C, H, W], got shape {tuple(pred.shape)}")
    c, h, w = pred.shape[-3:]
    return pred.reshape(-1, c, h, w), target.reshape(-1, c, h, w)


def psnr(pred: torch.Tensor, target: torch.Tensor, data_range: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio per image, ``10·log10(data_range² / MSE)`` in dB.

    The MSE is the mean over channels and pixels. Identical images give ``inf``. Values are not
    clipped here (the evaluation clips to [0, 1] first, as the official code does).

    Args:
        pred: predicted images [..., C, H, W]
        target: reference images [..., C, H, W]
        data_range: the span of valid values (1.0 for images in [0, 1])

    Returns:
        PSNR [...] (one per image).
    """
    p, t = _flatten(pred, target, "psnr")
    mse = (p - t).pow(2).mean(dim=(1, 2, 3))
    out = 10.0 * torch.log10(data_range**2 / mse)
    return out.reshape(pred.shape[:-3])


def gaussian_window(size: int = 11, sigma: float = 1.5, *, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> torch.Tensor:
    """Normalised 1D Gaussian window; the 2D SSIM window is its outer product with itself.

    Args:
        size: number of taps (odd)
        sigma: standard deviation in pixels
        dtype: output dtype
        device: output device

    Returns:
        Weights summing to 1 [size].
    """
    if size < 1 or size % 2 == 0:
        raise ValueError(f"window size must be a positive odd number, got {size}")
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    return (g / g.sum()).to(dtype=dtype, device=device)


_MATMUL_MAX_SIDE = 1024  # above this the banded matrices cost more than a direct convolution


def _band(n: int, g: torch.Tensor, same: bool) -> torch.Tensor:
    """The 1D filter as a banded matrix [n_out, n]: row i holds the window over input i..i+k−1
    (valid) or i−r..i+r with out-of-range taps dropped (same, i.e. zero padding)."""
    k = g.numel()
    rows = n if same else n - k + 1
    off = torch.arange(n, device=g.device)[None, :] - torch.arange(rows, device=g.device)[:, None]
    if same:
        off = off + k // 2
    inside = (off >= 0) & (off < k)
    return torch.where(inside, g[off.clamp(0, k - 1)], torch.zeros((), dtype=g.dtype, device=g.device))


def _blur(x: torch.Tensor, g: torch.Tensor, same: bool, method: str = "auto") -> torch.Tensor:
    """Separable Gaussian filter of [N, C, H, W]; zero padding keeps the size when ``same``.

    Two equal forms: banded matrix products (fast on CPU and GPU for moderate sizes) and a
    single-channel convolution (for large images, where the matrices grow quadratically).
    """
    n, c, h, w = x.shape
    if method == "auto":
        method = "matmul" if max(h, w) <= _MATMUL_MAX_SIDE else "conv"
    if method == "matmul":
        return _band(h, g, same) @ x @ _band(w, g, same).T
    k = g.numel()
    pad = k // 2 if same else 0
    y = x.reshape(n * c, 1, h, w)
    y = F.conv2d(y, g.view(1, 1, 1, k), padding=(0, pad))
    y = F.conv2d(y, g.view(1, 1, k, 1), padding=(pad, 0))
    return y.reshape(n, c, y.shape[-2], y.shape[-1])


def ssim(pred: torch.Tensor, target: torch.Tensor, *, data_range: float = 1.0, padding: str = "valid",
         window_size: int = 11, sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03,
         sample_covariance: bool = False) -> torch.Tensor:
    """Structural similarity per image with a Gaussian window (Wang et al. 2004).

    Local statistics are Gaussian-weighted (11×11, σ = 1.5); ``C1 = (k1·L)²``, ``C2 = (k2·L)²``
    with ``L = data_range``; the SSIM map is averaged over channels and positions. See the module
    doc for the border (``padding``) and ``sample_covariance`` choices. The local sums are matrix
    products (a convolution above 1024 px), computed in float32, or float64 for float64 inputs. On
    CUDA they follow torch's float32 matmul precision: with TF32 on
    (``set_float32_matmul_precision("high")``) the variances ``E[x²] − μ²`` lose accuracy, so
    pass float64 for evaluation numbers there.

    Args:
        pred: predicted images [..., C, H, W]
        target: reference images [..., C, H, W]
        data_range: the span of valid values (1.0 for images in [0, 1])
        padding: ``"valid"`` (windows inside the image only; default, the standard and the
            official code's form) or ``"same"`` (zero padding, all H×W positions; 3DGS)
        window_size: window side in pixels (odd)
        sigma: window standard deviation in pixels
        k1: luminance constant
        k2: contrast constant
        sample_covariance: scale variances and covariance by ``n/(n-1)``, ``n = window_size²``
            (scikit-image's default, used by the official evaluation)

    Returns:
        SSIM [...] (one per image), 1 for identical images.
    """
    if padding not in ("valid", "same"):
        raise ValueError(f"padding must be 'valid' or 'same', got {padding!r}")
    p, t = _flatten(pred, target, "ssim")
    h, w = p.shape[-2:]
    if padding == "valid" and (h < window_size or w < window_size):
        raise ValueError(f"ssim: images of {h}×{w} are smaller than the {window_size}×{window_size} window")
    dtype = p.dtype if p.dtype in (torch.float32, torch.float64) else torch.float32
    p, t = p.to(dtype), t.to(dtype)
    g = gaussian_window(window_size, sigma, dtype=dtype, device=p.device)
    same = padding == "same"
    n = p.shape[0]
    stats = _blur(torch.cat([p, t, p * p, t * t, p * t]), g, same)
    mu_p, mu_t, e_pp, e_tt, e_pt = stats.split(n)
    cov_norm = window_size**2 / (window_size**2 - 1.0) if sample_covariance else 1.0
    var_p = cov_norm * (e_pp - mu_p * mu_p)
    var_t = cov_norm * (e_tt - mu_t * mu_t)
    cov = cov_norm * (e_pt - mu_p * mu_t)
    c1 = (k1 * data_range) ** 2
    c2 = (k2 * data_range) ** 2
    num = (2.0 * mu_p * mu_t + c1) * (2.0 * cov + c2)
    den = (mu_p * mu_p + mu_t * mu_t + c1) * (var_p + var_t + c2)
    return (num / den).mean(dim=(1, 2, 3)).reshape(pred.shape[:-3])


# --- LPIPS ---------------------------------------------------------------------------------------

# Backbone layouts with torchvision's module indices: ("conv", in, out, kernel, stride, padding),
# ("relu",) or ("pool",) (3×3 stride 2 for AlexNet, 2×2 stride 2 for VGG). LPIPS reads the ReLU
# outputs at the listed indices.
def _alex_layout() -> list[tuple]:
    return [("conv", 3, 64, 11, 4, 2), ("relu",), ("pool", 3, 2),
            ("conv", 64, 192, 5, 1, 2), ("relu",), ("pool", 3, 2),
            ("conv", 192, 384, 3, 1, 1), ("relu",),
            ("conv", 384, 256, 3, 1, 1), ("relu",),
            ("conv", 256, 256, 3, 1, 1), ("relu",)]


def _vgg_layout() -> list[tuple]:
    layout: list[tuple] = []
    cin = 3
    for block, (cout, convs) in enumerate(((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))):
        if block:
            layout.append(("pool", 2, 2))
        for _ in range(convs):
            layout += [("conv", cin, cout, 3, 1, 1), ("relu",)]
            cin = cout
    return layout


_NETS = {
    "alex": (_alex_layout, (1, 4, 7, 9, 11), (64, 192, 384, 256, 256)),
    "vgg": (_vgg_layout, (3, 8, 15, 22, 29), (64, 128, 256, 512, 512)),
}


class LpipsUnavailable(FileNotFoundError):
    """The LPIPS weight files are missing; the message says which and what to do."""


class _Lin(nn.Module):
    """lpips' ``NetLinLayer``: (dropout, 1×1 conv without bias); the dropout slot is an identity here
    so the conv keeps its key ``model.1.weight``."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.model = nn.Sequential(nn.Identity(), nn.Conv2d(channels, 1, 1, bias=False))


def lpips_from_features(feats_a: Sequence[torch.Tensor], feats_b: Sequence[torch.Tensor],
                        weights: Sequence[torch.Tensor]) -> torch.Tensor:
    """The LPIPS head: per layer, unit-normalise features over channels, square the difference,
    weight the channels, average over positions; sum over layers.

    ``d = Σ_l mean_{h,w} Σ_c w_lc (â_lchw − b̂_lchw)²`` with ``â = a / (‖a‖₂ + 1e-10)`` over c.

    Args:
        feats_a: backbone features of the first images, one per layer [B, C_l, H_l, W_l]
        feats_b: backbone features of the second images, one per layer [B, C_l, H_l, W_l]
        weights: channel weights of each layer (the 1×1 conv kernels) [1, C_l, 1, 1] or [C_l]

    Returns:
        Distances [B].
    """
    if not (len(feats_a) == len(feats_b) == len(weights)):
        raise ValueError("lpips_from_features: one feature map pair and one weight per layer")
    total = None
    for fa, fb, wl in zip(feats_a, feats_b, weights, strict=True):
        na = fa / (fa.pow(2).sum(dim=1, keepdim=True).sqrt() + _NORM_EPS)
        nb = fb / (fb.pow(2).sum(dim=1, keepdim=True).sqrt() + _NORM_EPS)
        wl = wl.reshape(1, -1, 1, 1).to(na)
        layer = ((na - nb).pow(2) * wl).sum(dim=1).mean(dim=(1, 2))
        total = layer if total is None else total + layer
    return total


class LPIPS(nn.Module):
    """LPIPS v0.1 with a frozen AlexNet or VGG16 backbone; gradients flow to the images only.

    Build it with :meth:`from_files` (or :func:`load_lpips`); the plain constructor gives random
    weights (for tests and shape checks).

    Args:
        net: ``"alex"`` or ``"vgg"``
    """

    def __init__(self, net: str = LPIPS_EVAL_NET) -> None:
        super().__init__()
        if net not in _NETS:
            raise ValueError(f"LPIPS net must be one of {sorted(_NETS)}, got {net!r}")
        layout_fn, taps, channels = _NETS[net]
        self.net = net
        self.taps = taps
        layers: list[nn.Module] = []
        for spec in layout_fn()[: taps[-1] + 1]:
            if spec[0] == "conv":
                _, cin, cout, k, s, p = spec
                layers.append(nn.Conv2d(cin, cout, k, stride=s, padding=p))
            elif spec[0] == "relu":
                layers.append(nn.ReLU(inplace=False))
            else:
                layers.append(nn.MaxPool2d(kernel_size=spec[1], stride=spec[2]))
        self.features = nn.Sequential(*layers)
        for i, c in enumerate(channels):
            self.add_module(f"lin{i}", _Lin(c))
        self.register_buffer("shift", torch.tensor(_LPIPS_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_LPIPS_SCALE).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True) -> LPIPS:
        """The metric is frozen; it stays in eval mode whatever ``mode`` says."""
        return super().train(False)

    @property
    def lins(self) -> list[_Lin]:
        return [getattr(self, f"lin{i}") for i in range(len(self.taps))]

    def scale_input(self, images: torch.Tensor, normalize: bool = True) -> torch.Tensor:
        """Map images to the backbone's input: ``[0, 1] → [-1, 1]`` (when ``normalize``), then
        ``(x − shift) / scale`` with lpips' constants.

        Args:
            images: RGB images [B, 3, H, W]
            normalize: inputs are in [0, 1] (True) or already in [-1, 1] (False)
        """
        x = 2.0 * images - 1.0 if normalize else images
        return (x - self.shift.to(x)) / self.scale.to(x)

    def features_of(self, images: torch.Tensor, normalize: bool = True) -> list[torch.Tensor]:
        """Backbone ReLU outputs at the five LPIPS layers.

        Args:
            images: RGB images [B, 3, H, W]
            normalize: inputs are in [0, 1] (True) or in [-1, 1] (False)

        Returns:
            Five feature maps [B, C_l, H_l, W_l].
        """
        x = self.scale_input(images, normalize)
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in self.taps:
                out.append(x)
        return out

    def forward(self, pred: torch.Tensor, target: torch.Tensor, *, normalize: bool = True) -> torch.Tensor:
        """LPIPS distance per image pair (0 for identical images).

        Args:
            pred: images [..., 3, H, W]
            target: images [..., 3, H, W]
            normalize: inputs are in [0, 1] (True, as the official evaluation) or in [-1, 1]

        Returns:
            Distances [...].
        """
        p, t = _flatten(pred, target, "lpips")
        if p.shape[1] != 3:
            raise ValueError(f"lpips: expected RGB images, got {p.shape[1]} channels")
        dtype = self.features[0].weight.dtype
        feats = self.features_of(torch.cat([p, t]).to(dtype), normalize)
        n = p.shape[0]
        d = lpips_from_features([f[:n] for f in feats], [f[n:] for f in feats],
                                [lin.model[1].weight for lin in self.lins])
        return d.reshape(pred.shape[:-3])

    @classmethod
    def from_files(cls, backbone_path: str | os.PathLike[str], linear_path: str | os.PathLike[str],
                   net: str | None = None) -> LPIPS:
        """Load LPIPS from a torchvision backbone state dict and an lpips linear-layer file.

        Both are read with ``torch.load(weights_only=True)`` (no code runs). The net is told by
        the backbone's keys when not given.

        Args:
            backbone_path: torchvision ``alexnet``/``vgg16`` state dict (``features.N.*`` keys)
            linear_path: lpips ``alex.pth``/``vgg.pth`` (``linK.model.1.weight`` keys)
            net: ``"alex"`` or ``"vgg"``; inferred when None

        Returns:
            The frozen metric; raises :class:`LpipsUnavailable` for missing files and
            ``ValueError`` for files whose keys or shapes do not fit.
        """
        missing = [p for p in (backbone_path, linear_path) if not Path(p).is_file()]
        if missing:
            raise LpipsUnavailable(lpips_missing_message([backbone_path, linear_path], net or LPIPS_EVAL_NET))
        backbone = _load_state(backbone_path)
        linear = _load_state(linear_path)
        if net is None:
            net = _infer_net(backbone, backbone_path)
        model = cls(net)
        feats = {k[len("features."):]: v for k, v in backbone.items() if k.startswith("features.")}
        _load_part(model.features, feats, backbone_path, "features.")
        lins = {k: v for k, v in linear.items() if k.startswith("lin")}
        for k in linear:
            if not k.startswith("lin"):
                raise ValueError(f"{linear_path}: unexpected key {k!r}; an lpips linear file holds linK.model.1.weight")
        want = {f"lin{i}.model.1.weight" for i in range(len(model.taps))}
        if set(lins) != want:
            raise ValueError(f"{linear_path}: expected keys {sorted(want)}, got {sorted(lins)}")
        for i, lin in enumerate(model.lins):
            _load_part(lin, {"model.1.weight": lins[f"lin{i}.model.1.weight"]}, linear_path, f"lin{i}.")
        return model


def _load_state(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for bad or unsafe files
        raise ValueError(f"{path}: cannot be read as a tensor state dict with weights_only=True ({exc})") from exc
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: not a state dict of tensors")
    return state


def _infer_net(state: dict[str, torch.Tensor], path) -> str:
    w3 = state.get("features.3.weight")
    if w3 is not None and tuple(w3.shape) == (192, 64, 5, 5):
        return "alex"
    w2 = state.get("features.2.weight")
    if w2 is not None and tuple(w2.shape) == (64, 64, 3, 3):
        return "vgg"
    raise ValueError(f"{path}: neither a torchvision AlexNet nor a VGG16 state dict (features.* keys)")


def _load_part(module: nn.Module, state: dict[str, torch.Tensor], path, prefix: str) -> None:
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    if missing:
        raise ValueError(f"{path}: lacks {prefix}{missing[0]}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""))
    for k, v in own.items():
        if tuple(state[k].shape) != tuple(v.shape):
            raise ValueError(f"{path}: {prefix}{k} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}")
    module.load_state_dict({k: state[k].to(torch.float32) for k in own}, strict=True)


def lpips_missing_message(paths: Sequence[str | os.PathLike[str] | None], net: str = LPIPS_EVAL_NET) -> str:
    """What is missing for LPIPS and what follows, in one message.

    Args:
        paths: the backbone and linear-layer files that were looked for (None: not configured)
        net: the LPIPS net
    """
    backbone, linear = LPIPS_FILES.get(net, ("?", "?"))
    absent = [str(p) for p in paths if p is None or not Path(p).is_file()]
    return (f"LPIPS ({net}) is unavailable: missing {', '.join(absent) or 'weight files'}. It needs the "
            f"torchvision {net} ImageNet state dict ({backbone}) and the lpips v0.1 linear layers "
            f"({linear}) as local files. Without them the LPIPS loss weight is 0 and LPIPS is reported "
            "as unavailable (no value).")


def lpips_available(paths: Sequence[str | os.PathLike[str] | None]) -> bool:
    """Whether every LPIPS weight file exists (backbone and linear layers).

    Args:
        paths: the backbone and linear-layer files [2]
    """
    return len(paths) > 0 and all(p is not None and Path(p).is_file() for p in paths)


LPIPS_DIR_ENV = "STRUCTSPLAT_LPIPS_DIR"


def lpips_paths(net: str = LPIPS_EVAL_NET, folder: str | os.PathLike[str] | None = None) -> tuple[Path, Path]:
    """Where the two LPIPS files of ``net`` are expected (they may not exist; nothing is fetched).

    The folder is, in order: ``folder``, the ``STRUCTSPLAT_LPIPS_DIR`` environment variable, or
    torch's hub checkpoint folder (``$TORCH_HOME/hub/checkpoints``, where torchvision caches its
    backbones). File names are those of :data:`LPIPS_FILES`.

    Args:
        net: ``"alex"`` or ``"vgg"``
        folder: folder holding both files

    Returns:
        (backbone path, linear-layer path).
    """
    if net not in LPIPS_FILES:
        raise ValueError(f"LPIPS net must be one of {sorted(LPIPS_FILES)}, got {net!r}")
    if folder is None:
        folder = os.environ.get(LPIPS_DIR_ENV) or Path(torch.hub.get_dir()) / "checkpoints"
    backbone, linear = LPIPS_FILES[net]
    return Path(folder) / backbone, Path(folder) / linear


_WARNED: set[str] = set()


def load_lpips(backbone_path: str | os.PathLike[str] | None, linear_path: str | os.PathLike[str] | None,
               net: str | None = None) -> LPIPS | None:
    """LPIPS from local files, or None (with a one-time warning saying why) when they are absent.

    Args:
        backbone_path: torchvision backbone state dict, or None
        linear_path: lpips linear-layer file, or None
        net: ``"alex"`` or ``"vgg"``; inferred from the backbone when None

    Returns:
        The metric, or None when a file is missing (callers then use an LPIPS weight of 0).
    """
    if not lpips_available([backbone_path, linear_path]):
        msg = lpips_missing_message([backbone_path, linear_path], net or LPIPS_EVAL_NET)
        if msg not in _WARNED:
            _WARNED.add(msg)
            warnings.warn(msg, stacklevel=2)
        return None
    return LPIPS.from_files(backbone_path, linear_path, net)  # type: ignore[arg-type]

