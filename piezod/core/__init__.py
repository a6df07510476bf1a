"""The C core's boundary: the only package that imports the compiled `piezod._core`.

`piezod.core.model` wraps the plant, the controller and the batch runners (offline use);
`piezod.core.rtloop` owns the real-time loop thread; `piezod.core.realtime` holds the process
settings that loop needs.  Everything else talks to the core through these modules.
"""

from piezod.core.model import *  # noqa: F401,F403
from piezod.core.model import __all__  # noqa: F401
from piezod.core.batch import *  # noqa: F401,F403,E402
from piezod.core import batch as _batch  # noqa: E402

__all__ = [*__all__, *_batch.__all__]
