"""The real-time loop's settings as plain data: what piezod.core.rtloop.RtLoop runs with and
where the configuration schema takes its defaults from (no core needed to read them)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["LoopConfig"]


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings.  These defaults are the configuration's too (its schema takes them
    from here), so they are written once."""

    rate: float = 1000.0            # Hz
    overrun_limit: int = 50         # consecutive late ticks that fault
    sensor_min: float = -5e-6       # plausible sensor range, m (readings outside it fault)
    sensor_max: float = 45e-6       # m
    safe_u: float = 0.0             # V
    ramp_rate: float = 300.0        # V/s towards the safe voltage
    ring_seconds: float = 10.0      # telemetry ring length, s
    rt_priority: int = 0            # SCHED_FIFO priority, 0 = do not ask
    rt_mlock: bool = False
    rt_cpu: int = -1
    spin: float = 0.0               # busy-wait before each deadline, s (0 = sleep to it)
    keep_awake: bool = False        # keep rt_cpu from going idle (piezod.core.awake)
