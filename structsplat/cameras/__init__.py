"""Camera sources of a reconstruction: structure-from-motion over the input's frames, cameras given in
a file, or the network's own; and what each view's depth is fitted to.

Modules, in the order a reconstruction uses them:

- :mod:`structsplat.cameras.choice`: which source a reconstruction uses (``--cameras``), and why;
- :mod:`structsplat.cameras.prepare`: the input stage: the frames SfM sees, SfM (cached per process),
  the model's views chosen and decoded, before the model loads;
- :mod:`structsplat.cameras.sfm`: COLMAP's incremental SfM through pycolmap over every frame the input
  offers (up to a budget), with a two-view path where the mapper returns no model;
- :mod:`structsplat.cameras.known` and :mod:`structsplat.cameras.triangulate`: cameras read from a
  nerfstudio ``transforms.json``, a COLMAP model or our ``cameras.json``, matched to the input images by
  file name, and points triangulated with them;
- :mod:`structsplat.cameras.views`: the model's views chosen among the registered frames by overlap;
- :mod:`structsplat.cameras.depth_fit`: each view's network depth corrected to the SfM points it sees;
- :mod:`structsplat.cameras.place`: the prediction's cameras, depths and Gaussians moved onto SfM's;
- :mod:`structsplat.cameras.register`: one more image (an evaluation target) registered against an
  SfM result it took no part in;
- :mod:`structsplat.cameras.agreement`: how well overlapping views' depths agree.

OpenCV is imported here, before any module imports pycolmap: with pycolmap loaded first, OpenCV's
PNG writer aborts with a double free (pycolmap 4.2.1's wheel and opencv-python-headless 4.x share
libpng symbols). A program that imports pycolmap itself should import cv2 (or structsplat) first.

This package may import :mod:`structsplat.geometry`, :mod:`structsplat.formats`, :mod:`structsplat.inputs`,
:mod:`structsplat.types` and
:mod:`structsplat.data.scenes` (image sizes from headers);
it never imports the pipeline.
"""

import cv2  # noqa: F401  (before pycolmap, see above)
