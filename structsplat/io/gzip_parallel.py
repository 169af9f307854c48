"""Deprecated alias of :mod:`structsplat.formats.gzip_parallel`; removed in the next release."""

import warnings

from structsplat.formats.gzip_parallel import gzip_parallel, worker_threads  # noqa: F401

warnings.warn("structsplat.io.gzip_parallel is deprecated: import structsplat.formats.gzip_parallel instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
