"""The `apt` backend: KPZ101 + KSG101 over two serial links, pipelined beside the C loop.

The C loop never waits on the links.  It reads the newest gauge sample from a mailbox and
leaves its voltage there (piezod.core.mailbox).  An I/O thread serves the links on the
loop's own schedule (see _run):
- 0.1 ms after tick k it sends the voltage tick k computed to the KPZ101;
- a measured round trip (plus a margin) before tick k+1 it asks the KSG101 for a reading,
  and posts the reply when it arrives, so tick k+1 reads a fresh sample (ReadingPipeline).
Each reading passes the stuck and jump checks first (SampleFilter).

The loop rate must leave room for that round trip (LinkBudget); a faster rate is refused at
start.  A tick that finds no new sample holds the last one.  `apt.timeout` worth of ticks in
a row without one is a stale-sensor fault.

Faults (the loop then ramps the output to the safe voltage on what is still reachable):
- a link that fails to read or write (unplugged);
- a device that stops answering (stale sensor);
- a reading that stops changing for `stuck_samples` samples (SampleFilter).
A lost device is reopened every 0.5 s and checked against its serial number (Connector).
Output stays disabled until the fault is cleared and the output enabled again.

The KPZ101's high-voltage output is on only while the loop is running, or ramping down to
the safe voltage; once it is there, the output is disabled (HvOutput).
"""

from __future__ import annotations

import logging
import select
import threading
import time
from typing import Any

from piezod.core.mailbox import BACKEND_ERROR, Mailbox, now_ns
from piezod.core.rtloop import State
from piezod.hw.apt import codec
from piezod.hw.apt.codec import MsgId
from piezod.hw.apt.connect import Connector, make_link
from piezod.hw.apt.devices import AptDeviceError, AptLink, Kpz101, Ksg101
from piezod.hw.apt.link_budget import LinkBudget
from piezod.hw.apt.output import HvOutput
from piezod.hw.apt.pipeline import RateMeter, ReadingPipeline
from piezod.hw.apt.sample_filter import SampleFilter, Verdict
from piezod.hw.base import Backend

__all__ = ["AptBackend"]

log = logging.getLogger("piezod.hw.apt")

WRITE_OFFSET = 100_000       # ns after a tick: its voltage is in the mailbox by then
STUCK = "the KSG101 reading is stuck"


