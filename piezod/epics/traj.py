"""The trajectory PVs of an axis, after the motor module's trajectoryScan: a positions
waveform (m, one sample per loop tick), Build (checked here, then `load_trajectory`),
Execute (`start_trajectory` with approach; 1 until it is over) and the positions recorded
while it played (the telemetry rows whose `traj` column is its id, the approach left out).
"""

from __future__ import annotations

import asyncio
import time
from typing import Any

import numpy as np
from caproto import ChannelType
from caproto.server import PVGroup, pvproperty

from piezod.epics import alarms as al
from piezod.epics.link import DaemonError, DaemonTimeout

__all__ = ["TrajectoryPVs", "EXEC_MARGIN_S", "check_positions"]

EXEC_MARGIN_S = 10.0      # s beyond the trajectory's duration (and its approach) to finish
BUILD_STATES = ("Done", "Busy")
BUILD_STATUS = ("Undefined", "Success", "Failure")
EXEC_STATES = ("Done", "Move start", "Executing")
EXEC_STATUS = ("Undefined", "Success", "Failure", "Abort", "Timeout")


def check_positions(x: np.ndarray, limits: dict[str, Any]) -> str | None:
    """Why positions `x` (m) cannot be uploaded, or None: checked before any upload."""
    n, most = len(x), int(limits["max_samples"])
    if n < 2:
        return f"{n} samples: give at least 2 positions (m, one per loop tick)"
    if n > most:
        return f"{n} samples: over the daemon's max_samples {most}; not uploaded"
    bad = np.flatnonzero(~np.isfinite(x))
    if len(bad):
        return f"sample {bad[0]} is {float(x[bad[0]])!r}: positions must be finite (m)"
    out = np.flatnonzero((x < limits["x_min"]) | (x > limits["x_max"]))
    if len(out):
        i = out[0]
        return (f"sample {i} is {float(x[i])!r} m, outside the daemon's x_min..x_max "
                f"{limits['x_min']!r}..{limits['x_max']!r} m")
    return None


class _Collect:
    """The telemetry rows of trajectory `tid`, fed block by block; `over` is set once its
    rows have gone by (a later row of another id) or all `samples` are in."""

    def __init__(self, tid: int, samples: int) -> None:
        self.tid, self.samples = tid, samples
        self.rows: list[np.ndarray] = []
        self.got = self.lost = 0
        self.seen = False
        self.over = asyncio.Event()

    def __call__(self, block) -> None:
        traj = block["traj"]
        mine = traj == self.tid
        if self.seen or mine.any():
            self.lost += max(0, block.gap)
        if mine.any():
            self.seen = True
            self.rows.append(block["x"][mine].copy())
            self.got += int(mine.sum())
        if self.got + self.lost >= self.samples or (
                self.seen and len(traj) and traj[-1] != self.tid):
            self.over.set()


