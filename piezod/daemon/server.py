"""The daemon: the C loop in its own thread, ZeroMQ commands (ROUTER) and telemetry (PUB).

The main thread serves sockets with bounded work per poll and never waits for the loop:
handlers answer at once (piezod.daemon.commands), and what must wait for the loop waits in
the serve loop's periodic work.  The loop thread runs in C without the GIL, so nothing here
can delay a tick.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from typing import TYPE_CHECKING, Any, Callable

import zmq

from piezod import core
from piezod.core.rtloop import RtLoop
from piezod.daemon.commands import command_table
from piezod.daemon.commands.controller import check_retune
from piezod.daemon.commands.excite import restore_after_excite
from piezod.daemon.commands.info import build_status
from piezod.daemon.daemon_config import DaemonConfig
from piezod.daemon.dispatch import Dispatcher
from piezod.daemon.events import EventWatcher, HostClock
from piezod.daemon.recorder import Recorder
from piezod.daemon.registry import Registry
from piezod.daemon.runtime_dir import RuntimeLock
from piezod.daemon.sdnotify import Notifier
from piezod.daemon.sockets import Sockets, TelemetryPublisher
from piezod.hw.sim import SimBackend
from piezod.params import PlantOptions, Preset, load_preset

if TYPE_CHECKING:
    from piezod.daemon.commands.controller import Retune
    from piezod.daemon.commands.excite import ExciteRun
    from piezod.hw.base import Backend

__all__ = ["DaemonConfig", "Daemon", "make_backend"]

log = logging.getLogger("piezod")

MAX_SPAN = 150.0         # V: the largest ramp to the safe voltage at shutdown
POLL_S = 0.005           # s a poll waits for requests
POLL_BUSY_S = 0.001      # s while a command is parked or a trajectory waits to start
BATCH = 50               # messages read from a socket a pass (bounded work)


def make_backend(cfg: DaemonConfig, preset: Preset) -> Backend:
    """The apt cubes, or the simulated plant at rest at the safe voltage, output disabled."""
    if cfg.backend == "apt":
        from piezod.hw.apt.backend import AptBackend

        a = cfg.apt
        return AptBackend(a["kpz101"], a["ksg101"], cfg.rate, voltage_limit=a["voltage_limit"],
                          timeout=a["timeout"], latency_timer=a["latency_timer"],
                          safe_u=cfg.loop.safe_u, stuck_samples=a["stuck_samples"],
                          max_jump=a["max_jump"],
                          ramp_rate=cfg.loop.ramp_rate, slew=cfg.loop.envelope.slew)
    x0 = core.curve_eval(preset.plant.curve, cfg.loop.safe_u)
    sensor, actuator = cfg.sim_delays
    opts = PlantOptions(noise_rms=cfg.noise, sensor_delay=sensor * cfg.rate,
                        actuator_delay=actuator * cfg.rate)
    opts.validate()
    plant = core.Plant(preset.plant, opts, cfg.rate, x0=x0, seed=cfg.seed)
    return SimBackend(plant)


class _Watchdog:
    """WATCHDOG=1 at half systemd's interval, and only while the loop's tick advances."""

    def __init__(self, notify: Notifier, loop: RtLoop) -> None:
        self.notify, self.loop = notify, loop
        self.every = notify.watchdog_s / 2 if notify.watchdog_s else None    # s
        self.next = time.monotonic()
        self.tick = -1

    def poll(self, now: float) -> None:
        if self.every is None or now < self.next:
            return
        tick = self.loop.tick
        if tick != self.tick:           # only a loop that advanced is alive
            self.notify.watchdog()
            self.tick = tick
        self.next = now + self.every


class Daemon:
    """Owns the backend, the controller, the loop and the trajectories; `serve()` runs it."""

    def __init__(self, cfg: DaemonConfig) -> None:
        self.cfg = cfg
        self.rate = cfg.rate                                  # Hz
        self.preset = load_preset(cfg.plant)
        self.cp = cfg.controller_params                       # the gains in force
        self.cp.check_rate(self.rate)
        model = load_preset(cfg.model).model if cfg.model else self.preset.model
        self.backend = make_backend(cfg, self.preset)
        x0, u0 = self.backend.configure()
        try:
            self.ctrl = core.Controller(self.cp, model, self.rate, x0, u0)
            self.loop = RtLoop(cfg.loop, self.backend, self.ctrl)
        except Exception:
            self.backend.close()
            raise
        self.registry = Registry()
        self.stats = {"requests": 0, "errors": 0, "dropped": 0, "published": 0,
                      "deduplicated": 0}
        self.commands = command_table(test_hooks=os.environ.get("PIEZOD_TEST_HOOKS") == "1")
        self.dispatch = Dispatcher(self)
        self.retune: Retune | None = None          # gains whose verdict the loop owes
        self.controller_refused: str | None = None  # why the last retune was refused
        self.excite: ExciteRun | None = None       # an excitation whose gains to restore
        self.stopping = False
        self.net: Sockets | None = None
        self.telemetry: TelemetryPublisher | None = None
        self.events: EventWatcher | None = None
        self.clock = HostClock(self.loop)            # daemon time against the host's clocks
        self.recorder = Recorder(self)             # HDF5 recordings from the ring

    # ------------------------------------------------------------------ the loop
    def start_loop(self) -> None:
        """Start the loop thread; once it has ticked (within 5 s), the backend's I/O."""
        self.loop.start()
        if not self.loop.wait_ticking(5.0):
            self.loop.shutdown(hold=False)
            self.loop.join(2.0)
            raise RuntimeError("the control loop did not start ticking within 5 s")
        self.backend.activate(self.loop)

    def stop_loop(self, meanwhile: Callable[[], None] | None = None) -> None:
        """Ramp the output to the safe voltage, end the loop, close the backend; `meanwhile`
        runs every 20 ms of the ramp (telemetry)."""
        self.loop.shutdown(hold=True)
        deadline = time.monotonic() + MAX_SPAN / self.cfg.loop.ramp_rate + 2.0
        while self.loop.alive and time.monotonic() < deadline:
            if meanwhile:
                meanwhile()
            time.sleep(0.02)
        self.loop.join(1.0)
        self.backend.deactivate()
        self.backend.close()

    def refresh(self) -> None:
        """The trajectories' states from the loop's progress (bookkeeping only)."""
        playing, _, done, _ = self.loop.progress()
        self.registry.refresh(playing, done, self.loop.withdrawn_id, self.loop.cut_id)

    def settling(self) -> bool:
        """Whether the loop has yet to take requests made, or to stop a trajectory an abort
        stopped (one in its mailbox, or playing until the hold is taken)."""
        loop = self.loop
        if loop.requests_pending:
            return True
        box = loop.mailbox()
        if box is not None and self.registry.is_held(box[0]):
            return True
        playing, _, done, _ = loop.progress()
        return self.registry.must_hold(playing, done)

    def periodic(self) -> None:
        """Each serve pass: trajectory states; the waiting trajectory to the loop once its
        mailbox is free; a hold for one an abort stopped; the retune verdict; the gains
        back after an excitation."""
        loop, reg = self.loop, self.registry
        self.refresh()
        t = reg.handoff(lambda t: loop.queue(t.x, t.v, t.a, t.start_tick, t.id,
                                                  t.on_target))
        if t is not None and t.start_tick is not None and loop.tick > t.start_tick:
            log.warning("trajectory %d reached the loop %d ticks after its start tick",
                        t.id, loop.tick - t.start_tick)
        playing, _, done, _ = loop.progress()
        if reg.must_hold(playing, done):
            loop.hold()
        check_retune(self)
        restore_after_excite(self)
        self.recorder.feed()

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        return build_status(self)

    def status_line(self) -> str:
        """One line for systemd's STATUS=: state, rate, jitter, controller, clients, fault."""
        t = self.loop.timing()
        n = self.dispatch.recent_clients(time.monotonic())
        return (f"{self.loop.state}, {self.rate:g} Hz, jitter p99 {t['p99_us']:.0f} us, "
                f"{t['misses']} missed, {self.cp.kind}, {n} client{'s' if n != 1 else ''}, "
                f"fault: {self.loop.fault or 'none'}")

    # ------------------------------------------------------------------ serving
    def serve(self, on_ready: Callable[[], None] | None = None,
              lock: RuntimeLock | None = None, net: Sockets | None = None) -> int:
        """Run until SIGTERM/SIGINT or `shutdown`; ramps the output down, returns 0.

        Under systemd: READY=1 once the sockets are bound and the loop has ticked, STATUS=
        with every status publication, WATCHDOG=1 only while the loop advances, STOPPING=1
        at shutdown.  `lock`: the runtime directory's, if already taken; `net`: the sockets,
        if already bound (`piezod run` does both before the backend opens)."""
        notify = Notifier()
        try:
            if lock is None:          # `piezod run` takes it before the backend opens
                lock = RuntimeLock(self.cfg.runtime_dir)
            self.net = net if net is not None else Sockets(self.cfg)
            self.telemetry = TelemetryPublisher(self.loop, self.net, self.stats, self.rate)
            self.start_loop()
            self.events = EventWatcher(self.loop, self.registry, self.net, self.clock,
                                       self.rate)
        except BaseException:
            if self.net is not None:
                self.net.close()
            self.backend.close()
            if lock is not None:
                lock.release()
            raise
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: setattr(self, "stopping", True))
        if on_ready:
            on_ready()
        notify.ready(self.status_line())
        try:
            self._serve_until_stopped(notify)
        finally:
            self._shut_down(notify)
            lock.release()
        return 0 if not self.loop.alive else 1

    def _serve_until_stopped(self, notify: Notifier) -> None:
        assert self.net is not None and self.telemetry is not None and self.events is not None
        poller = zmq.Poller()
        for r in self.net.routers:
            poller.register(r, zmq.POLLIN)
        watchdog = _Watchdog(notify, self.loop)
        next_tel = next_status = time.monotonic()
        while not self.stopping and self.loop.alive:
            busy = (self.dispatch.parked or self.registry.waiting is not None
                    or self.loop.mailbox() is not None)
            events = dict(poller.poll(timeout=1e3 * (POLL_BUSY_S if busy else POLL_S)))
            self.periodic()
            self.events.poll()
            self.dispatch.run_parked()
            for r in self.net.routers:
                if r in events:
                    self._read(r)
            now = time.monotonic()
            if now >= next_tel:
                self.telemetry.publish()
                next_tel = now + 1.0 / self.cfg.telemetry_hz
            if now >= next_status:
                self.net.publish_status(self.status())
                notify.status(self.status_line())
                next_status = now + 1.0 / self.cfg.status_hz
            watchdog.poll(now)

    def _read(self, sock: Any) -> None:
        for _ in range(BATCH):
            try:
                frames = sock.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            self.dispatch.handle(sock, frames)

    def _shut_down(self, notify: Notifier) -> None:
        """Ramp down with telemetry flowing, then the last status, then close the sockets."""
        assert self.net is not None and self.telemetry is not None
        notify.stopping(f"stopping: ramping the output to {self.cfg.loop.safe_u:g} V")
        why = "the daemon is shutting down"
        self.dispatch.refuse_parked(why)
        self.dispatch.closing = why       # during the ramp: state changes BUSY, the rest served

        def meanwhile() -> None:
            assert self.telemetry is not None and self.net is not None
            self.telemetry.publish()
            if self.events is not None:
                self.refresh()
                self.events.poll()
            self.recorder.feed()
            for r in self.net.routers:
                self._read(r)

        self.stop_loop(meanwhile=meanwhile)
        self.recorder.close()         # the rows up to the loop's last, the file closed
        self.telemetry.publish()
        if self.events is not None:
            self.refresh()
            self.events.poll()
        try:
            self.net.publish_status(self.status())
        except zmq.ZMQError:
            pass
        time.sleep(0.05)            # let the last telemetry leave
        self.net.close()
        notify.close()
