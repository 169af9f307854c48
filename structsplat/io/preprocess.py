"""Deprecated alias of :mod:`structsplat.inputs.preprocess`; removed in the next release."""

import warnings

from structsplat.inputs.preprocess import MODEL_SIZE, Preprocessed, preprocess_images, resize_image  # noqa: F401

warnings.warn("structsplat.io.preprocess is deprecated: import structsplat.inputs.preprocess instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
