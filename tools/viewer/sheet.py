"""Pictures for the docs: images side by side under captions, stored in 256 colours.

Used by tools/viewer/compare.py and tools/refine_pictures.py.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw


def labelled(images: list[tuple[str, np.ndarray]]) -> Image.Image:
    """The images side by side, each with a caption above."""
    h = max(a.shape[0] for _, a in images)
    w = sum(a.shape[1] for _, a in images) + 8 * (len(images) - 1)
    sheet = Image.new("RGB", (w, h + 18), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    x = 0
    for caption, a in images:
        sheet.paste(Image.fromarray(a), (x, 18))
        draw.text((x + 2, 3), caption, fill=(0, 0, 0))
        x += a.shape[1] + 8
    return sheet


def small(image: Image.Image) -> Image.Image:
    """A picture for the docs: 256 colours (measurements use the full screenshots)."""
    return image.quantize(colors=256)
