"""The `apt` backend: KPZ101 + KSG101 over two serial links, pipelined beside the C loop.

The C loop never waits on the links.  It reads the newest gauge sample from a mailbox and
leaves its voltage there (pz_mailbox, csrc/piezod_loop.c).  An I/O thread serves the links
on the loop's own schedule (see _run):
- 0.1 ms after tick k it sends the voltage tick k computed to the KPZ101;
- a measured round trip (plus a margin) before tick k+1 it asks the KSG101 for a reading,
  and posts the reply when it arrives, so tick k+1 reads a fresh sample.

The loop rate must leave room for that round trip (LinkBudget); a faster rate is refused at
start.  A tick that finds no new sample holds the last one.  `apt.timeout` worth of ticks in
a row without one is a stale-sensor fault.

Faults (the loop then ramps the output to the safe voltage on what is still reachable):
- a link that fails to read or write (unplugged);
- a device that stops answering (stale sensor);
- a reading that stops changing for `stuck_samples` samples.
A lost device is reopened every 0.5 s and checked against its serial number. Output stays
disabled until the fault is cleared and the output enabled again.

The KPZ101's high-voltage output is on only while the loop is running, or ramping down to
the safe voltage; once it is there, the output is disabled.
"""

from __future__ import annotations

import collections
import logging
import select
import threading
import time
from typing import Any

from piezod._core import ffi, lib
from piezod.hw.apt import codec
from piezod.hw.apt.codec import MsgId
from piezod.hw.apt.devices import AptDeviceError, AptLink, Kpz101, Ksg101, LinkBudget, find_port
from piezod.core.rtloop import State
from piezod.hw.base import Backend

__all__ = ["AptBackend"]

log = logging.getLogger("piezod.hw.apt")


