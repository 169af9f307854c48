"""Many inputs, one model: the local batch (``local``) and the Ray driver (``ray_driver``) with its
worker actors (``ray_worker``), their placement (``dispatch``) and the scene folders' transfer
(``transfer``).

It may import :mod:`structsplat.pipeline` and everything below it. The local batch's public names are
re-exported here, since ``structsplat.batch`` was that module before it became this package.
"""

from structsplat.batch.local import (  # noqa: F401
    BatchItem,
    expand_inputs,
    output_names,
    plan_batch,
    remove_stale_partials,
    run_batch,
)
