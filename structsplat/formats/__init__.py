"""File formats, read and written: PLY, SPZ, SOG, COLMAP text, nerfstudio transforms.json, cameras.json,
depth maps, and the parallel gzip that SPZ uses.

Each module turns :class:`structsplat.types.Gaussians` or :class:`structsplat.types.Cameras` into bytes
and back, and knows nothing of the pipeline. It may import :mod:`structsplat.types`,
:mod:`structsplat.errors`, :mod:`structsplat.runtime` and :mod:`structsplat.geometry`.
"""
