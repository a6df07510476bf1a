"""The C loop's mailbox backend (pz_mailbox, csrc/piezod_core.h), for devices served by an
I/O thread: the loop takes the newest sample and leaves its voltage, and never waits.

This is the one place the hardware backends reach the compiled core: `Mailbox` for the apt
backend, `sim_fns` for the simulated plant, and `now_ns`, the loop's own clock.
"""

from __future__ import annotations

from typing import Any

from piezod._core import ffi, lib

__all__ = ["Mailbox", "now_ns", "sim_fns", "BACKEND_ERROR"]

BACKEND_ERROR = lib.PZ_BACKEND_ERROR     # set_error(): the device is lost or not answering
now_ns = lib.pz_now_ns                   # CLOCK_MONOTONIC, ns: the loop's clock (the C call itself)


class Mailbox:
    """One pz_mailbox and the read/write functions the loop calls on it (c_read, c_write,
    c_ctx, as a Backend gives them); `stale_limit` ticks in a row without a sample fault."""

    def __init__(self, stale_limit: int) -> None:
        self._mb = ffi.new("pz_mailbox *")
        self._mb.stale_limit = stale_limit
        self._seq = ffi.new("long long *")         # take()'s out-parameter, allocated once
        self.c_read = ffi.addressof(lib, "pz_mailbox_read")
        self.c_write = ffi.addressof(lib, "pz_mailbox_write")
        self.c_readback = ffi.addressof(lib, "pz_mailbox_readback")
        self.c_sample_time = ffi.addressof(lib, "pz_mailbox_sample_time")
        self.c_ctx = self._mb

    def post(self, x: float, t_ns: int = 0) -> None:
        """A new sample (m) for the loop's next read, taken at t_ns (CLOCK_MONOTONIC, ns,
        the clock of `now_ns`; 0 = unknown): the loop gives the controller its age."""
        lib.pz_mailbox_post_at(self._mb, x, t_ns)

    def take(self) -> tuple[float, int]:
        """The newest voltage the loop left (V) and its sequence number."""
        u = lib.pz_mailbox_take(self._mb, self._seq)
        return u, int(self._seq[0])

    def post_actual(self, u: float, held: bool = False) -> None:
        """The voltage the device is at (V): read back, or last written with its output on
        (0 with it off).  Outside closed loop the loop ramps from it, and a loop that closes
        starts from it.  held: the device stays there whatever is written (a disabled
        output): the loop takes it at every tick until the next posting, not once."""
        lib.pz_mailbox_post_actual_held(self._mb, u, 1 if held else 0)

    def set_error(self, code: int) -> None:
        """BACKEND_ERROR makes the loop's reads fail (a backend fault); 0 clears it."""
        lib.pz_mailbox_set_error(self._mb, code)


def sim_fns() -> tuple[Any, Any]:
    """The C read and write functions of the simulated backend (context: a Plant's struct)."""
    return ffi.addressof(lib, "pz_sim_read"), ffi.addressof(lib, "pz_sim_write")
