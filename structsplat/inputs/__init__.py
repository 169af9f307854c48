"""The first stage: from what the user names (a folder, a glob, a list, a video) to the model's images.

``frames`` finds and decodes the inputs, ``video`` reads video frames exactly, ``selection`` chooses
which frames to keep (uniform, sharp, spread), ``preprocess`` resizes them to the model's size.
It may import :mod:`structsplat.types`, :mod:`structsplat.errors`, :mod:`structsplat.runtime`,
:mod:`structsplat.geometry` and :mod:`structsplat.formats`.
"""
