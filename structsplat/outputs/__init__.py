"""The last stage: what a reconstruction leaves behind and how it is looked at.

``reconstruction`` (the :class:`Reconstruction`: its folder saved atomically and read back), ``folder``
(the output folder's helpers: versions, weights record, clean-up), ``exports`` (PLY, SPZ,
SOG by ``--export``), ``preview``, ``flythrough`` and ``video`` (H.264 encoding), ``rerender`` (new
views of a saved scene), ``rerun``, ``viewer`` (with ``viewer_assets/``) and ``serve``.
It may import every stage below it (runtime, geometry, formats, inputs, render, models, weights,
cameras, refine), never :mod:`structsplat.pipeline` or :mod:`structsplat.batch`.
"""
