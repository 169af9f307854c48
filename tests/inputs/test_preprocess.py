"""Preprocessing: resize to the model size, portrait sets transposed, records map outputs back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from structsplat.inputs.frames import gather_frames, load_frames
from structsplat.inputs.preprocess import MODEL_SIZE, preprocess_images, resize_image

FOX = Path(__file__).resolve().parents[2] / "examples" / "fox"


def test_landscape_resize_shapes_and_antialiasing():
    checker = (np.indices((600, 1040)).sum(0) % 2).astype(np.float32)  # 1-pixel checkerboard
    image = np.repeat(checker[..., None], 3, axis=2)
    small = np.full((100, 150, 3), 0.25, np.float32)
    out = preprocess_images([image, small, (small * 255).astype(np.uint8)])
    assert out.images.shape == (3, 3, *MODEL_SIZE) and out.images.dtype == torch.float32
    assert out.original_sizes == [(600, 1040), (100, 150), (100, 150)]
    assert out.transposed is False
    # INTER_AREA averages the checkerboard to grey instead of aliasing it.
    assert out.images[0].std() < 0.1 and out.images[0].mean() == pytest.approx(0.5, abs=0.02)
    np.testing.assert_allclose(out.images[1].numpy(), 0.25, atol=1e-5)  # upscaled constant stays constant
    np.testing.assert_allclose(out.images[2].numpy(), out.images[1].numpy(), atol=1 / 255)
    assert 0.0 <= float(out.images.min()) and float(out.images.max()) <= 1.0


def test_portrait_set_is_transposed_and_restorable():
    h, w = 640, 360
    image = np.zeros((h, w, 3), np.float32)
    image[:50, :30] = 1.0  # bright top-left corner
    image[:, :, 2] = np.linspace(0, 1, h)[:, None]  # blue grows downwards
    out = preprocess_images([image, image])
    assert out.transposed and out.images.shape == (2, 3, *MODEL_SIZE)
    model = out.images[0].permute(1, 2, 0).numpy()
    assert model[:, -20:, 2].mean() > model[:, :20, 2].mean() + 0.5  # original y runs along model x
    back = out.restore_image(0, model)
    assert back.shape == (h, w, 3)
    assert np.abs(back - image).mean() < 0.02
    depth = out.restore_image(1, np.arange(MODEL_SIZE[0] * MODEL_SIZE[1], dtype=np.float32).reshape(MODEL_SIZE),
                              resize=False)
    assert depth.shape == MODEL_SIZE[::-1]


def test_original_intrinsics_round_trip():
    out = preprocess_images([np.zeros((640, 360, 3), np.float32)])
    # A camera of the transposed, resized view: fx along the model's x (the original y).
    k_model = torch.tensor([[[500.0, 0.0, 259.0], [0.0, 400.0, 147.0], [0.0, 0.0, 1.0]]])
    k = out.original_intrinsics(k_model)[0]
    np.testing.assert_allclose(k[0].numpy(), [400 * 360 / 294, 0, 147 * 360 / 294], rtol=1e-6)
    np.testing.assert_allclose(k[1].numpy(), [0, 500 * 640 / 518, 259 * 640 / 518], rtol=1e-6)
    np.testing.assert_allclose(k[2].numpy(), [0, 0, 1])
    land = preprocess_images([np.zeros((147, 259, 3), np.float32)])
    np.testing.assert_allclose(land.original_intrinsics(k_model)[0, 0].numpy(), [250, 0, 129.5])


def test_mixed_orientation_follows_the_majority_and_real_fox():
    frames = gather_frames(FOX)[:3]
    views = load_frames(frames) + [np.zeros((100, 200, 3), np.float32)]
    out = preprocess_images(views)
    assert out.transposed and out.notes and "1 landscape" in out.notes[0]
    assert out.original_sizes[:3] == [(640, 360)] * 3
    assert out.as_dict()["transposed"] is True
    upright = preprocess_images(views, transpose_portrait=False)
    assert not upright.transposed and upright.images.shape == (4, 3, *MODEL_SIZE)


def test_mixed_axis_resize_and_bad_sizes():
    image = np.random.default_rng(0).random((50, 1000, 3), dtype=np.float32)
    out = resize_image(image, (294, 518))
    assert out.shape == (294, 518, 3) and 0.0 <= out.min() and out.max() <= 1.0
    with pytest.raises(ValueError, match="multiples of 14"):
        preprocess_images([image], size=(300, 518))
    with pytest.raises(ValueError, match="no views"):
        preprocess_images([])
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        preprocess_images([np.zeros((10, 10), np.float32)])


def test_tensor_and_integer_inputs():
    rng = np.random.default_rng(1)
    image = rng.random((120, 200, 3), dtype=np.float32)
    ref = preprocess_images([image]).images
    chw = preprocess_images([torch.from_numpy(image).permute(2, 0, 1)]).images
    hwc = preprocess_images([torch.from_numpy(image)]).images
    torch.testing.assert_close(chw, ref)
    torch.testing.assert_close(hwc, ref)
    as16 = preprocess_images([np.rint(image * 65535).astype(np.uint16)]).images
    torch.testing.assert_close(as16, ref, atol=1e-4, rtol=0)
    too_bright = preprocess_images([image * 3.0]).images
    assert float(too_bright.max()) <= 1.0  # inputs are clipped to [0, 1]


def test_resize_matches_opencv_and_clips_upscaling():
    import cv2

    rng = np.random.default_rng(2)
    big = rng.random((700, 1100, 3), dtype=np.float32)
    np.testing.assert_array_equal(resize_image(big, MODEL_SIZE),
                                  cv2.resize(big, MODEL_SIZE[::-1], interpolation=cv2.INTER_AREA))
    edge = np.zeros((20, 30, 3), np.float32)
    edge[:, 15:] = 1.0  # a hard edge makes bicubic ring past [0, 1]
    raw = cv2.resize(edge, MODEL_SIZE[::-1], interpolation=cv2.INTER_CUBIC)
    assert raw.max() > 1.0 and raw.min() < 0.0
    up = resize_image(edge, MODEL_SIZE)
    assert up.min() == 0.0 and up.max() == 1.0
    np.testing.assert_array_equal(up, np.clip(raw, 0.0, 1.0))
    same = resize_image(edge, (20, 30))
    np.testing.assert_array_equal(same, edge)
    assert same is not edge


def test_landscape_restore_and_custom_size():
    rng = np.random.default_rng(3)
    image = cv2_blur(rng.random((147, 259, 3), dtype=np.float32))
    out = preprocess_images([image], size=(28, 42))
    assert out.images.shape == (1, 3, 28, 42) and not out.transposed
    back = out.restore_image(0, out.images[0].permute(1, 2, 0))
    assert back.shape == image.shape
    assert np.abs(back - image).mean() < 0.05
    odd = preprocess_images([image], size=(30, 50), multiple=1)
    assert odd.images.shape == (1, 3, 30, 50)
    assert odd.as_dict() == {"model_size": [30, 50], "transposed": False, "original_sizes": [[147, 259]],
                             "notes": []}


def cv2_blur(image: np.ndarray) -> np.ndarray:
    """A smooth image (so that down- and up-sampling loses little)."""
    import cv2

    return cv2.GaussianBlur(image, (0, 0), 6.0)
