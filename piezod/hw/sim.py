"""The simulated plant as a backend: the C loop reads and writes the C plant directly."""

from __future__ import annotations

from typing import Any

from piezod.core import Plant
from piezod.core.mailbox import sim_fns
from piezod.hw.base import Backend

__all__ = ["SimBackend"]


class SimBackend(Backend):
    """The in-process C plant, advanced one tick per loop tick."""

    name = "sim"

    def __init__(self, plant: Plant) -> None:
        self.plant = plant
        self.c_read, self.c_write = sim_fns()
        self.c_ctx = plant.struct

    def configure(self) -> tuple[float, float]:
        return float(self.plant.x), float(self.plant.u0)

    def status(self) -> dict[str, Any]:
        return {"name": "sim", "plant": self.plant.model.name}
