"""What the loop reads positions from and writes voltages to, seen only through this interface.

A backend gives the C loop a read and a write function with their context (cffi pointers:
`c_read`, `c_write`, `c_ctx`, and optionally `c_readback`: the voltage the device is at,
which the loop ramps from outside closed loop) and has a life cycle around the loop's:
configure() -> (x0 m, u0 V) before the loop exists; activate() once it runs; deactivate() when
it has stopped; close().  `status()` reports what the backend knows (rates, link, errors);
`request_zero()` zeroes the sensor where it has one (`has_zero`).
"""

from __future__ import annotations

from typing import Any

__all__ = ["Backend"]


class Backend:
    name = "backend"
    c_read: Any
    c_write: Any
    c_ctx: Any
    c_readback: Any = None       # optional: the voltage the device reports it is at (V)
    c_sample_time: Any = None    # optional: the instant (ns, CLOCK_MONOTONIC) of the last
                                 # sample read, whose age the loop gives the controller

    def configure(self) -> tuple[float, float]:
        raise NotImplementedError

    def activate(self, loop: Any) -> None:
        pass

    def deactivate(self) -> None:
        pass

    def close(self) -> None:
        pass

    def status(self) -> dict[str, Any]:
        return {"name": self.name}

    has_zero = False

    def request_zero(self) -> None:
        """Zero the position sensor where the actuator is now (backends with has_zero)."""
        raise NotImplementedError

    def serials(self) -> dict[str, int] | None:
        """The devices' serial numbers by model, for a recording's attributes; None when the
        backend has none (the simulated plant)."""
        return None

    def fault_reason(self) -> str | None:
        """Why the backend failed, when the loop reports a backend fault."""
        return None
