"""The C reference loop (`pz_ref_loop`): only the absolute-deadline waits of the real-time
loop, with its timer slack and spin, for `piezod bench loop` to set the daemon's loop beside."""

from __future__ import annotations

import numpy as np

from piezod._core import ffi, lib
from piezod.core.model import CoreError

__all__ = ["reference_loop"]


def reference_loop(period_ns: int, spin_ns: int, late_ns: np.ndarray, rt_priority: int = 0
                   ) -> int:
    """Wait for len(late_ns) deadlines `period_ns` apart on the calling thread (SCHED_FIFO at
    `rt_priority` if > 0), writing each wake-up's lateness past its deadline (ns, >= 0) into
    `late_ns`, a writeable C-contiguous int64 array.  Returns the PZ_RT_* bits in force
    (`piezod.core.rtloop.rt_settings` names them).  The GIL is released during the waits."""
    if not (isinstance(late_ns, np.ndarray) and late_ns.dtype == np.int64 and late_ns.ndim == 1
            and late_ns.flags.c_contiguous and late_ns.flags.writeable):
        raise ValueError("late_ns must be a writeable C-contiguous 1-d int64 array")
    st = lib.pz_ref_loop(int(period_ns), int(spin_ns), len(late_ns),
                         ffi.cast("long long *", ffi.from_buffer(late_ns)), int(rt_priority))
    if st < 0:
        raise CoreError(f"pz_ref_loop: C core returned status {st} (period {period_ns} ns, "
                        f"spin {spin_ns} ns: the spin must be >= 0 and shorter than the period)")
    return st
