"""Benchmarks that print figures (no pass/fail): `piezod bench core|loop|telemetry|apt|identify`.

`core` times the C core offline, `loop` the real-time loop in this process, `load` the daemon
under client load, `telemetry` the completeness of its telemetry; `procfs` reads what the
machine did meanwhile.  `apt` and `identify` are imported on their own (`piezod.bench.apt`).
"""

from piezod.bench.core import bench_core
from piezod.bench.load import bench_loop_load
from piezod.bench.loop import bench_loop
from piezod.bench.procfs import cpu_interrupts, memory_settings
from piezod.bench.telemetry import bench_telemetry

__all__ = ["bench_core", "bench_loop", "bench_loop_load", "bench_telemetry", "cpu_interrupts",
           "memory_settings"]