class AptBackend(Backend):
    name = "apt"
    has_zero = True

    def __init__(self, kpz: str, ksg: str, rate: float, voltage_limit: float = 150.0,
                 timeout: float = 0.05, latency_timer: float = 1e-3, safe_u: float = 0.0,
                 stuck_samples: int = 500, baud: float = 115200.0,
                 max_jump: float = 0.5e-6) -> None:
        self.budget = LinkBudget(baud=baud, latency_timer=latency_timer)
        self.budget.check(rate)
        self.rate, self.period = rate, 1.0 / rate
        self.voltage_limit, self.timeout, self.safe_u = voltage_limit, timeout, safe_u
        self.filter = SampleFilter(stuck_samples, max_jump)
        self.connector = Connector(kpz, ksg, voltage_limit, timeout, self._other_frame)
        self.mailbox = Mailbox(stale_limit=max(3, int(timeout * rate + 0.999)))
        self.c_read, self.c_write, self.c_ctx = (self.mailbox.c_read, self.mailbox.c_write,
                                                 self.mailbox.c_ctx)
        self.kpz: Kpz101 | None = None
        self.ksg: Ksg101 | None = None
        self.reason: str | None = None
        self.output = HvOutput(voltage_limit, safe_u)
        self.loop: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts = {"samples": 0, "writes": 0, "no_reply": 0, "unrequested": 0,
                       "reconnects": 0, "garbage_bytes": 0}
        self._rates: dict[str, float] = {"sensor_hz": 0.0, "actuator_hz": 0.0}
        self._zero = threading.Event()
        self.pipeline = ReadingPipeline(self.budget, self.period)
        self._meter = RateMeter()

    # ------------------------------------------------------------------ set-up
    _link = staticmethod(make_link)                # `piezod safe-off` opens its link with it

    @property
    def notes(self) -> list[str]:
        return self.connector.notes

    def configure(self) -> tuple[float, float]:
        """Open and check both devices; the present position (m) and output voltage (V)."""
        kpz, ksg = self.connector.open_both()
        st = kpz.status()
        u0 = kpz.read_volts() if st.has("enabled") else 0.0
        self.output.on = st.has("enabled")
        if not self.output.on:
            kpz.link.send(codec.set_output_volts(0))
        x0 = ksg.read()
        self.kpz, self.ksg = kpz, ksg
        self._first_sample(x0)
        for n in self.notes:
            log.info("apt: %s", n)
        return x0, u0

    def activate(self, loop: Any) -> None:
        self.loop = loop
        self._thread = threading.Thread(target=self._run, name="piezod-apt", daemon=True)
        self._thread.start()

    def deactivate(self) -> None:
        """After the loop has stopped: its last (safe) voltage out, output disabled."""
        self._stop.set()
        if self._thread:
            self._thread.join(2.0)
        if self.kpz and self.kpz.link.port is not None:
            try:
                self.output.shut(self.kpz, self.mailbox.take()[0])
            except AptDeviceError as exc:
                log.warning("apt: could not make the output safe at shutdown: %s", exc)

    def close(self) -> None:
        for dev in (self.kpz, self.ksg):
            if dev is not None:
                dev.link.close()

    def status(self) -> dict[str, Any]:
        return {"name": "apt", "kpz101": self.kpz.link.path if self.kpz else None,
                "ksg101": self.ksg.link.path if self.ksg else None,
                "connected": self.kpz is not None and self.ksg is not None,
                "output_enabled": self.output.on, "error": self.reason,
                "link_bound_hz": self.budget.max_rate, **self._rates, **self.counts,
                "rejected_jumps": self.filter.rejected_jumps, "notes": self.notes}

    def request_zero(self) -> None:
        """Zero the KSG101 reading at the present position (sent by the I/O thread)."""
        if self.ksg is None:
            raise AptDeviceError("the KSG101 is not connected")
        self._zero.set()

    def fault_reason(self) -> str | None:
        return self.reason

    # ------------------------------------------------------------------ faults
    def _fail(self, why: str) -> None:
        """A backend fault; what still works goes on (a lost KSG101 leaves the KPZ101 to
        ramp down)."""
        if self.reason is None:
            log.error("apt: %s", why)
        self.reason = why
        self.mailbox.set_error(BACKEND_ERROR)

    def _clear(self) -> None:
        self.reason = None
        self.mailbox.set_error(0)

    def _lost(self, exc: AptDeviceError) -> None:
        """The link `exc` names failed: close it; the other device goes on."""
        for name in ("kpz", "ksg"):
            dev = getattr(self, name)
            if dev is not None and dev.link.model == exc.model:
                dev.link.close()
                setattr(self, name, None)
                if name == "kpz":
                    self.output.on = False
        self.pipeline.clear()
        self._fail(str(exc))

    def _reconnect(self) -> None:
        """Reopen whatever was lost (the KPZ101 at 0 V, disabled); the loop's fault stays
        until it is cleared."""
        try:
            if self.kpz is None:
                self.kpz, self.output.on = self.connector.reopen_kpz(), False
            if self.ksg is None:
                self.ksg, x = self.connector.reopen_ksg()
                self._first_sample(x)
        except (AptDeviceError, OSError) as exc:
            log.debug("apt: reconnect failed: %s", exc)
            return
        self.counts["reconnects"] += 1
        log.warning("apt: devices back (%s, %s); clear the fault to go on",
                    self.kpz.link.path, self.ksg.link.path)
        self._clear()

    # ------------------------------------------------------------------ samples
    def _other_frame(self, f: codec.Frame) -> None:
        """A frame nobody waits for (GET_INPUTVOLTSSRC after an enable, status, device
        responses, which AptLink logs): counted, never taken for a reply."""
        self.counts["unrequested"] += 1

    def _first_sample(self, x: float) -> None:
        """A reading (m) from a freshly opened KSG101: posted, and the checks start over."""
        self.filter.restart(x)
        self.mailbox.post(x)
        self.counts["samples"] += 1

    def _sample(self, f: codec.Frame) -> None:
        """A reading: posted if the filter accepts it; a stuck one faults, and one that
        moves again clears that fault."""
        assert self.ksg is not None
        x = codec.reading_to_metres(codec.decode(f).reading, self.ksg.max_travel)
        verdict = self.filter.check(x)
        if verdict is Verdict.STUCK:
            self._fail(f"{STUCK} at {x * 1e6:.4f} um "
                       f"({self.filter.stuck_streak} identical samples)")
            return
        if self.filter.moving and self.reason and self.reason.startswith(STUCK):
            self._clear()                          # it moves again: the fault may be cleared
        if verdict is Verdict.ACCEPT:
            self.mailbox.post(x)
            self.counts["samples"] += 1

    # ------------------------------------------------------------------ the I/O thread
    def _run(self) -> None:
        """Two timed actions a tick, on the loop's own clock (CLOCK_MONOTONIC, ns):
        - write: WRITE_OFFSET after tick k, the voltage tick k left goes to the KPZ101;
        - request: when the pipeline says, the KSG101 is asked for a reading, so that the
          sample tick k+1 reads is fresh.
        Replies are taken whenever they arrive, routed by id (_serve_until)."""
        t0 = self.loop.t0_ns                       # the loop has ticked: its clock is set
        P = self.loop.period_ns
        pipe = self.pipeline
        last_useq = -1
        self._meter.update(time.monotonic(), self._io_counts())
        k = (now_ns() - t0) // P + 1
        t_write = t0 + k * P + WRITE_OFFSET
        t_req = pipe.first_request(t0 + k * P)
        while not self._stop.is_set():
            self._serve_until(min(t_write, t_req))
            now = now_ns()
            try:
                if now >= t_write:
                    u, useq = self.mailbox.take()      # the voltage this tick left
                    if self.kpz is not None:
                        running = self.loop.state_code == State.RUNNING
                        if self.output.drive(self.kpz, u, useq != last_useq, running,
                                             self.reason is not None):
                            self.counts["writes"] += 1
                        last_useq = useq
                    t_write += P
                if self._zero.is_set() and self.ksg is not None:
                    self._zero.clear()
                    self.ksg.zero()
                if now >= t_req:
                    if self.ksg is not None:
                        self.counts["no_reply"] += pipe.expire(now)
                        if pipe.can_send:
                            self.ksg.link.send(codec.req_tsg_reading())
                            pipe.sent(now_ns())
                    t_req = pipe.next_request(now, t0, P)
            except AptDeviceError as exc:
                self._lost(exc)
            # fell behind (the process was not scheduled): skip to the present, never burst
            if now_ns() - t_write > P:
                t_write = t0 + ((now_ns() - t0) // P + 1) * P + WRITE_OFFSET
            self._housekeeping(time.monotonic())

    def _serve_until(self, deadline_ns: int) -> None:
        """Take whatever arrives on the links until deadline_ns."""
        while True:
            left = (deadline_ns - now_ns()) / 1e9
            links = [d.link for d in (self.kpz, self.ksg)
                     if d is not None and d.link.port is not None]
            if left <= 0:
                return
            if not links:
                time.sleep(min(left, 0.05))
                continue
            try:
                r, _, _ = select.select([li.fd for li in links], [], [], left)
                for li in links:
                    if li.fd in r:
                        self._read(li)
                self.counts["garbage_bytes"] = sum(
                    d.link.parser.dropped for d in (self.kpz, self.ksg) if d)
            except AptDeviceError as exc:
                self._lost(exc)

    def _read(self, li: AptLink) -> None:
        """The frames one link has: readings to the filter (timing the round trip), the
        rest counted."""
        for f in li.read_frames():
            if li.model == "KSG101" and f.msg_id == MsgId.PZ_GET_TSG_READING:
                self.pipeline.replied(now_ns())
                self._sample(f)
            else:
                self._other_frame(f)

    def _io_counts(self) -> dict[str, int]:
        return {"sensor_hz": self.counts["samples"], "actuator_hz": self.counts["writes"]}

    def _housekeeping(self, now: float) -> None:
        """Once a loop pass (time.monotonic()): reconnect what was lost, and the rates over
        one-second windows."""
        if (self.kpz is None or self.ksg is None) and self.connector.due(now):
            self._reconnect()
        rates = self._meter.update(now, self._io_counts())
        if rates is not None:
            self._rates = {**rates, "round_trip_ms": self.pipeline.rt_est / 1e6}
