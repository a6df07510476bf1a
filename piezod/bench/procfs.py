"""What the load benchmark reads of the machine: one CPU's interrupt counts, and the memory
settings that move its figures (Linux /proc and /sys; empty or None elsewhere)."""

from __future__ import annotations

from typing import Any

__all__ = ["cpu_interrupts", "memory_settings"]

# /proc/interrupts rows counted per CPU by the load benchmark: the local timer, rescheduling
# and function-call IPIs, TLB shootdowns, and the sum of the device interrupts
_INTERRUPT_ROWS = {"LOC:": "timer", "RES:": "reschedule", "CAL:": "function_call", "TLB:": "tlb"}


def cpu_interrupts(cpu: int) -> dict[str, int]:
    """Interrupts taken so far by `cpu` (Linux /proc/interrupts), by kind; {} for no such
    CPU or where the file cannot be read."""
    out = dict.fromkeys(list(_INTERRUPT_ROWS.values()) + ["devices"], 0)
    try:
        with open("/proc/interrupts") as f:
            ncpu = len(f.readline().split())
            if not 0 <= cpu < ncpu:
                return {}
            for line in f:
                fields = line.split()
                if len(fields) <= ncpu:
                    continue
                try:
                    n = int(fields[1 + cpu])
                except ValueError:
                    continue
                if fields[0] in _INTERRUPT_ROWS:
                    out[_INTERRUPT_ROWS[fields[0]]] += n
                elif fields[0].rstrip(":").isdigit():
                    out["devices"] += n
    except OSError:
        return {}
    return out


def memory_settings() -> dict[str, Any]:
    """The machine's memory settings that moved the load benchmark's figures here: free page
    reporting (a virtual machine handing its free memory back to the host, in blocks of
    2^order pages; None where no device reports) and transparent huge pages."""
    out: dict[str, Any] = {"free_page_reporting_order": None, "transparent_hugepage": None}
    try:
        with open("/proc/interrupts") as f:
            reporting = any("reporting_vq" in line for line in f)
        if reporting:
            with open("/sys/module/page_reporting/parameters/page_reporting_order") as f:
                out["free_page_reporting_order"] = int(f.read())
    except (OSError, ValueError):
        pass
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as f:
            thp = f.read()
        out["transparent_hugepage"] = thp[thp.index("[") + 1:thp.index("]")]
    except (OSError, ValueError):
        pass
    return out