class AptBackend(Backend):
    name = "apt"
    has_zero = True

    def __init__(self, kpz: str, ksg: str, rate: float, voltage_limit: float = 150.0,
                 timeout: float = 0.05, latency_timer: float = 1e-3, safe_u: float = 0.0,
                 stuck_samples: int = 500, baud: float = 115200.0,
                 max_jump: float = 0.5e-6) -> None:
        self.budget = LinkBudget(baud=baud, latency_timer=latency_timer)
        self.budget.check(rate)
        self.kpz_spec, self.ksg_spec = kpz, ksg
        self.rate, self.period = rate, 1.0 / rate
        self.voltage_limit, self.timeout, self.safe_u = voltage_limit, timeout, safe_u
        self.stuck_samples = stuck_samples
        self.max_jump = max_jump                   # m between samples before one is doubted
        self._suspect: float | None = None
        self._last_x: float | None = None
        self._prev_x: float | None = None
        self.mb = ffi.new("pz_mailbox *")
        self.mb.stale_limit = max(3, int(timeout * rate + 0.999))
        self.c_read = ffi.addressof(lib, "pz_mailbox_read")
        self.c_write = ffi.addressof(lib, "pz_mailbox_write")
        self.c_ctx = self.mb
        self.kpz: Kpz101 | None = None
        self.ksg: Ksg101 | None = None
        self.reason: str | None = None
        self.hv_on = False
        self.loop: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts = {"samples": 0, "writes": 0, "no_reply": 0, "unrequested": 0,
                       "reconnects": 0, "garbage_bytes": 0, "rejected_jumps": 0}
        self._rates = {"sensor_hz": 0.0, "actuator_hz": 0.0}
        self._last_reading: int | None = None
        self._same = 0
        self.notes: list[str] = []
        self._zero = threading.Event()
        self._seq = ffi.new("long long *")         # _take's out-parameter, allocated once

    # ------------------------------------------------------------------ set-up
    @staticmethod
    def _expected_serial(spec: str) -> int | None:
        """The serial a device must report: the configured one, or the one a stable link
        names (/dev/thorlabs/<serial>, as the udev rule makes them)."""
        name = spec.rstrip("/").rsplit("/", 1)[-1]
        return int(name) if len(name) == 8 and name.isdigit() else None

    @classmethod
    def _link(cls, spec: str, model: str, timeout: float) -> AptLink:
        return AptLink(find_port(spec, model), model, cls._expected_serial(spec), timeout)

    def _open_device(self, spec: str, model: str, make):
        """Open, check and configure one device; `make(link)` gives its driver."""
        link = self._link(spec, model, self.timeout)
        link.on_frame = self._other_frame
        try:
            link.open()
            dev = make(link)
            dev.configure()
        except Exception:
            link.close()
            raise
        self.notes = sorted(set(self.notes + link.notes))
        return dev

    def _open_kpz(self) -> Kpz101:
        return self._open_device(self.kpz_spec, "KPZ101",
                                 lambda link: Kpz101(link, self.voltage_limit))

    def _open_ksg(self) -> Ksg101:
        return self._open_device(self.ksg_spec, "KSG101", Ksg101)

    def _open(self) -> tuple[Kpz101, Ksg101]:
        kpz = self._open_kpz()
        try:
            return kpz, self._open_ksg()
        except Exception:
            kpz.link.close()
            raise

    def configure(self) -> tuple[float, float]:
        """Open and check both devices; the present position (m) and output voltage (V)."""
        kpz, ksg = self._open()
        st = kpz.status()
        u0 = kpz.read_volts() if st.has("enabled") else 0.0
        self.hv_on = st.has("enabled")
        if not self.hv_on:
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
                u = lib.pz_mailbox_take(self.mb, ffi.NULL)
                self.kpz.link.send(self.kpz.set_volts_bytes(min(max(u, 0.0), self.voltage_limit)))
                self.kpz.enable(False)
                self.hv_on = False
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
                "output_enabled": self.hv_on, "error": self.reason,
                "link_bound_hz": self.budget.max_rate, **self._rates, **self.counts,
                "notes": self.notes}

    def request_zero(self) -> None:
        """Zero the KSG101 reading at the present position (sent by the I/O thread)."""
        if self.ksg is None:
            raise AptDeviceError("the KSG101 is not connected")
        self._zero.set()

    def fault_reason(self) -> str | None:
        return self.reason

    # ------------------------------------------------------------------ the I/O thread
    def _other_frame(self, f: codec.Frame) -> None:
        """A frame nobody waits for (GET_INPUTVOLTSSRC after an enable, status, device
        responses, which AptLink logs): counted, never taken for a reply."""
        self.counts["unrequested"] += 1

    def _fail(self, why: str) -> None:
        if self.reason is None:
            log.error("apt: %s", why)
        self.reason = why
        lib.pz_mailbox_set_error(self.mb, lib.PZ_BACKEND_ERROR)
        # what still works goes on: a lost KSG101 leaves the KPZ101 to ramp down

    def _first_sample(self, x: float) -> None:
        """A reading (m) from a freshly opened KSG101: posted, and the stuck and jump checks
        start over from it."""
        self._last_reading, self._same = None, 0
        self._last_x, self._prev_x, self._suspect = x, None, None
        lib.pz_mailbox_post(self.mb, x)
        self.counts["samples"] += 1

    def _sample(self, f: codec.Frame) -> None:
        assert self.ksg is not None
        r = codec.decode(f)
        x = codec.reading_to_metres(r.reading, self.ksg.max_travel)
        self._same = self._same + 1 if r.reading == self._last_reading else 0
        self._last_reading = r.reading
        if self.stuck_samples and self._same >= self.stuck_samples:
            self._fail(f"the KSG101 reading is stuck at {x * 1e6:.4f} um "
                       f"({self._same} identical samples)")
            return
        if self._same == 0 and self.reason and self.reason.startswith("the KSG101 reading is stuck"):
            self._clear()                          # it moves again: the fault may be cleared
        # APT has no checksum: a bit error in a reading is a jump no stage makes between two
        # samples.  A sample further than max_jump from the line through the last two is held
        # back until the next one confirms it.
        if self.max_jump and self._last_x is not None:
            pred = self._last_x + (self._last_x - (self._prev_x if self._prev_x is not None
                                                   else self._last_x))
            if abs(x - pred) > self.max_jump and (self._suspect is None
                                                   or abs(x - self._suspect) > self.max_jump):
                self._suspect = x
                self.counts["rejected_jumps"] += 1
                return
        self._suspect = None
        self._prev_x, self._last_x = self._last_x, x
        lib.pz_mailbox_post(self.mb, x)
        self.counts["samples"] += 1

    def _run(self) -> None:
        """Two timed actions a tick, on the loop's own clock (CLOCK_MONOTONIC, ns):
        - write: 0.1 ms after tick k, the voltage tick k left goes to the KPZ101;
        - request: a measured round trip (plus a margin) before tick k+1, the KSG101 is asked
          for a reading, so that the sample tick k+1 reads is fresh.
        Replies are taken whenever they arrive, routed by id.  At most two requests are in
        flight: when the period is close to the round trip, the next request goes out before
        the last reply is in (the link is full duplex; the device answers in order)."""
        t0 = self.loop.t0_ns                       # the loop has ticked: its clock is set
        P = self.loop.period_ns
        offset = 100_000                           # ns after the tick: its voltage is out
        margin = 300_000                           # ns before the tick the sample should be in
        rt_est = (self.budget.ksg_round_trip + 0.3e-3) * 1e9   # ns, refined by measurement
        pending: collections.deque[int] = collections.deque()   # send times in flight, ns
        last_useq = -1
        win_t, win_s, win_w = time.monotonic(), self.counts["samples"], self.counts["writes"]
        next_retry = 0.0
        # a reply not back within twice the round trip (or a tick) is lost: ask again; the
        # loop's stale-sensor fault (apt.timeout) decides when that has gone on too long
        retry_after = int(max(2.0 * self.budget.ksg_round_trip, self.period) * 1e9)
        k = (lib.pz_now_ns() - t0) // P + 1
        t_write = t0 + k * P + offset
        t_req = t0 + k * P - int(rt_est) - margin
        while not self._stop.is_set():
            # wait for the next action, taking whatever arrives meanwhile
            while True:
                now_ns = lib.pz_now_ns()
                left = (min(t_write, t_req) - now_ns) / 1e9
                links = [d.link for d in (self.kpz, self.ksg)
                         if d is not None and d.link.port is not None]
                if left <= 0:
                    break
                if not links:
                    time.sleep(min(left, 0.05))
                    continue
                try:
                    r, _, _ = select.select([li.fd for li in links], [], [], left)
                    for li in links:
                        if li.fd not in r:
                            continue
                        for f in li.read_frames():
                            if li.model == "KSG101" and f.msg_id == MsgId.PZ_GET_TSG_READING:
                                if pending:
                                    rt_est += 0.1 * ((lib.pz_now_ns() - pending.popleft()) - rt_est)
                                self._sample(f)
                            else:
                                self._other_frame(f)
                    self.counts["garbage_bytes"] = sum(
                        d.link.parser.dropped for d in (self.kpz, self.ksg) if d)
                except AptDeviceError as exc:
                    self._lost(exc)
                    pending.clear()
            now_ns = lib.pz_now_ns()
            try:
                if now_ns >= t_write:
                    u, useq = self._take()             # the voltage this tick left
                    if self.kpz is not None:
                        self._drive(u, useq != last_useq)
                        last_useq = useq
                    t_write += P
                if self._zero.is_set() and self.ksg is not None:
                    self._zero.clear()
                    self.ksg.link.send(codec.set_zero())
                if now_ns >= t_req:
                    if self.ksg is not None:
                        while pending and now_ns - pending[0] > retry_after:
                            self.counts["no_reply"] += 1
                            pending.popleft()
                        if len(pending) < 2:
                            self.ksg.link.send(codec.req_tsg_reading())
                            pending.append(lib.pz_now_ns())
                    # the next one: a round trip and the margin before the tick after this
                    k_next = (now_ns + int(rt_est) + margin - t0) // P + 1
                    t_req = t0 + k_next * P - int(min(rt_est, P - margin)) - margin
            except AptDeviceError as exc:
                self._lost(exc)
                pending.clear()
            # fell behind (the process was not scheduled): skip to the present, never burst
            if lib.pz_now_ns() - t_write > P:
                t_write = t0 + ((lib.pz_now_ns() - t0) // P + 1) * P + offset
            now = time.monotonic()
            if (self.kpz is None or self.ksg is None) and now >= next_retry:
                next_retry = now + 0.5
                self._reconnect()
            if now - win_t >= 1.0:
                self._rates = {"sensor_hz": (self.counts["samples"] - win_s) / (now - win_t),
                               "actuator_hz": (self.counts["writes"] - win_w) / (now - win_t),
                               "round_trip_ms": rt_est / 1e6}
                win_t, win_s, win_w = now, self.counts["samples"], self.counts["writes"]

    def _take(self) -> tuple[float, int]:
        u = lib.pz_mailbox_take(self.mb, self._seq)
        return u, int(self._seq[0])

    def _drive(self, u: float, new: bool) -> None:
        """The voltage out; the high-voltage output on only while running (turned on only
        when running without a backend fault) or still ramping down to the safe voltage."""
        assert self.kpz is not None
        running = self.loop.state_code == State.RUNNING
        u = min(max(u, 0.0), self.voltage_limit)
        if running and not self.hv_on and self.reason is None:
            self.kpz.link.send(self.kpz.set_volts_bytes(u))
            self.kpz.enable(True)
            self.hv_on = True
        if new:
            self.kpz.link.send(self.kpz.set_volts_bytes(u))
            self.counts["writes"] += 1
        if self.hv_on and not running and u <= self.safe_u + 1e-6:
            self.kpz.enable(False)
            self.hv_on = False

    def _lost(self, exc: AptDeviceError) -> None:
        """The link `exc` names failed: close it; the other device goes on."""
        for name in ("kpz", "ksg"):
            dev = getattr(self, name)
            if dev is not None and dev.link.model == exc.model:
                dev.link.close()
                setattr(self, name, None)
                if name == "kpz":
                    self.hv_on = False
        self._fail(str(exc))

    def _reconnect(self) -> None:
        """Reopen whatever was lost (the KPZ101 at 0 V, disabled); the loop's fault stays
        until it is cleared."""
        try:
            if self.kpz is None:
                kpz = self._open_kpz()
                kpz.link.send(codec.set_output_volts(0))
                kpz.enable(False)
                self.kpz, self.hv_on = kpz, False
            if self.ksg is None:
                ksg = self._open_ksg()
                x = ksg.read()
                self.ksg = ksg
                self._first_sample(x)
        except (AptDeviceError, OSError) as exc:
            log.debug("apt: reconnect failed: %s", exc)
            return
        self.counts["reconnects"] += 1
        log.warning("apt: devices back (%s, %s); clear the fault to go on",
                    self.kpz.link.path, self.ksg.link.path)
        self._clear()

    def _clear(self) -> None:
        self.reason = None
        lib.pz_mailbox_set_error(self.mb, 0)
