"""Deprecated alias of :mod:`structsplat.models.compat`; removed in the next release."""

import warnings

from structsplat.models.compat import (  # noqa: F401
    Tolerance,
    check_fixture,
    check_fixture_with_bounds,
    main,
    structsplat_config_from_fixture,
    structsplat_outputs,
)

warnings.warn("structsplat.compat is deprecated: import structsplat.models.compat instead (removed in the next release)",
              DeprecationWarning, stacklevel=2)
