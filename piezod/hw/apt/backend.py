"""The `apt` backend: KPZ101 + KSG101 over two serial links, pipelined beside the C loop.

The C loop never waits on the links.  It reads the newest gauge sample from a mailbox and
leaves its voltage there (piezod.core.mailbox).  An I/O thread serves the links on the
loop's own schedule (see _serve):
- 0.1 ms after tick k it sends the voltage tick k computed to the KPZ101, and posts the
  voltage the output is then at (HvOutput): outside closed loop the loop ramps from it;
- a measured round trip (plus a margin) before a tick it asks the KSG101 for a reading,
  and posts the reply when it arrives, so that tick reads a fresh sample (ReadingPipeline);
  the reading goes with the instant it was taken, estimated from its request's send time
  (SampleClock, piezod.hw.apt.timing), which the loop turns into the sample's age.
Each reading passes the stuck and jump checks first (SampleFilter), and the share of
replies seen corrupted is watched (Plausibility).  The status reports the loop's delays over
the links, as `delays()` gives them to the daemon: each sample's age at the tick that first
reads it (AgeMeter) and the time from a tick to its voltage applied (DelayMeter).

The loop rate must leave room for a round trip every two ticks (two requests in flight),
and for a reply a tick on the KSG101's reply wire (LinkBudget); a faster rate is refused at
start.  A tick that finds no new sample holds the last one.  `apt.timeout` worth of ticks
in a row without one is a stale-sensor fault.

Faults (the loop then ramps the output to the safe voltage on what is still reachable):
- a link that fails to read or write (unplugged), or any exception in the I/O thread's work
  for a device: counted (`io_errors`), and that device's link closed as lost;
- a device that stops answering (stale sensor);
- a reading that stops changing for `stuck_samples` samples (SampleFilter);
- more than IMPLAUSIBLE_SHARE of the last second of KSG101 replies seen corrupted.
A lost device is reopened on a thread of its own (Reopener: at once, then every 0.5 s, with
the same checks), so the KPZ101's writes never wait behind the other device's reconnect.  A
reopened KPZ101 is taken as it is found, its output read back and posted.  The output is not
enabled again until the fault is cleared and the output enabled.

A KPZ101 found enabled, at start or on a reconnect, stays enabled at its voltage while the
loop (idle or in fault) ramps it to the safe voltage; there it is disabled (HvOutput).

Should the I/O thread itself die (a bug), its last act sets the backend error (the loop
faults, for good) and ramps the KPZ101 down at the ramp rate and disables it; the status
then says `io_thread: "dead: <reason>"`.
"""

from __future__ import annotations

import collections
import logging
import select
import threading
import time
from typing import Any, Callable

from piezod.core.mailbox import BACKEND_ERROR, Mailbox, now_ns
from piezod.core.rtloop import State
from piezod.hw.apt import codec
from piezod.hw.apt.codec import MsgId
from piezod.hw.apt.connect import Connector, Reopener, make_link
from piezod.hw.apt.devices import AptDeviceError, AptLink, Kpz101, Ksg101, OutputState
from piezod.hw.apt.link_budget import LinkBudget
from piezod.hw.apt.output import HvOutput
from piezod.hw.apt.pipeline import RateMeter, ReadingPipeline
from piezod.hw.apt.sample_filter import (PLAUSIBILITY_WINDOW, Plausibility, SampleFilter,
                                         Verdict)
from piezod.hw.apt.timing import WRITE_OFFSET, AgeMeter, DelayMeter, SampleClock, summary
from piezod.hw.base import Backend

__all__ = ["AptBackend"]

log = logging.getLogger("piezod.hw.apt")

STUCK = "the KSG101 reading is stuck"
IMPLAUSIBLE = "the KSG101 readings are implausible"
DEAD = "the apt I/O thread died"
MODELS = ("KPZ101", "KSG101")
RAMP_RATE = 300.0            # V/s, the configuration's default safety.ramp_rate
ERROR_LOG_EVERY = 100        # after the first few, one io_errors log line per this many
DELAY_WINDOW = 1.0           # s of samples and writes the status's delays are taken over
SAMPLE_LOG = 4096            # readings kept with their timing (sample_log)


