"""Deprecated alias of :mod:`structsplat.runtime.atomic`; removed in the next release."""

import warnings

from structsplat.runtime.atomic import (  # noqa: F401
    atomic_path,
    atomic_write,
    final_name,
    is_temp_name,
    remove_stale_temps,
    replace_folder,
    temp_name_for,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)

warnings.warn("structsplat.io.atomic is deprecated: import structsplat.runtime.atomic instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
