"""Deprecated alias of :mod:`structsplat.formats.spz`; removed in the next release."""

import warnings

from structsplat.formats.spz import (  # noqa: F401
    COLOR_SCALE,
    FLAG_ANTIALIASED,
    MAX_FRACTIONAL_BITS,
    SPZ_MAGIC,
    SPZ_VERSION,
    SpzFormatError,
    SpzHeader,
    block_strategies,
    decode_spz,
    encode_spz,
    fractional_bits_for,
    gunzip_spz,
    gzip_parallel,
    read_spz,
    read_spz_header,
    write_spz,
)

warnings.warn("structsplat.io.spz is deprecated: import structsplat.formats.spz instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
