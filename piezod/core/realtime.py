"""The process settings the real-time loop's thread needs beside its own (which the C core
asks for): keeping the rest of the process off the loop's CPU, keeping that CPU awake
(piezod.core.awake), and stopping numpy's huge-page advice."""

from __future__ import annotations

import logging
import os
import select
import subprocess
import sys

__all__ = ["keep_cpu_for_loop", "keep_cpu_awake", "stop_keep_awake", "numpy_hugepages_off"]

log = logging.getLogger("piezod.core.rtloop")


def keep_cpu_for_loop(cpu: int) -> str:
    """Move every thread of this process off `cpu` (threads started later inherit the
    starting thread's mask), so that nothing of the daemon's own (ZeroMQ's I/O threads
    copying megabytes in one system call, which a non-preemptible kernel does not interrupt)
    runs where the loop wakes up.  "in force", "refused" (with a warning), or "not asked"."""
    if cpu < 0:
        return "not asked"
    try:
        # The mask this process inherited may already leave `cpu` out (a parent that keeps
        # it for the loop too): that is no reason to refuse, only a CPU that does not exist is.
        ncpu = os.cpu_count() or 1
        if not 0 <= cpu < ncpu:
            raise OSError(f"there is no CPU {cpu} (this machine has CPUs 0-{ncpu - 1})")
        others = os.sched_getaffinity(0) - {cpu}
        if not others:
            raise OSError(f"CPU {cpu} is the only one this process may use")
        for tid in os.listdir("/proc/self/task"):
            try:
                os.sched_setaffinity(int(tid), others)
            except ProcessLookupError:   # a thread that has just ended
                pass
    except OSError as exc:
        log.warning("cannot keep CPU %d for the loop: %s", cpu, exc)
        return "refused"
    return "in force"


def keep_cpu_awake(cpu: int, timeout: float = 10.0) -> tuple[subprocess.Popen | None, str]:
    """Start the helper that keeps `cpu` from going idle (piezod.core.awake) and wait for its
    "ready".  Returns the helper (None if refused) and "in force" or "refused" (with a
    warning naming the reason); the caller stops it with stop_keep_awake."""
    try:
        if cpu < 0:
            raise OSError("it needs the loop's CPU (realtime.cpu, --cpu)")
        # cwd "/": a source checkout in the daemon's directory must not shadow the package
        proc = subprocess.Popen([sys.executable, "-m", "piezod.core.awake", str(cpu)], cwd="/",
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
    except OSError as exc:
        log.warning("cannot keep CPU %d awake: %s", cpu, exc)
        return None, "refused"
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    line = proc.stdout.readline().strip() if ready else f"no answer in {timeout:g} s"
    if line == "ready":
        return proc, "in force"
    stop_keep_awake(proc)
    log.warning("cannot keep CPU %d awake: %s", cpu, line.removeprefix("refused: ") or
                f"the helper exited ({proc.returncode})")
    return None, "refused"


def stop_keep_awake(proc: subprocess.Popen | None) -> None:
    if proc is None:
        return
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(5.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


def numpy_hugepages_off() -> str:
    """Stop numpy advising the kernel to back its large arrays (4 MB and up) with huge pages.
    The kernel's khugepaged then collapses them, on any CPU, the loop's too, and a
    non-preemptible kernel lets it hold that CPU for milliseconds.  The documented switch is NUMPY_MADVISE_HUGEPAGE=0, read
    when numpy is imported, which the daemon is past; this is the function it sets."""
    try:
        from numpy._core import multiarray
    except ImportError:          # numpy 1.x
        from numpy.core import multiarray  # type: ignore[no-redef]
    setter = getattr(multiarray, "_set_madvise_hugepage", None)
    if setter is None:
        log.warning("cannot stop numpy's huge-page advice: this numpy has no switch for it")
        return "refused"
    setter(False)
    return "in force"