class AptBackend(Backend):
    name = "apt"
    has_zero = True

    def __init__(self, kpz: str, ksg: str, rate: float, voltage_limit: float = 150.0,
                 timeout: float = 0.05, latency_timer: float = 1e-3, safe_u: float = 0.0,
                 stuck_samples: int = 500, baud: float = 115200.0,
                 max_jump: float = 0.5e-6, ramp_rate: float = RAMP_RATE,
                 slew: float = float("inf")) -> None:
        self.budget = LinkBudget(baud=baud, latency_timer=latency_timer)
        self.budget.check(rate)
        self.rate, self.period = rate, 1.0 / rate
        self.voltage_limit, self.timeout, self.safe_u = voltage_limit, timeout, safe_u
        self.ramp_rate = min(ramp_rate, slew)   # V/s: the loop's ramp, within its slew
        self.filter = SampleFilter(stuck_samples, max_jump)
        self.plausibility = Plausibility(max(1, round(PLAUSIBILITY_WINDOW * rate)))
        self.connector = Connector(kpz, ksg, voltage_limit, timeout, self._other_frame)
        self.reopener = Reopener(self.connector, self._reopen_error)
        self.mailbox = Mailbox(stale_limit=max(3, int(timeout * rate + 0.999)))
        self.c_read, self.c_write, self.c_ctx = (self.mailbox.c_read, self.mailbox.c_write,
                                                 self.mailbox.c_ctx)
        self.c_readback = self.mailbox.c_readback
        self.c_sample_time = self.mailbox.c_sample_time
        self.kpz: Kpz101 | None = None
        self.ksg: Ksg101 | None = None
        self.reason: str | None = None
        self.output = HvOutput(voltage_limit, safe_u, self.mailbox.post_actual,
                               ramp_step=self.ramp_rate * self.period,
                               slew_step=slew * self.period)
        self.loop: Any = None
        self.io_thread = "not started"           # "running", "stopped" or "dead: <reason>"
        self.last_io_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts = {"samples": 0, "writes": 0, "no_reply": 0, "unrequested": 0,
                       "reconnects": 0, "garbage_bytes": 0, "io_errors": 0,
                       "late_requests": 0}
        self._rates: dict[str, float] = {"sensor_hz": 0.0, "actuator_hz": 0.0}
        self._zero = threading.Event()
        self.pipeline = ReadingPipeline(self.budget, self.period)
        self.clock = SampleClock(self.budget)
        keep = max(1, round(DELAY_WINDOW * rate))
        self.ages = AgeMeter(keep)
        self.delay_meter = DelayMeter(self.budget, keep)
        self._delays: dict[str, Any] = summary(self.ages, self.delay_meter, 1)
        # the last readings with their timing, ns: (reading code, request sent, reply
        # arrived, sample time estimated); for tests and benchmarks
        self.sample_log: collections.deque[tuple[int, int, int, int]] = \
            collections.deque(maxlen=SAMPLE_LOG)
        self._meter = RateMeter()
        self._ksg_runs = 0                       # the KSG101 parser's garbage runs, seen
        self._deferred = False                   # a request waiting for a place in flight

    # ------------------------------------------------------------------ set-up
    _link = staticmethod(make_link)                # `piezod safe-off` opens its link with it

    @property
    def notes(self) -> list[str]:
        return self.connector.notes

    def configure(self) -> tuple[float, float]:
        """Open and check both devices; the present position (m) and output voltage (V).

        A KPZ101 output found enabled stays enabled at its voltage, which is posted as the
        voltage the device is at: the loop, idle at start, ramps it to the safe voltage."""
        kpz, out = self.connector.open_kpz()
        try:
            ksg, x0 = self.connector.open_ksg()
        except BaseException:
            kpz.link.close()
            raise
        self.kpz, self.ksg = kpz, ksg
        self.output.found(out)
        if out.enabled:
            log.warning("apt: the KPZ101's output was left enabled at %.3f V: taken over "
                        "there, the loop ramps it to the safe voltage", out.volts)
        self._first_sample(x0)
        for n in self.notes:
            log.info("apt: %s", n)
        return x0, self.output.volts

    def activate(self, loop: Any) -> None:
        self.loop = loop
        self.io_thread = "running"
        self._thread = threading.Thread(target=self._run, name="piezod-apt", daemon=True)
        self._thread.start()
        self.reopener.start()

    def deactivate(self) -> None:
        """After the loop has stopped: the output at the safe voltage (ramped there, should
        the loop have stopped short of it) and disabled."""
        self._stop.set()
        if self._thread:
            self._thread.join(2.0)
        self.reopener.stop()
        if self.kpz and self.kpz.link.port is not None and not self.io_thread.startswith("dead"):
            try:
                self.output.ramp_down(self.kpz, self.ramp_rate, self.period)
            except Exception as exc:
                log.warning("apt: could not make the output safe at shutdown: %s", exc)

    def close(self) -> None:
        """Close the links; an output still enabled (taken over, and the loop never ran or
        never got to ramp it) is first ramped down and disabled here (blocking)."""
        kpz = self.kpz
        if kpz is not None and kpz.link.port is not None and self.output.on:
            try:
                log.warning("apt: the KPZ101 output is still enabled at %.3f V: ramping it "
                            "down before closing", self.output.volts)
                self.output.ramp_down(kpz, self.ramp_rate, self.period)
            except Exception as exc:
                log.critical("apt: could not ramp the KPZ101 down (%s): run `piezod safe-off`",
                             exc)
        for dev in (self.kpz, self.ksg):
            if dev is not None:
                dev.link.close()

    def serials(self) -> dict[str, int] | None:
        """The serials the cubes reported at start-up (HW_GET_INFO), by model."""
        return {name: dev.link.info.serial for name, dev in (("kpz101", self.kpz),
                                                              ("ksg101", self.ksg))
                if dev is not None and dev.link.info is not None} or None

    def status(self) -> dict[str, Any]:
        return {"name": "apt", "kpz101": self.kpz.link.path if self.kpz else None,
                "ksg101": self.ksg.link.path if self.ksg else None,
                "connected": self.kpz is not None and self.ksg is not None,
                "output_enabled": self.output.on, "output_volts": self.output.volts,
                "error": self.reason, "io_thread": self.io_thread,
                "connect_thread": self.reopener.state,
                "last_io_error": self.last_io_error,
                "link_bound_hz": self.budget.max_rate, **self._rates, **self.counts,
                "rejected_jumps": self.filter.rejected_jumps,
                "corrupt_replies": self.plausibility.total_bad, **self._delays,
                "loop_clock": ({"t0_ns": self.loop.t0_ns, "period_ns": self.loop.period_ns}
                               if self.loop is not None else None),
                "notes": self.notes}

    def delays(self) -> dict[str, float] | None:
        """The loop's delays over the links, as measured over the last DELAY_WINDOW:
        "sample_age_s", the median age (s) of a sample at the tick that first reads it, and
        "actuator_delay_s", the median time (s) from a tick to its voltage applied by the
        KPZ101 (the firmware's part a guess: timing.KPZ_APPLY_GUESS).  None until both are
        known (timing.MIN_SAMPLES of each; about a second after the loop starts)."""
        d = self._delays
        if d["sample_age"] is None or d["actuator_delay"] is None:
            return None
        return {"sample_age_s": d["sample_age"]["p50_ms"] * 1e-3,
                "actuator_delay_s": d["actuator_delay"]["ms"] * 1e-3}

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
        if self.reason is None or not self.reason.startswith(DEAD):
            self.reason = why
        self.mailbox.set_error(BACKEND_ERROR)

    def _clear(self) -> None:
        if self.reason and self.reason.startswith(DEAD):
            return
        self.reason = None
        self.mailbox.set_error(0)

    def _lost(self, model: str, why: str) -> None:
        """The link of `model` failed: close it and have it reopened; the other device goes
        on."""
        name = "kpz" if model == "KPZ101" else "ksg"
        dev = getattr(self, name)
        if dev is not None:
            dev.link.close()
            setattr(self, name, None)
            if name == "kpz":
                self.output.lost()
            else:
                self.pipeline.clear()
        self.reopener.want(model)
        self._fail(why)

    def _io_error(self, model: str | None, exc: BaseException) -> None:
        """An exception that is not a link's own failure (termios.error, OSError, ValueError,
        a bug), in the work for `model` (None: for both links, as in a select over both):
        counted, and that link handled as lost."""
        self.counts["io_errors"] += 1
        where = model or "KPZ101 and KSG101"
        self.last_io_error = f"{where}: {type(exc).__name__}: {exc}"
        n = self.counts["io_errors"]
        if n <= 3 or n % ERROR_LOG_EVERY == 0:
            log.error("apt: I/O error %d (%s); the link is closed and reopened", n,
                      self.last_io_error, exc_info=n <= 3)
        for m in ([model] if model else MODELS):
            self._lost(m, f"{m}: I/O error ({type(exc).__name__}: {exc})")

    def _reopen_error(self, model: str, exc: BaseException) -> None:
        """An exception other than AptDeviceError while reopening (on the Reopener's
        thread): counted; it tries again."""
        self.counts["io_errors"] += 1
        self.last_io_error = f"{model} (reopening): {type(exc).__name__}: {exc}"
        log.warning("apt: reopening the %s: %s: %s; trying again", model,
                    type(exc).__name__, exc)

    def _guard(self, model: str | None, fn: Callable[..., Any], *args: Any) -> None:
        """fn(*args), the I/O thread's work for `model`: whatever it raises is a lost link."""
        try:
            fn(*args)
        except AptDeviceError as exc:
            self._lost(exc.model or model or "KSG101", str(exc))
        except Exception as exc:
            self._io_error(model, exc)

    def _install(self, model: str, dev: Kpz101 | Ksg101, found: Any) -> None:
        """A device the Reopener has opened, taken over by the I/O thread: the KPZ101 as it
        was found (its voltage posted, so the loop ramps from it), the KSG101 with its
        first reading."""
        if model == "KPZ101":
            assert isinstance(dev, Kpz101) and isinstance(found, OutputState)
            self.kpz = dev
            self.output.found(found)
            state = f"enabled at {found.volts:.3f} V" if found.enabled else "disabled"
            log.warning("apt: KPZ101 back (%s), its output %s", dev.link.path, state)
        else:
            assert isinstance(dev, Ksg101)
            self.ksg = dev
            self._first_sample(float(found))
            log.warning("apt: KSG101 back (%s)", dev.link.path)
        self.counts["reconnects"] += 1
        if self.kpz is not None and self.ksg is not None:
            log.warning("apt: both devices back; clear the fault to go on")
            self._clear()

    # ------------------------------------------------------------------ samples
    def _other_frame(self, f: codec.Frame) -> None:
        """A frame nobody waits for (GET_INPUTVOLTSSRC after an enable, status, device
        responses, which AptLink logs): counted, never taken for a reply."""
        self.counts["unrequested"] += 1

    def _first_sample(self, x: float) -> None:
        """A reading (m) from a freshly opened KSG101: posted, and the checks start over."""
        self.filter.restart(x)
        self._ksg_runs = self.ksg.link.parser.runs if isinstance(self.ksg, Ksg101) else 0
        self.mailbox.post(x)
        self.counts["samples"] += 1

    def _sample(self, f: codec.Frame, t_ns: int = 0) -> int:
        """A reading taken at t_ns (CLOCK_MONOTONIC ns; 0: unknown): posted with it if the
        filter accepts it; a stuck one faults, and one that moves again clears that fault.
        Its code."""
        assert self.ksg is not None
        code = codec.decode(f).reading
        x = codec.reading_to_metres(code, self.ksg.max_travel)
        verdict = self.filter.check(x)
        self._plausible(verdict is Verdict.HOLD)
        if verdict is Verdict.STUCK:
            self._fail(f"{STUCK} at {x * 1e6:.4f} um "
                       f"({self.filter.stuck_streak} identical samples)")
            return code
        if self.filter.moving and self.reason and self.reason.startswith(STUCK):
            self._clear()                          # it moves again: the fault may be cleared
        if verdict is Verdict.ACCEPT:
            self.mailbox.post(x, t_ns)
            self.ages.posted(t_ns, now_ns())
            self.counts["samples"] += 1
        return code

    def _plausible(self, bad: bool) -> None:
        """One KSG101 reply judged (a reading held back or a garbled frame is bad): more
        than the allowed share of the last second's replies faults; back under it, the
        fault may be cleared."""
        p = self.plausibility
        p.note(bad)
        if p.implausible:
            self._fail(f"{IMPLAUSIBLE}: {p.bad} of {p.seen} rejected in the last "
                       f"{PLAUSIBILITY_WINDOW:g} s (more than {p.limit:.0%})")
        elif self.reason and self.reason.startswith(IMPLAUSIBLE):
            self._clear()

    # ------------------------------------------------------------------ the I/O thread
    def _run(self) -> None:
        """The I/O thread: _serve until stopped.  Nothing it meets in its work kills it
        (_guard); should it die anyway (a bug), its last act is _died."""
        try:
            self._serve()
        except BaseException as exc:
            self._died(f"{type(exc).__name__}: {exc}")
            raise
        if self._stop.is_set():
            self.io_thread = "stopped"
        else:
            self._died("it returned")

    def _died(self, why: str) -> None:
        """The I/O thread is ending on an exception: the loop faults for good (the backend
        error stays set), and the KPZ101, if it can still be written, is ramped down from
        its last voltage at the ramp rate and disabled, here (blocking)."""
        self.io_thread = f"dead: {why}"
        self._fail(f"{DEAD} ({why}); restart the daemon")
        log.critical("apt: %s", self.reason)
        kpz = self.kpz
        if kpz is None or kpz.link.port is None:
            return
        try:
            self.output.ramp_down(kpz, self.ramp_rate, self.period)
            log.warning("apt: the KPZ101 output is ramped down and disabled")
        except Exception as exc:
            log.critical("apt: could not ramp the KPZ101 down (%s): run `piezod safe-off`", exc)

    def _serve(self) -> None:
        """Two timed actions a tick, on the loop's own clock (CLOCK_MONOTONIC, ns):
        - write: WRITE_OFFSET after tick k, the voltage tick k left goes to the KPZ101;
        - request: when the pipeline says, the KSG101 is asked for a reading, so that the
          sample tick k+1 reads is fresh.
        Replies are taken whenever they arrive, routed by id (_serve_until).  Each action
        runs under _guard: what it raises is counted and closes that device's link."""
        t0 = self.loop.t0_ns                       # the loop has ticked: its clock is set
        P = self.loop.period_ns
        pipe = self.pipeline
        last_useq = [-1]
        self._meter.update(time.monotonic(), self._io_counts())
        k = (now_ns() - t0) // P + 1
        t_write = t0 + k * P + WRITE_OFFSET
        t_req = pipe.first_request(t0 + k * P)
        self.ages.clock(t0, P)
        # the truth again: between configure's posting and now the loop has gone on from
        # its own voltage, and nothing has been written since
        self.mailbox.post_actual(self.output.volts, not self.output.on)

        def write(kpz: Kpz101, u: float, useq: int, tick: int) -> None:
            running = self.loop.state_code == State.RUNNING
            new = useq != last_useq[0]
            last_useq[0] = useq
            if self.output.drive(kpz, u, new, running, self.reason is not None):
                self.counts["writes"] += 1
                self.delay_meter.written(tick, now_ns())

        def request(ksg: Ksg101, now: int) -> None:
            self.counts["no_reply"] += pipe.expire(now)
            # with MAX_IN_FLIGHT out, the request waits for the next reply (_read), which
            # frees a place; by the next request's time it is given up
            self._deferred = not pipe.can_send
            if not self._deferred:
                self._ask(ksg)

        while not self._stop.is_set():
            self._serve_until(min(t_write, t_req))
            now = now_ns()
            if now >= t_write:
                u, useq = self.mailbox.take()      # the voltage this tick left
                if self.kpz is not None:
                    self._guard("KPZ101", write, self.kpz, u, useq, t_write - WRITE_OFFSET)
                t_write += P
            if self._zero.is_set() and self.ksg is not None:
                self._zero.clear()
                self._guard("KSG101", self.ksg.zero)
            if now >= t_req:
                if self.ksg is not None:
                    self._guard("KSG101", request, self.ksg, now)
                t_req = pipe.next_request(now, t0, P)
            # fell behind (the process was not scheduled): skip to the present, never burst
            if now_ns() - t_write > P:
                t_write = t0 + ((now_ns() - t0) // P + 1) * P + WRITE_OFFSET
            self._guard(None, self._housekeeping, time.monotonic())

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
            except Exception as exc:               # a closed fd (EBADF, ValueError)
                self._io_error(None if len(links) > 1 else links[0].model, exc)
                continue
            for li in links:
                if li.port is not None and li.fd in r:
                    self._guard(li.model, self._read, li)
            self.counts["garbage_bytes"] = sum(
                d.link.parser.dropped for d in (self.kpz, self.ksg) if d)

    def _ask(self, ksg: Ksg101) -> None:
        """Ask the KSG101 for a reading, its send time and sample time to the pipeline."""
        t_send = now_ns()                          # just before the write: not yet sent
        ksg.link.send(codec.req_tsg_reading())
        self.pipeline.sent(t_send, self.clock.sent(t_send))

    def _read(self, li: AptLink) -> None:
        """The frames one link has: readings to the filter (timing the round trip), the
        rest counted; on the KSG101's link, each run of garbage is a reply seen corrupted."""
        t_arr = now_ns()                           # before the read: the replies are in
        frames = li.read_frames()
        if li.model == "KSG101":
            runs = li.parser.runs
            for _ in range(runs - self._ksg_runs):
                self._plausible(True)
            self._ksg_runs = runs
        readings = []
        for f in frames:
            if li.model == "KSG101" and f.msg_id == MsgId.PZ_GET_TSG_READING:
                readings.append(f)
            else:
                self._other_frame(f)
        if not readings:
            return
        reqs = self.pipeline.replied(t_arr, len(readings))
        for f, req in zip(readings, reqs):
            t_send, t_est = req if req is not None else (0, 0)
            t_ns = self.clock.taken(t_est, t_arr)
            code = self._sample(f, t_ns)
            self.sample_log.append((code, t_send, t_arr, t_ns))
        if self._deferred and self.pipeline.can_send and self.ksg is not None:
            self._deferred = False
            self.counts["late_requests"] += 1
            self._ask(self.ksg)

    def _io_counts(self) -> dict[str, int]:
        return {"sensor_hz": self.counts["samples"], "actuator_hz": self.counts["writes"]}

    def _housekeeping(self, now: float) -> None:
        """Once a loop pass (time.monotonic()): take over what the Reopener has opened, and
        the rates over one-second windows."""
        for model, dev, found in self.reopener.ready():
            self._guard(model, self._install, model, dev, found)
        self.ages.flush(now_ns())
        rates = self._meter.update(now, self._io_counts())
        if rates is not None:
            self._rates = {**rates, "round_trip_ms": self.pipeline.rt_est / 1e6,
                           "request_lead_ms": self.pipeline.lead / 1e6}
            self._delays = summary(self.ages, self.delay_meter, self.loop.period_ns)