def TrajectoryPVs(max_samples: int, msg_len: int) -> type[PVGroup]:
    """The trajectory PVs' base class for a daemon taking `max_samples` samples."""
    n = max(2, int(max_samples))

    class Traj(PVGroup):
        traj_positions = pvproperty(name=":Traj:Positions", value=[0.0, 0.0], dtype=float,
                                    max_length=n, units="m", precision=9,
                                    doc="positions (m), one per loop tick")
        traj_nelements = pvproperty(name=":Traj:Nelements", value=0, dtype=int,
                                    read_only=True, doc="samples in Positions")
        traj_build = pvproperty(name=":Traj:Build", value=0, dtype=int,
                                doc="write 1: check and upload Positions")
        traj_build_state = pvproperty(name=":Traj:BuildState", value="Done",
                                      dtype=ChannelType.ENUM, enum_strings=BUILD_STATES,
                                      read_only=True)
        traj_build_status = pvproperty(name=":Traj:BuildStatus", value="Undefined",
                                       dtype=ChannelType.ENUM, enum_strings=BUILD_STATUS,
                                       read_only=True)
        traj_build_message = pvproperty(name=":Traj:BuildMessage", value="",
                                        dtype=ChannelType.CHAR, max_length=msg_len,
                                        read_only=True)
        traj_id = pvproperty(name=":Traj:Id", value=0, dtype=int, read_only=True,
                             doc="the daemon's id of the trajectory built, 0 none")
        traj_duration = pvproperty(name=":Traj:Duration", value=0.0, units="s",
                                   precision=3, read_only=True)
        traj_execute = pvproperty(name=":Traj:Execute", value=0, dtype=int,
                                  doc="write 1: play it (approach first); 1 until over")
        traj_exec_state = pvproperty(name=":Traj:ExecState", value="Done",
                                     dtype=ChannelType.ENUM, enum_strings=EXEC_STATES,
                                     read_only=True)
        traj_exec_status = pvproperty(name=":Traj:ExecStatus", value="Undefined",
                                      dtype=ChannelType.ENUM, enum_strings=EXEC_STATUS,
                                      read_only=True)
        traj_exec_message = pvproperty(name=":Traj:ExecMessage", value="",
                                       dtype=ChannelType.CHAR, max_length=msg_len,
                                       read_only=True)
        traj_readback = pvproperty(name=":Traj:Readback", value=[0.0, 0.0], dtype=float,
                                   max_length=n, units="m", precision=9, read_only=True,
                                   doc="positions (m) recorded while it played")
        traj_nread = pvproperty(name=":Traj:Nread", value=0, dtype=int, read_only=True)

        async def _say(self, pv, text: str) -> None:
            await pv.write(text[:msg_len - 1], verify_value=False)

        @traj_positions.putter
        async def traj_positions(self, instance, value):
            x = np.asarray(value, dtype=float)
            if len(x) > int(self.link.limits["max_samples"]):
                why = check_positions(x, self.link.limits)
                await self._say(self.traj_build_message, why or "")
                raise ValueError(why)
            await self.traj_nelements.write(len(x))
            await self.traj_build_status.write("Undefined")
            await self.traj_id.write(0)
            await self._say(self.traj_build_message, "Positions changed: Build")
            return value

        @traj_build.putter
        async def traj_build(self, instance, value):
            if not value:
                return 0
            if self.traj_build_state.value == "Busy":
                raise ValueError("a Build is in progress")
            await self.traj_build_state.write("Busy")
            try:
                x = np.asarray(self.traj_positions.value, dtype=float)
                x = x[:self.traj_nelements.value] if self.traj_nelements.value else x
                why = check_positions(x, self.link.limits)
                if why is None:
                    try:
                        r = await self.link.client.load_trajectory(x=x)
                        await self.traj_id.write(int(r["id"]))
                        await self.traj_duration.write(float(r["duration"]))
                        await self.traj_build_status.write("Success")
                        await self._say(self.traj_build_message,
                                        f"trajectory {r['id']}: {r['samples']} samples, "
                                        f"{r['duration']:g} s")
                        return 0
                    except (DaemonError, DaemonTimeout) as exc:
                        why = f"the daemon refused it: {exc}"
                await self.traj_id.write(0)
                await self.traj_build_status.write("Failure")
                await self._say(self.traj_build_message, why)
            finally:
                await self.traj_build_state.write("Done")
            return 0

        @traj_execute.putter
        async def traj_execute(self, instance, value):
            if not value:
                return self.traj_execute.value
            if self.traj_execute.value:
                raise ValueError("Execute is in progress")
            tid = int(self.traj_id.value)
            if not tid or self.traj_build_status.value != "Success":
                await self.traj_exec_status.write("Failure")
                await self._say(self.traj_exec_message, "nothing built: Build first")
                raise ValueError("nothing built: Build first")
            async with self.lock:
                try:
                    await self.ensure_running()
                except Exception as exc:
                    await self.traj_exec_status.write("Failure")
                    await self._say(self.traj_exec_message, str(exc))
                    raise
                self.gen += 1
                gen = self.gen
                self.busy = True
                await self.motor.field_inst.done_moving_to_value.write(0)
                await self._alarm("move", None)
                await self.traj_exec_state.write("Move start")
                await self.traj_exec_status.write("Undefined")
                await self._say(self.traj_exec_message, "")
                collect = _Collect(tid, 1 << 62)
                self.link.sinks.append(collect)
                q = self.link.open_queue()
                try:
                    r = await self.link.client.start_trajectory(tid, approach=True)
                except (DaemonError, DaemonTimeout) as exc:
                    self.link.sinks.remove(collect)
                    self.link.close_queue(q)
                    await self.traj_exec_state.write("Done")
                    await self.traj_exec_status.write("Failure")
                    await self._say(self.traj_exec_message, f"the daemon refused it: {exc}")
                    await self.done(al.REFUSED, set_val=False)
                    raise ValueError(str(exc)) from None
                collect.samples = int(r["samples"])
                await self.traj_exec_state.write("Executing")
                deadline = time.monotonic() + float(r["duration"]) + EXEC_MARGIN_S
                self._exec_task = asyncio.create_task(    # held: a task is weakly referenced
                    self._finish_exec(collect, q, r, gen, deadline))
            return 1

        async def _finish_exec(self, collect: _Collect, q, r: dict, gen: int,
                               deadline: float) -> None:
            tid = collect.tid
            try:
                how = await self.link.until(q, tid, False, deadline)
                if how in ("done", "cancelled") and collect.seen:
                    left = max(0.0, deadline - time.monotonic())
                    try:
                        await asyncio.wait_for(collect.over.wait(), left)
                    except asyncio.TimeoutError:
                        how = "timeout"
            except (DaemonError, DaemonTimeout):
                how = "timeout"
            finally:
                self.link.close_queue(q)
                if collect in self.link.sinks:
                    self.link.sinks.remove(collect)
            approach = int(r.get("approach") or 0)
            x = np.concatenate(collect.rows) if collect.rows else np.zeros(0)
            x = x[approach:]
            if len(x):
                await self.traj_readback.write(x, verify_value=False)
            await self.traj_nread.write(len(x))
            want = int(r["samples"]) - approach
            if how == "done" and collect.lost == 0 and len(x) == want:
                status, msg, alarm = "Success", f"{len(x)} samples played", al.NONE
            elif how == "done":
                status, alarm = "Failure", al.NONE
                msg = f"played, but {collect.lost} telemetry rows were lost: {len(x)} of {want}"
            elif how == "cancelled":
                status, msg, alarm = "Abort", f"cancelled after {len(x)} of {want}", al.STOPPED
            elif how == "fault":
                status, msg, alarm = "Failure", "the daemon faulted", al.FAULT
            else:
                status, msg, alarm = "Timeout", f"not over in time ({len(x)} of {want})", \
                    al.TIMED_OUT
            await self.traj_exec_status.write(status)
            await self._say(self.traj_exec_message, msg)
            await self.traj_exec_state.write("Done")
            await self.traj_execute.write(0, verify_value=False)
            if gen == self.gen:
                await self.done(alarm, set_val=True)

    return Traj
