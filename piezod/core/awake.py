"""Keep one CPU from going idle between the loop's ticks: `python -m piezod.core.awake CPU`.

A CPU with nothing to run halts.  On a virtual machine the loop's wake-up is then the
host's to deliver, which can be milliseconds late (README, "Real-time settings": how
`piezod bench loop --load` measures it); on bare metal a halted core wakes from a sleep
state.  This helper is a process of its own (its own
memory map, so the daemon's TLB shootdowns do not reach it) pinned to the CPU at SCHED_IDLE:
it runs only when nothing else there wants to, and the loop's thread (or any other task)
takes the CPU from it at once.  It spins in plain bytecode, without the `pause`
instruction: a hypervisor with pause-loop exiting takes a run of those as a spinlock's wait
and may deschedule the virtual CPU, the opposite of what this is for.
It prints "ready" once pinned (or "refused: why", exit 1) and exits when its parent does.
"""

from __future__ import annotations

import os
import sys


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    try:
        cpu = int(args[0])
    except (IndexError, ValueError):
        print("refused: usage: python -m piezod.core.awake CPU", flush=True)
        return 2
    parent = os.getppid()
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (OSError, ValueError) as exc:
        print(f"refused: CPU {cpu}: {exc}", flush=True)
        return 1
    print("ready", flush=True)
    while os.getppid() == parent:      # a parent that ends, however, leaves this an orphan
        for _ in range(100_000):       # a few milliseconds of bytecode between the checks
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
