"""piezod for bluesky (`pip install 'piezod[bluesky]'`): ophyd-async devices of piezod axes.

- `PiezodAxis(runtime_dir=...)`: one daemon's axis; Movable (a move completes on the daemon's
  on-target event and fails if stopped or faulted), Readable (position hinted, setpoint,
  error, voltage; configuration: controller kind and gains, rate, backend), Locatable,
  Stoppable.
- `PiezodFlyer(axes)`: sampled trajectories on one or several axes flown from one start
  instant; their per-tick rows collected as an event page.

Nothing else in piezod imports this package (ophyd-async and bluesky stay optional).
"""

from __future__ import annotations

try:
    import bluesky  # noqa: F401
    import ophyd_async  # noqa: F401
except ImportError as exc:          # pragma: no cover - the message is the point
    raise ImportError(f"piezod.bluesky needs the bluesky extra: pip install 'piezod[bluesky]' "
                      f"({exc})") from exc

from piezod.bluesky.axis import AxisFault, MoveStopped, PiezodAxis
from piezod.bluesky.flyer import FlyError, PiezodFlyer

__all__ = ["PiezodAxis", "PiezodFlyer", "AxisFault", "MoveStopped", "FlyError"]
