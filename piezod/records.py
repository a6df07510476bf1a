"""The loop's per-tick record, as clients and files see it: its columns with their units, and
how the `flags` column packs the controller's flags, the loop's state and its fault.

The C core writes these (csrc/piezod_core.h, PZ_REC_*); this module is what a client reads
without loading the core, and piezod.core.rtloop checks it against the header at import.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RECORD_FIELDS", "FIELD_NAMES", "FIELD_UNITS", "FLAG_MASK", "STATE_SHIFT",
           "STATE_MASK", "FAULT_SHIFT", "FAULT_MASK", "STATE_NAMES", "FLAG_ON_TARGET",
           "unpack_flags", "on_target"]

# (name, unit) of each column, in order; the C names are PZ_REC_<NAME upper> (x_d: XD)
RECORD_FIELDS = (("t", "s"), ("x", "m"), ("x_d", "m"), ("e", "m"), ("s", "m/s"), ("u", "V"),
                 ("h", "m"), ("p_est", "N"), ("late", "s"), ("compute", "s"), ("flags", "1"),
                 ("traj", "1"), ("age", "s"))
FIELD_NAMES = tuple(n for n, _ in RECORD_FIELDS)
FIELD_UNITS = tuple(u for _, u in RECORD_FIELDS)

FLAG_MASK = 255          # controller flags: saturated high 1, low 2, slew-limited 4; the
                         # loop's: envelope cut 8, on target 16
FLAG_ON_TARGET = 16      # closed loop holding, |e| within the tolerance for the settle time
STATE_SHIFT, STATE_MASK = 8, 15
FAULT_SHIFT, FAULT_MASK = 12, 15
# the loop's states by their code (PZ_STATE_*)
STATE_NAMES = ("idle", "running", "fault", "shutdown", "done")


def unpack_flags(flags: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `flags` column as (controller flags, state code, fault code), integer arrays."""
    f = np.asarray(flags).astype(np.int64)
    return f & FLAG_MASK, (f >> STATE_SHIFT) & STATE_MASK, (f >> FAULT_SHIFT) & FAULT_MASK


def on_target(flags: np.ndarray | float) -> np.ndarray:
    """Whether each row of the `flags` column says the axis is on target (FLAG_ON_TARGET)."""
    return (np.asarray(flags).astype(np.int64) & FLAG_ON_TARGET) != 0
