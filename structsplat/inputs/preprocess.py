"""Model inputs: resize (never crop) views to the model size, portrait sets transposed to landscape.

The official model takes H×W = 294×518 (both multiples of 14). Each view is resized on its own,
so mixed sizes are fine; the aspect ratio is not kept (as upstream). Downscaling uses
``cv2.INTER_AREA`` (antialiased), upscaling ``cv2.INTER_CUBIC`` (clipped to [0, 1]); a view that
shrinks along one axis and grows along the other is resized one axis at a time.

Portrait views (H > W) are transposed (rows ↔ columns) to landscape before resizing. The choice is
made once for the whole set, by majority, so every view of a set is treated alike: a transpose is
a mirror image, and mixing mirrored and unmirrored views would give inconsistent geometry. The
record (``Preprocessed``) keeps the original sizes and the flag, and maps model-space outputs back:
``restore_image`` for images and depth maps, ``original_intrinsics`` for K. A model run on
transposed views reconstructs the mirrored scene (x and y swapped); swap x and y of world points
and of camera axes (``R → P R P``, ``t → P t`` with ``P`` the x↔y swap) to undo it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

__all__ = ["MODEL_SIZE", "Preprocessed", "preprocess_images", "resize_image"]

MODEL_SIZE = (294, 518)  # (height, width) of the official model's inputs


def _as_float_image(image, index: int) -> np.ndarray:
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu()
        if image.ndim == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
            image = image.permute(1, 2, 0)  # [3, H, W] -> [H, W, 3]
        image = image.numpy()
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"view {index}: expected an RGB image [H, W, 3], got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    return np.clip(arr.astype(np.float32), 0.0, 1.0)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize with antialiasing when shrinking (INTER_AREA) and bicubic when enlarging.

    Args:
        image: float image [H, W, C] or [H, W]
        size: output (height, width)

    Returns:
        The resized image [size[0], size[1], C] (same dtype; float results of bicubic clipped to [0, 1]).
    """
    h, w = image.shape[:2]
    out_h, out_w = int(size[0]), int(size[1])
    if (h, w) == (out_h, out_w):
        return image.copy()

    def one(img: np.ndarray, hh: int, ww: int) -> np.ndarray:
        shrink = hh <= img.shape[0] and ww <= img.shape[1]
        res = cv2.resize(img, (ww, hh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
        if not shrink and np.issubdtype(res.dtype, np.floating):
            res = np.clip(res, 0.0, 1.0)
        return res

    if (out_h <= h) == (out_w <= w):
        return one(image, out_h, out_w)
    return one(one(image, out_h, w), out_h, out_w)  # one axis at a time


@dataclass
class Preprocessed:
    """Model-ready views and what is needed to map outputs back to the input images.

    Args:
        images: RGB in [0, 1], float32 [S, 3, H, W]
        original_sizes: (height, width) of each input view as given [S]
        transposed: whether the views were transposed to landscape (one flag for the whole set)
        size: model (height, width)
    """

    images: torch.Tensor
    original_sizes: list[tuple[int, int]]
    transposed: bool
    size: tuple[int, int] = MODEL_SIZE
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def restore_image(self, index: int, array: np.ndarray | torch.Tensor, *, resize: bool = True) -> np.ndarray:
        """Map a model-space image or depth map back to view ``index``'s orientation (and size).

        Args:
            index: which view
            array: model-space map [H, W] or [H, W, C]
            resize: also resize to the original size (INTER_AREA / bicubic; use False for depth
                maps you will resample yourself)

        Returns:
            The map in the original orientation [H0, W0(, C)] (or transposed only, when not resized).
        """
        if isinstance(array, torch.Tensor):
            array = array.detach().cpu().numpy()
        arr = np.asarray(array)
        if self.transposed:
            arr = np.ascontiguousarray(arr.swapaxes(0, 1))
        if resize:
            arr = resize_image(arr, self.original_sizes[index])
        return arr

    def original_intrinsics(self, intrinsics: torch.Tensor) -> torch.Tensor:
        """Pixel intrinsics of the model views expressed for the original images.

        Scales fx, cx by W0 / W and fy, cy by H0 / H (pixel-corner convention, as the resize); for
        a transposed set the roles of x and y are swapped first.

        Args:
            intrinsics: model-space K [S, 3, 3]

        Returns:
            K for each original image [S, 3, 3].
        """
        k = intrinsics.clone()
        if self.transposed:  # the model's x axis is the original y axis
            k = k[:, [1, 0, 2]][:, :, [1, 0, 2]]
        h, w = self.size
        if self.transposed:
            h, w = w, h  # model size in the original orientation
        for s, (h0, w0) in enumerate(self.original_sizes):
            k[s, 0, :] *= w0 / w
            k[s, 1, :] *= h0 / h
        k[:, 2, :] = intrinsics.new_tensor([0.0, 0.0, 1.0])
        return k

    def as_dict(self) -> dict:
        """JSON-ready record (for report.json)."""
        return {"model_size": list(self.size), "transposed": self.transposed,
                "original_sizes": [list(s) for s in self.original_sizes], "notes": list(self.notes)}


def preprocess_images(
    images: Sequence[np.ndarray | torch.Tensor],
    size: tuple[int, int] = MODEL_SIZE,
    *,
    transpose_portrait: bool = True,
    multiple: int = 14,
) -> Preprocessed:
    """Resize views to the model size; transpose a mostly-portrait set to landscape first.

    Args:
        images: RGB views, float in [0, 1] or uint8/uint16, [H, W, 3] each (sizes may differ) [S]
        size: model (height, width); both must be multiples of ``multiple``
        transpose_portrait: transpose the set when most views are portrait (H > W)
        multiple: required divisor of both model sides (the patch size, 14)

    Returns:
        ``Preprocessed`` with ``images`` float32 [S, 3, size[0], size[1]].
    """
    if len(images) == 0:
        raise ValueError("no views to preprocess")
    out_h, out_w = int(size[0]), int(size[1])
    if out_h % multiple or out_w % multiple or out_h <= 0 or out_w <= 0:
        raise ValueError(f"model size {out_h}x{out_w} must be positive multiples of {multiple}")
    views = [_as_float_image(im, i) for i, im in enumerate(images)]
    sizes = [(int(v.shape[0]), int(v.shape[1])) for v in views]
    portrait = sum(h > w for h, w in sizes)
    transposed = transpose_portrait and portrait * 2 > len(views)
    notes = []
    if transposed and portrait < len(views):
        notes.append(f"{len(views) - portrait} landscape views transposed with the {portrait} portrait ones")
    elif not transposed and 0 < portrait:
        notes.append(f"{portrait} portrait views kept upright (most views are landscape)")
    batch = np.empty((len(views), 3, out_h, out_w), dtype=np.float32)
    for s, view in enumerate(views):
        if transposed:
            view = view.swapaxes(0, 1)
        batch[s] = resize_image(np.ascontiguousarray(view), (out_h, out_w)).transpose(2, 0, 1)
    return Preprocessed(images=torch.from_numpy(batch), original_sizes=sizes, transposed=transposed,
                        size=(out_h, out_w), notes=notes)
