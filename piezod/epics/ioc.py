"""The IOC: one PV group per axis (a motor record, state, fault, jitter, trajectory PVs) on
caproto's asyncio server.  EGU is metres: the daemon's own unit, so VAL, RBV, HLM, LLM, RDBD
are the daemon's numbers unconverted (VELO m/s, ACCL s, jitter s).  See docs/epics.md.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

from caproto import ChannelType
from caproto.server import PVGroup, pvproperty
from caproto.server.server import PvpropertyDouble

from piezod.epics import alarms as al
from piezod.epics.config import Axis
from piezod.epics.link import DaemonError, DaemonLink, DaemonTimeout
from piezod.epics.traj import TrajectoryPVs

__all__ = ["axis_group", "serve", "PREC", "RBV_HZ", "MOVE_MARGIN_S"]

PREC = 9                  # digits after the point: nm in m
RBV_HZ = 10.0             # Hz: RBV, MOVN, MSTA, jitter updated at this rate from telemetry
MOVE_MARGIN_S = 10.0      # s beyond a move's planned duration to reach on target
ENABLE_S = 2.0            # s for the daemon to reach running after enable_output
MSG_LEN = 256             # characters of the message PVs (char waveforms, long strings)


class Refused(Exception):
    """A write refused: the put fails and the motor shows REFUSED."""


class _ValData(PvpropertyDouble):
    """The motor's VAL: any refusal (caproto's own limit check included) raises the alarm and
    moves nothing."""

    async def verify_value(self, value):
        try:
            out = await super().verify_value(value)
            # caproto's alarm-limit check would set NO_ALARM on this write; the axis's own
            # alarm (piezod.epics.alarms) stays
            self._status = self._severity = None
            return out
        except Exception as exc:
            await self.group.val_refused(value, exc)
            raise


def axis_group(max_samples: int) -> type[PVGroup]:
    """The PV group class of an axis whose daemon takes trajectories of `max_samples`."""

    class AxisPVs(TrajectoryPVs(max_samples, MSG_LEN)):
        motor = pvproperty(name="", value=0.0, dtype=_ValData, record="motor",
                           precision=PREC, units="m",
                           doc="the axis: VAL target (m), RBV position (m)")
        state = pvproperty(name=":State", value="unknown", dtype=ChannelType.STRING,
                           read_only=True, doc="the daemon's state (status.state)")
        fault = pvproperty(name=":Fault", value="", dtype=ChannelType.CHAR, max_length=MSG_LEN,
                           read_only=True,
                           doc="the daemon's fault reason, empty when none")
        jitter = pvproperty(name=":JitterP99", value=0.0, units="s", precision=6,
                            read_only=True,
                            doc="the loop's wake-up lateness, 99th percentile (s)")
        enable = pvproperty(name=":Enable", value=0, dtype=int,
                            doc="1: enable_output, 0: disable_output; reads output_enabled")
        clear = pvproperty(name=":ClearFault", value=0, dtype=int,
                           doc="write 1: clear_fault")

        def __init__(self, *args, link: DaemonLink, **kw) -> None:
            super().__init__(*args, **kw)
            self.link = link
            self.alarms: dict[str, tuple[al.Sev, al.Stat]] = {}
            self.shown = al.NONE
            self.gen = 0                  # moves accepted; a wait ends quietly if superseded
            self.busy = False             # a move or trajectory in progress (DMOV 0)
            self.positive = True          # the last move's direction
            self.lock = asyncio.Lock()
            self.low, self.high = link.limits["x_min"], link.limits["x_max"]     # m
            st = link.status
            self.rdbd = float(st.get("on_target_tolerance") or 2e-8)              # m
            self.rbv_time = -math.inf     # daemon time (s) of the sample RBV shows

        # ----------------------------------------------------------- startup
        @motor.startup
        async def motor(self, instance, async_lib) -> None:
            f = instance.field_inst
            lim = self.link.limits
            await f.engineering_units.write("m", verify_value=False)
            await f.display_precision.write(PREC, verify_value=False)
            await f.velocity.write(lim["v_max"], verify_value=False)
            await f.max_velocity.write(lim["v_max"], verify_value=False)
            await f.seconds_to_velocity.write(lim["v_max"] / lim["a_max"],  # s
                                              verify_value=False)
            await f.retry_deadband.write(self.rdbd, verify_value=False)
            await self._limits(self.low, self.high)
            st = self.link.status
            await instance.write(float(st["setpoint"]), verify_value=False)
            await f.done_moving_to_value.write(1, verify_value=False)
            await self._status(st)
            self.link.on_status = self._status
            self.link.on_event = self._event
            self.link.on_comm = self._comm
            period = 1.0 / RBV_HZ
            while True:                   # RBV and friends at RBV_HZ
                await self._readback()
                await asyncio.sleep(period)

        async def _limits(self, low: float, high: float) -> None:
            f = self.motor.field_inst
            self.low, self.high = low, high
            for fld, v in ((f.user_low_limit, low), (f.user_high_limit, high),
                           (f.dial_low_limit, low), (f.dial_high_limit, high),
                           (f.low_operating_range, low), (f.high_operating_range, high)):
                if fld.value != v:
                    await fld.write(v, verify_value=False)
            await self.motor.write_metadata(lower_ctrl_limit=low, upper_ctrl_limit=high,
                                            lower_disp_limit=low, upper_disp_limit=high)

        # ----------------------------------------------------------- alarms, readbacks
        async def _alarm(self, reason: str, alarm: tuple[al.Sev, al.Stat] | None) -> None:
            if alarm is None or alarm == al.NONE:
                self.alarms.pop(reason, None)
            else:
                self.alarms[reason] = alarm
            show = al.worst(self.alarms)
            f = self.motor.field_inst
            now = {(a.severity, a.status) for a in (self.motor.alarm,
                                                    f.user_readback_value.alarm)}
            if now == {show}:
                return
            self.shown = show
            sev, stat = show
            await self.motor.alarm.write(severity=sev, status=stat)
            await f.user_readback_value.alarm.write(severity=sev, status=stat)
            await f.current_alarm_severity.write(
                f.current_alarm_severity.enum_strings[sev], verify_value=False)
            await f.alarm_status.write(f.alarm_status.enum_strings[stat], verify_value=False)

        async def _readback(self, x: float | None = None, at: float | None = None) -> None:
            """RBV from the newest sample: `x` (m) at daemon time `at` (s), else telemetry's
            last row unless it is older than the RBV shown."""
            f = self.motor.field_inst
            if x is None:
                x, at = self.link.x, self.link.x_time
                if at <= self.rbv_time:
                    x = None
            if x is not None:
                self.rbv_time = at
            if x is not None and f.user_readback_value.value != x:
                await f.user_readback_value.write(x, verify_value=False)
                await f.dial_readback_value.write(x, verify_value=False)
            st = self.link.status
            moving = bool(st.get("trajectory")) or self.busy and bool(st.get("queued"))
            if f.motor_is_moving.value != int(moving):
                await f.motor_is_moving.write(int(moving), verify_value=False)
            bits = al.msta(positive=self.positive, done=not self.busy,
                           closed_loop=st.get("state") == "running",
                           problem=st.get("state") == "fault" or "comm" in self.alarms,
                           moving=moving, comm_err="comm" in self.alarms)
            if f.motor_status.value != bits:
                await f.motor_status.write(bits, verify_value=False)

        async def _status(self, st: dict[str, Any]) -> None:
            if self.state.value != st["state"]:
                await self.state.write(str(st["state"])[:39], verify_value=False)
            reason = st.get("fault") or ""
            if self.fault.value != reason:
                await self.fault.write(str(reason)[:MSG_LEN], verify_value=False)
            await self._alarm("fault", al.FAULT if st["state"] == "fault" else None)
            p99 = (st.get("timing") or {}).get("p99_us")
            if isinstance(p99, (int, float)) and self.jitter.value != p99 * 1e-6:
                await self.jitter.write(p99 * 1e-6, verify_value=False)
            on = int(bool(st.get("output_enabled")))
            if self.enable.value != on:
                await self.enable.write(on, verify_value=False)
            await self._readback()            # MSTA follows the state at once

        async def _event(self, ev: dict[str, Any]) -> None:
            if ev["event"] in ("fault", "state"):
                try:
                    await self.link.refresh()
                except (DaemonTimeout, DaemonError):
                    pass

        async def _comm(self, ok: bool) -> None:
            await self._alarm("comm", None if ok else al.COMM)
            await self._readback()

        # ----------------------------------------------------------- moves
        async def val_refused(self, value: Any, exc: Exception) -> None:
            """VAL refused (by caproto's limit check, or by the putter): alarm, LVIO for a
            limit, DMOV pulsed 0 then 1 so that a client waiting on it finishes, failed."""
            f = self.motor.field_inst
            v = value[0] if isinstance(value, (list, tuple)) and len(value) == 1 else value
            out = isinstance(v, (int, float)) and not (self.low <= v <= self.high)
            await f.limit_violation.write(int(out), verify_value=False)
            await self._alarm("move", al.REFUSED)
            if not self.busy:
                await f.done_moving_to_value.write(0, verify_value=False)
                await f.done_moving_to_value.write(1, verify_value=False)
            self.motor.log.warning("VAL %r refused: %s", value, exc)

        async def ensure_running(self) -> None:
            """Enable the output if idle (as `piezod move` does); Refused in fault."""
            st = await self.link.client.status()
            if st["state"] == "fault":
                raise Refused(f"the daemon is in fault ({st.get('fault')}): "
                              f"write 1 to :ClearFault first")
            if st["state"] != "running":
                await self.link.client.enable()
                if await self.link.wait_state(("running", "fault"), ENABLE_S) != "running":
                    raise Refused("the daemon did not reach running after enable_output")

        @motor.putter
        async def motor(self, instance, value):
            x = float(value)
            if not math.isfinite(x):
                raise Refused(f"VAL {value!r} is not a finite position (m)")
            if not self.low <= x <= self.high:
                raise Refused(f"VAL {x!r} m is outside LLM..HLM {self.low!r}..{self.high!r} m")
            async with self.lock:
                try:
                    await self.ensure_running()
                    self.gen += 1
                    gen = self.gen
                    f = instance.field_inst
                    self.busy = True
                    await f.done_moving_to_value.write(0, verify_value=False)
                    q = self.link.open_queue()
                    try:
                        r = await self.link.client.move_to(x, wait=False, tolerance=self.rdbd)
                    except BaseException:
                        self.link.close_queue(q)
                        raise
                except (DaemonError, DaemonTimeout) as exc:
                    self.busy = False
                    raise Refused(f"the daemon refused the move: {exc}") from None
                except Refused:
                    self.busy = False
                    raise
                self.positive = x >= (f.user_readback_value.value or 0.0)
                await f.direction_of_travel.write(int(self.positive), verify_value=False)
                await f.limit_violation.write(0, verify_value=False)
                await self._alarm("move", None)
                deadline = time.monotonic() + float(r["duration"]) + MOVE_MARGIN_S
                self._task = asyncio.create_task(     # held: a task is weakly referenced
                    self._finish_move(q, int(r["id"]), gen, deadline))
            return x

        async def _finish_move(self, q, tid: int, gen: int, deadline: float) -> None:
            try:
                how = await self.link.until(q, tid, True, deadline)
            except (DaemonError, DaemonTimeout):
                how = "timeout"
            finally:
                self.link.close_queue(q)
            if gen != self.gen:
                return                    # a newer move owns DMOV
            if how in ("cancelled", "done"):
                # stopped (or aborted) part-way: wait for the axis to come to rest
                await self._wait_rest(time.monotonic() + MOVE_MARGIN_S)
            await self.done(al.NONE if how == "on_target" else
                            al.TIMED_OUT if how == "timeout" else
                            al.FAULT if how == "fault" else al.STOPPED,
                            set_val=how != "on_target")

        async def _wait_rest(self, deadline: float) -> None:
            while time.monotonic() < deadline:
                try:
                    st = await self.link.client.status()
                except (DaemonError, DaemonTimeout):
                    return
                if not st.get("trajectory") and not st.get("queued"):
                    return
                await asyncio.sleep(0.01)

        async def done(self, alarm: tuple[al.Sev, al.Stat], set_val: bool) -> None:
            """A move (or trajectory) is over: a fresh RBV, the alarm, then DMOV 1 (in that
            order: a client checks the alarm when DMOV rises).  `set_val`: VAL becomes where
            the setpoint came to rest (a stopped move), as the motor record does."""
            f = self.motor.field_inst
            try:
                st = await self.link.refresh()
                await self._readback(float(st["position"]), float(st["time"]))
                if set_val:
                    await self.motor.write(float(st["setpoint"]), verify_value=False)
            except (DaemonError, DaemonTimeout):
                alarm = al.COMM
            if alarm != al.FAULT:             # a fault shows while the daemon is in it
                # a success clears a refusal made while it moved
                await self._alarm("move", None if alarm == al.NONE else alarm)
            self.busy = False
            await f.done_moving_to_value.write(1, verify_value=False)
            await self._readback()

        def _keep_alarm(self, instance, refused: bool = False) -> None:
            """A client's write to a field: caproto's alarm-limit check would clear the
            record's alarm on it, and a refusal set MAJOR/WRITE; the axis's own alarm stays
            (put back once the write is over)."""
            instance._status = instance._severity = None
            if refused:
                asyncio.get_running_loop().call_soon(
                    lambda: asyncio.ensure_future(self._alarm("move", self.alarms.get("move"))))

        @motor.fields.stop.putter
        async def motor(fields, instance, value):
            group = fields.parent.group
            group._keep_alarm(instance)
            if value:
                try:
                    await group.link.client.stop()
                except (DaemonError, DaemonTimeout) as exc:
                    raise Refused(f"stop: {exc}") from None
            return 0

        @motor.fields.retry_deadband.putter
        async def motor(fields, instance, value):
            v = float(value)
            fields.parent.group._keep_alarm(instance, refused=True)
            if not (math.isfinite(v) and 0 < v <= 1e-3):
                raise Refused(f"RDBD {value!r}: the on-target tolerance is in m, above 0, at "
                              f"most 1e-3 (the daemon's range)")
            fields.parent.group.rdbd = v
            return v

        @motor.fields.velocity.putter
        async def motor(fields, instance, value):
            fields.parent.group._keep_alarm(instance, refused=True)
            raise Refused("VELO is read-only: the daemon plans each move within its limits "
                          "(VELO = limits.v_max)")

        @motor.fields.user_high_limit.putter
        async def motor(fields, instance, value):
            fields.parent.group._keep_alarm(instance, refused=True)
            return await fields.parent.group._new_limit(value, high=True)

        @motor.fields.user_low_limit.putter
        async def motor(fields, instance, value):
            fields.parent.group._keep_alarm(instance, refused=True)
            return await fields.parent.group._new_limit(value, high=False)

        async def _new_limit(self, value: Any, high: bool) -> float:
            """HLM/LLM may narrow the daemon's x_min..x_max, never widen it."""
            v = float(value)
            lim = self.link.limits
            lo, hi = (self.low, v) if high else (v, self.high)
            if not (math.isfinite(v) and lim["x_min"] <= lo < hi <= lim["x_max"]):
                raise Refused(f"{'HLM' if high else 'LLM'} {value!r} m: the limits may narrow "
                              f"the daemon's {lim['x_min']!r}..{lim['x_max']!r} m, not widen "
                              f"it, and LLM < HLM")
            await self._limits(lo, hi)
            return v

        # ----------------------------------------------------------- enable, clear fault
        @enable.putter
        async def enable(self, instance, value):
            try:
                if value:
                    await self.link.client.enable()
                else:
                    await self.link.client.disable()
            except (DaemonError, DaemonTimeout) as exc:
                raise Refused(str(exc)) from None
            return int(bool(value))

        @clear.putter
        async def clear(self, instance, value):
            if value:
                try:
                    await self.link.client.call("clear_fault")
                except (DaemonError, DaemonTimeout) as exc:
                    raise Refused(str(exc)) from None
            return 0

    return AxisPVs


async def _serve(prefix: str, axes: list[Axis], interfaces: list[str], timeout: float,
                 say) -> None:
    from caproto.asyncio.server import start_server

    links, pvdb = [], {}
    try:
        for a in axes:
            link = DaemonLink(a.runtime_dir, timeout=timeout)
            try:
                await link.start()
            except DaemonTimeout:
                raise DaemonTimeout(f"axis {a.name}: no daemon answers in {a.runtime_dir}"
                                    f" (start it first: piezod run --runtime-dir "
                                    f"{a.runtime_dir})") from None
            links.append(link)
            group = axis_group(int(link.limits["max_samples"]))(prefix=prefix + a.name,
                                                                link=link)
            pvdb.update(group.pvdb)
            say(f"{prefix}{a.name}: {a.runtime_dir} (limits {link.limits['x_min']:g}.."
                f"{link.limits['x_max']:g} m)")
        say(f"serving {len(pvdb)} PVs on {', '.join(interfaces)}")
        await start_server(pvdb, interfaces=interfaces)
    finally:
        for link in links:
            await link.close()


def serve(prefix: str, axes: list[Axis], interfaces: list[str], timeout: float,
          say=print) -> None:
    """Serve until interrupted."""
    asyncio.run(_serve(prefix, axes, interfaces, timeout, say))

