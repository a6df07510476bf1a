"""The daemon: the C loop in its own thread, ZeroMQ commands (ROUTER) and telemetry (PUB).

The main thread serves sockets with bounded work per poll; the loop thread runs in C
without the GIL, so nothing here can delay a tick.
"""

from __future__ import annotations

import collections
import dataclasses
import fcntl
import logging
import os
import signal
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import msgpack
import numpy as np
import zmq

from piezod import __version__, core, references
from piezod.gains import default_gains
from piezod.hw.apt.devices import AptDeviceError
from piezod.hw.sim import SimBackend
from piezod.core.rtloop import LoopConfig, RtLoop
from piezod.records import RECORD_FIELDS
from piezod.params import CONTROLLER_KINDS, ControllerParams, ParamError, PlantOptions, load_preset
from piezod.daemon.sdnotify import Notifier
from piezod.paths import default_runtime_dir, endpoints
from piezod.protocol import (PROTOCOL_VERSION, MAX_MESSAGE, Code, ProtocolError, array_frame,
                             decode_request, encode_reply, frame_array, is_loopback)
from piezod.trajectory import Limits, TrajectoryError, move_profile, stop_profile, validate

if TYPE_CHECKING:
    from piezod.daemon.config import Config

__all__ = ["DaemonConfig", "Daemon"]

log = logging.getLogger("piezod")


@dataclass
class DaemonConfig:
    runtime_dir: Path
    rate: float = 1000.0                 # Hz
    plant: str = "pk4fyc2"
    controller: str = "smcpe-pid"
    noise: float = 2e-9                  # sensor noise of the simulated plant, m RMS
    seed: int = 0
    safe_u: float = 0.0                  # V
    ramp_rate: float = 300.0             # V/s
    telemetry_hz: float = 20.0           # batches per second
    status_hz: float = 2.0
    start_lead: float = 0.02             # s between a command and the tick a move starts at
    limits: Limits = dataclasses.field(default_factory=Limits)
    loop: LoopConfig | None = None
    name: str = "piezod"
    model: str | None = None             # the controller's nominal model; None = the plant's preset
    controller_params: ControllerParams | None = None   # None = the preset's gains for `controller`
    backend: str = "sim"                 # "sim" or "apt"
    apt: dict[str, Any] = dataclasses.field(default_factory=dict)   # the [apt] table, SI
    tcp_command: str = ""                # extra TCP endpoints ("" = ipc only)
    tcp_telemetry: str = ""
    curve_secret_key: str = ""           # zmq.auth secret key file of the server
    curve_clients: str = ""              # directory of authorised client public keys

    @classmethod
    def from_config(cls, cfg: "Config") -> "DaemonConfig":
        """From a validated configuration file (piezod.daemon.config), SI units throughout."""
        v = cfg.values
        d, sim, safe, rt, tel = v["daemon"], v["sim"], v["safety"], v["realtime"], v["telemetry"]
        loop = LoopConfig(rate=d["rate"], overrun_limit=safe["overrun_limit"],
                          x_min=safe["sensor_min"], x_max=safe["sensor_max"],
                          safe_u=safe["safe_voltage"], ramp_rate=safe["ramp_rate"],
                          ring_seconds=tel["ring"], rt_priority=rt["priority"],
                          rt_mlock=rt["mlock"], rt_cpu=rt["cpu"], spin=rt["spin"],
                          keep_awake=rt["keep_awake"])
        return cls(runtime_dir=Path(d["runtime_dir"]) if d["runtime_dir"] else default_runtime_dir(),
                   rate=d["rate"], plant=sim["plant"], controller=cfg.controller.kind,
                   noise=sim["noise"], seed=sim["seed"], safe_u=safe["safe_voltage"],
                   ramp_rate=safe["ramp_rate"], telemetry_hz=tel["rate"],
                   status_hz=tel["status_rate"], limits=cfg.limits, loop=loop, name=d["name"],
                   model=v["model"]["file"] or None, controller_params=cfg.controller,
                   backend=d["backend"], apt=dict(v["apt"]),
                   tcp_command=v["endpoints"]["tcp_command"],
                   tcp_telemetry=v["endpoints"]["tcp_telemetry"],
                   curve_secret_key=v["endpoints"]["curve_secret_key"],
                   curve_clients=v["endpoints"]["curve_clients"])


class Daemon:
    def __init__(self, cfg: DaemonConfig) -> None:
        self.cfg = cfg
        self.rate = cfg.rate
        preset = load_preset(cfg.plant)
        self.preset = preset
        if cfg.controller not in CONTROLLER_KINDS:
            raise ParamError(f"controller must be one of {', '.join(CONTROLLER_KINDS)}")
        self.cp = (cfg.controller_params or preset.gains.get(cfg.controller)
                   or default_gains(cfg.controller))
        self.cp.check_rate(cfg.rate)
        model = load_preset(cfg.model).model if cfg.model else preset.model
        lc = cfg.loop or LoopConfig(rate=cfg.rate, safe_u=cfg.safe_u, ramp_rate=cfg.ramp_rate)
        if cfg.backend == "apt":
            from piezod.hw.apt.backend import AptBackend

            a = cfg.apt
            self.backend = AptBackend(a["kpz101"], a["ksg101"], cfg.rate,
                                      voltage_limit=a["voltage_limit"], timeout=a["timeout"],
                                      latency_timer=a["latency_timer"], safe_u=cfg.safe_u,
                                      stuck_samples=a["stuck_samples"], max_jump=a["max_jump"])
        else:
            # the simulated actuator starts at rest at the safe voltage, output disabled
            x0 = core.curve_eval(preset.plant.curve, cfg.safe_u)
            plant = core.Plant(preset.plant, PlantOptions(noise_rms=cfg.noise), cfg.rate,
                               x0=x0, seed=cfg.seed)
            self.backend = SimBackend(plant)
        x0, u0 = self.backend.configure()
        try:
            self.ctrl = core.Controller(self.cp, model, cfg.rate, x0, u0)
            self.loop = RtLoop(lc, self.backend, self.ctrl)
        except Exception:
            self.backend.close()
            raise
        self.trajs: dict[int, dict[str, Any]] = {}
        self.next_id = 1
        self.replies: collections.OrderedDict[tuple[bytes, Any], list[bytes]] = collections.OrderedDict()
        self.stats = {"requests": 0, "errors": 0, "dropped": 0, "published": 0, "deduplicated": 0}
        self.clients: dict[bytes, float] = {}
        self._stop = False
        self._lock_fd: int | None = None
        self.handlers: dict[str, Callable[[dict[str, Any], list[bytes]], Any]] = {
            "hello": self.c_hello, "describe": self.c_hello, "status": self.c_status,
            "get_controller": self.c_get_controller, "set_controller": self.c_set_controller,
            "move_to": self.c_move_to, "stop": self.c_stop, "abort": self.c_abort,
            "load_trajectory": self.c_load_trajectory, "start_trajectory": self.c_start_trajectory,
            "cancel_trajectory": self.c_cancel_trajectory,
            "trajectory_status": self.c_trajectory_status,
            "enable_output": self.c_enable, "disable_output": self.c_disable,
            "clear_fault": self.c_clear_fault, "snapshot": self.c_snapshot,
            "shutdown": self.c_shutdown, "zero_sensor": self.c_zero_sensor,
            "excite": self.c_excite,
        }
        if os.environ.get("PIEZOD_TEST_HOOKS") == "1":
            # fault injection for the test suite only: never on in a service
            self.handlers["debug_stall"] = self.c_debug_stall

    # ------------------------------------------------------------------ set-up
    def _take_runtime_dir(self) -> None:
        d = self.cfg.runtime_dir
        d.mkdir(parents=True, exist_ok=True)
        fd = os.open(d / "piezod.lock", os.O_RDWR | os.O_CREAT, 0o660)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RuntimeError(f"another piezod holds {d} (lock {d / 'piezod.lock'})") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd

    def bind(self) -> None:
        self._take_runtime_dir()
        self.ctx = zmq.Context()
        cmd_ep, tel_ep = endpoints(self.cfg.runtime_dir)
        self.router = self._router(cmd_ep)
        self.pub = self._pub(tel_ep)
        for ep in (cmd_ep, tel_ep):
            os.chmod(ep[len("ipc://"):], stat.S_IRUSR | stat.S_IWUSR | stat.S_IRGRP | stat.S_IWGRP)
        self.routers, self.pubs = [self.router], [self.pub]
        cfg = self.cfg
        if cfg.tcp_command or cfg.tcp_telemetry:
            curve = None
            if cfg.curve_secret_key:
                curve = self._start_curve()
            for ep in (cfg.tcp_command, cfg.tcp_telemetry):
                if ep and not is_loopback(ep) and curve is None:
                    raise RuntimeError(f"refusing to bind {ep} without CURVE: set "
                                       f"endpoints.curve_secret_key and endpoints.curve_clients")
            if cfg.tcp_command:
                self.routers.append(self._router(cfg.tcp_command, curve))
            if cfg.tcp_telemetry:
                self.pubs.append(self._pub(cfg.tcp_telemetry, curve))

    def _start_curve(self) -> tuple[bytes, bytes]:
        from zmq.auth import load_certificate
        from zmq.auth.thread import ThreadAuthenticator

        path = os.path.expandvars(self.cfg.curve_secret_key)
        public, secret = load_certificate(path)
        if not secret:
            raise RuntimeError(f"{path} holds no secret key")
        clients = os.path.expandvars(self.cfg.curve_clients)
        if not clients or not os.path.isdir(clients):
            raise RuntimeError(f"endpoints.curve_clients {clients!r} is not a directory of "
                               f"authorised client public keys")
        self.auth = ThreadAuthenticator(self.ctx)
        self.auth.start()
        self.auth.configure_curve(domain="*", location=clients)
        return public, secret

    def _secure(self, sock: zmq.Socket, curve: tuple[bytes, bytes] | None) -> None:
        if curve is not None:
            sock.curve_publickey, sock.curve_secretkey = curve
            sock.curve_server = True

    def _router(self, ep: str, curve: tuple[bytes, bytes] | None = None) -> zmq.Socket:
        r = self.ctx.socket(zmq.ROUTER)
        r.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE)
        r.setsockopt(zmq.LINGER, 0)
        r.setsockopt(zmq.ROUTER_HANDOVER, 1)
        self._secure(r, curve)
        r.bind(ep)
        return r

    def _pub(self, ep: str, curve: tuple[bytes, bytes] | None = None) -> zmq.Socket:
        p = self.ctx.socket(zmq.PUB)
        p.setsockopt(zmq.SNDHWM, 1000)
        p.setsockopt(zmq.LINGER, 0)
        self._secure(p, curve)
        p.bind(ep)
        return p

    def _publish_parts(self, parts: list[Any], copy: bool = True) -> None:
        for p in self.pubs:
            p.send_multipart(parts, copy=copy)

    # ------------------------------------------------------------------ helpers
    @property
    def tick(self) -> int:
        return self.loop.tick

    def _need_running(self) -> None:
        st = self.loop.state
        if st == "fault":
            raise ProtocolError(Code.FAULT, f"the loop is in fault ({self.loop.fault}): clear_fault first")
        if st != "running":
            raise ProtocolError(Code.NOT_ENABLED, f"the output is {st}: enable_output first")

    def _new_traj(self, x, v, a, kind: str) -> int:
        tid = self.next_id
        self.next_id += 1
        self.trajs[tid] = {"x": x, "v": v, "a": a, "kind": kind, "state": "loaded",
                           "start_tick": None, "n": len(x)}
        # keep the registry bounded: forget finished ones beyond the last 100
        done = [k for k, t in self.trajs.items() if t["state"] in ("done", "cancelled", "loaded")]
        for k in done[:-100]:
            del self.trajs[k]
        return tid

    def _refresh_trajs(self) -> None:
        """queued -> running when the loop has switched to it; running -> done when the loop
        finished it or went on to a newer one (ids only grow)."""
        playing, _, done, _ = self.loop.progress()
        for tid, t in self.trajs.items():
            if t["state"] == "queued" and playing >= tid:
                t["state"] = "running"
            if t["state"] == "running" and (done >= tid or playing > tid):
                t["state"] = "done"
        self._restore_after_excite()

    def _cancel_running(self) -> None:
        for t in self.trajs.values():
            if t["state"] in ("queued", "running"):
                t["state"] = "cancelled"

    def _queue(self, tid: int, start_tick: int) -> dict[str, Any]:
        t = self.trajs[tid]
        deadline = time.monotonic() + 1.0
        while not self.loop.queue(t["x"], t["v"], t["a"], start_tick, tid):
            if time.monotonic() > deadline:
                raise ProtocolError(Code.BUSY, "the loop has not taken the previous trajectory yet")
            time.sleep(0.001)
        self._cancel_running()
        t["state"], t["start_tick"] = "queued", start_tick
        t["end_tick"] = start_tick + t["n"]
        return {"id": tid, "start_time": start_tick / self.rate, "duration": t["n"] / self.rate,
                "samples": t["n"]}

    def _start_tick(self, at: float | None = None) -> int:
        lead = self.tick + max(2, int(self.cfg.start_lead * self.rate))
        return lead if at is None else max(lead, int(round(at * self.rate)))

    def _float(self, params: dict[str, Any], key: str, default: float | None = None) -> float:
        v = params.get(key, default)
        if v is None:
            raise ProtocolError(Code.BAD_PARAMS, f"missing parameter {key!r}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise ProtocolError(Code.BAD_PARAMS, f"{key} must be a finite number")
        return float(v)

    # ------------------------------------------------------------------ commands
    def c_hello(self, p, frames):
        lim = self.cfg.limits
        return {"protocol": PROTOCOL_VERSION, "version": __version__, "rate_hz": self.rate,
                "backend": self.backend.name, "plant": self.preset.name,
                "commands": sorted(self.handlers), "controllers": list(CONTROLLER_KINDS),
                "references": list(references.NAMES),
                "units": {"position": "m", "velocity": "m/s", "acceleration": "m/s^2",
                          "voltage": "V", "time": "s"},
                "limits": {"x_min": lim.x_min, "x_max": lim.x_max, "v_max": lim.v_max,
                           "a_max": lim.a_max, "j_max": lim.j_max, "max_samples": lim.max_samples,
                           "u_min": self.cp.u_min, "u_max": self.cp.u_max, "slew": self.cp.slew},
                "telemetry": {"fields": [f for f, _ in RECORD_FIELDS],
                              "units": [u for _, u in RECORD_FIELDS]}}

    def status(self) -> dict[str, Any]:
        self._refresh_trajs()
        seq = self.loop.seq
        last = self.loop.records(seq - 1, seq)[0] if seq else np.full(len(RECORD_FIELDS), np.nan)
        active = {k: v["state"] for k, v in self.trajs.items() if v["state"] in ("queued", "running")}
        run = next((k for k, s in active.items() if s == "running"), None)
        traj = None
        if run is not None:
            t = self.trajs[run]
            traj = {"id": run, "state": "running",
                    "progress": min(1.0, self.loop.progress()[1] / t["n"])}
        now = time.monotonic()
        fault = self.loop.fault
        if fault and self.backend.fault_reason():
            fault = f"{fault}: {self.backend.fault_reason()}"
        return {"state": self.loop.state, "fault": fault, "backend": self.backend.status(),
                "output_enabled": self.loop.state == "running",
                "time": float(self.tick / self.rate), "seq": int(seq), "rate_hz": self.rate,
                "controller": self.cp.kind, "position": float(last[1]), "setpoint": float(last[2]),
                "error": float(last[3]), "voltage": float(last[5]), "trajectory": traj,
                "queued": [k for k, s in active.items() if s == "queued"],
                "timing": self.loop.timing(),
                "clients": sum(1 for t in self.clients.values() if now - t < 10.0),
                "server": dict(self.stats)}

    def c_status(self, p, frames):
        return self.status()

    def c_get_controller(self, p, frames):
        return self.cp.to_dict()

    def c_set_controller(self, p, frames):
        self._refresh_trajs()
        if any(t["state"] in ("queued", "running") for t in self.trajs.values()):
            busy = [k for k, t in self.trajs.items() if t["state"] in ("queued", "running")]
            raise ProtocolError(Code.BUSY, f"trajectory {busy[0]} is {self.trajs[busy[0]]['state']}: "
                                f"change the controller while holding")
        allowed = set(self.cp.to_dict())
        extra = sorted(set(p) - allowed)
        if extra:
            raise ProtocolError(Code.BAD_PARAMS, f"unknown parameter {extra[0]!r}")
        kw = {}
        for k, v in p.items():
            want = type(getattr(self.cp, k))
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if not isinstance(v, want) or (want is float and not np.isfinite(v)):
                raise ProtocolError(Code.BAD_PARAMS, f"{k} must be {want.__name__}")
            kw[k] = v
        base = self.cp if kw.get("kind", self.cp.kind) == self.cp.kind else default_gains(kw["kind"])
        new = dataclasses.replace(base, **kw)
        try:
            struct = self.ctrl.params_struct(new)
        except (ParamError, core.CoreError) as exc:
            raise ProtocolError(Code.BAD_PARAMS, str(exc)) from None
        if not self.loop.set_params(struct):
            raise ProtocolError(Code.BUSY, "the previous controller change is not applied yet")
        self.cp = new
        return new.to_dict()

    def c_move_to(self, p, frames):
        self._need_running()
        x = self._float(p, "x")
        lim = self.cfg.limits
        if not lim.x_min <= x <= lim.x_max:
            raise ProtocolError(Code.LIMIT, f"x = {x:.6g} m is outside the position limits [{lim.x_min:g}, {lim.x_max:g}] m")
        start = self._start_tick()
        prof = move_profile(self.loop.setpoint_state(start), x, lim, self.rate)
        tid = self._new_traj(*prof, kind="move")
        return self._queue(tid, start)

    def c_stop(self, p, frames):
        self._need_running()
        start = self._start_tick()
        prof = stop_profile(self.loop.setpoint_state(start), self.cfg.limits, self.rate)
        tid = self._new_traj(*prof, kind="stop")
        return self._queue(tid, start)

    def c_abort(self, p, frames):
        self.loop.hold()
        self._cancel_running()
        return {"held": True}

    def c_load_trajectory(self, p, frames):
        lim = self.cfg.limits
        if "name" in p:
            name, args = p["name"], p.get("params", {})
            if not isinstance(name, str) or name not in references.NAMES:
                raise ProtocolError(Code.BAD_PARAMS, f"name must be one of {', '.join(references.NAMES)}")
            if not isinstance(args, dict):
                raise ProtocolError(Code.BAD_PARAMS, "params must be a map")
            ref = references.make(name)
            allowed = [f.name for f in dataclasses.fields(ref)]
            for k in args:
                if k not in allowed:
                    import difflib
                    near = difflib.get_close_matches(str(k), allowed, n=1)
                    raise ProtocolError(Code.BAD_PARAMS, (
                        f"{name} has no parameter {k!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
                        + f"; it has {', '.join(allowed)}"))
            try:
                ref = dataclasses.replace(ref, **{k: (tuple(v) if isinstance(v, list) else v)
                                                  for k, v in args.items()})
            except (TypeError, ValueError) as exc:
                raise ProtocolError(Code.BAD_PARAMS, f"{name}: {exc}") from None
            _, x, v, a = ref.sample(self.rate)
        elif "x" in p:
            x = frame_array(p["x"], frames, "x")
            if "v" in p and "a" in p:
                v, a = frame_array(p["v"], frames, "v"), frame_array(p["a"], frames, "a")
            else:
                from piezod.trajectory import derivatives

                v, a = derivatives(x, self.rate)
        else:
            raise ProtocolError(Code.BAD_PARAMS, "give either name (a named reference) or x (samples)")
        try:
            validate(x, v, a, lim, self.rate)
        except TrajectoryError as exc:
            raise ProtocolError(Code.LIMIT, str(exc)) from None
        tid = self._new_traj(np.array(x), np.array(v), np.array(a), kind="upload")
        return {"id": tid, "samples": len(x), "duration": len(x) / self.rate}

    def _traj(self, p) -> tuple[int, dict[str, Any]]:
        tid = p.get("id")
        if not isinstance(tid, int) or tid not in self.trajs:
            raise ProtocolError(Code.NOT_FOUND, f"no trajectory with id {tid!r}")
        return tid, self.trajs[tid]

    def c_start_trajectory(self, p, frames):
        self._need_running()
        tid, t = self._traj(p)
        if t["state"] != "loaded":
            raise ProtocolError(Code.BUSY, f"trajectory {tid} is {t['state']}")
        at = p.get("at")
        if at is not None:
            at = self._float(p, "at")
        start = self._start_tick(at)
        s0 = self.loop.setpoint_state(start)
        dx, dv = abs(t["x"][0] - s0[0]), abs(t["v"][0] - s0[1])
        if dx > 5e-9 or dv > 1e-6:
            if not p.get("approach", False):
                raise ProtocolError(Code.LIMIT, (
                    f"the trajectory starts at {t['x'][0]:.6g} m, {t['v'][0]:.3g} m/s; the setpoint "
                    f"at its start will be {s0[0]:.6g} m, {s0[1]:.3g} m/s: pass approach=true "
                    f"for an approach move"))
            ax, av, aa = move_profile(s0, float(t["x"][0]), self.cfg.limits, self.rate)
            if abs(t["v"][0]) > 1e-6:
                raise ProtocolError(Code.LIMIT, "an approach move needs a trajectory that starts at rest")
            t["approach"] = len(ax)
            t["x"], t["v"], t["a"] = (np.concatenate([ax, t["x"]]), np.concatenate([av, t["v"]]),
                                      np.concatenate([aa, t["a"]]))
            t["n"] = len(t["x"])
        out = self._queue(tid, start)
        out["approach"] = t.get("approach", 0)
        return out

    def c_cancel_trajectory(self, p, frames):
        tid, t = self._traj(p)
        if t["state"] in ("queued", "running"):
            return self.c_stop({}, frames)
        raise ProtocolError(Code.BUSY, f"trajectory {tid} is {t['state']}")

    def c_trajectory_status(self, p, frames):
        self._refresh_trajs()
        tid, t = self._traj(p)
        progress = 0.0
        if t["state"] == "running":
            progress = min(1.0, self.loop.progress()[1] / t["n"])
        elif t["state"] == "done":
            progress = 1.0
        return {"id": tid, "state": t["state"], "progress": progress, "samples": t["n"],
                "start_time": None if t["start_tick"] is None else t["start_tick"] / self.rate}

    def c_enable(self, p, frames):
        if self.loop.state == "fault":
            raise ProtocolError(Code.FAULT, f"the loop is in fault ({self.loop.fault}): clear_fault first")
        self.loop.enable()
        return self._await_state("running")

    def c_disable(self, p, frames):
        self.loop.disable()
        self._cancel_running()
        return self._await_state("idle")

    def c_clear_fault(self, p, frames):
        if self.loop.state != "fault":
            return {"state": self.loop.state}
        self.loop.clear_fault()
        return self._await_state("idle")

    def _await_state(self, want: str) -> dict[str, Any]:
        deadline = time.monotonic() + 0.5
        while self.loop.state != want and time.monotonic() < deadline:
            time.sleep(0.0005)
        return {"state": self.loop.state}

    def c_snapshot(self, p, frames):
        secs = self._float(p, "seconds", 1.0)
        n = int(min(max(secs, 0.0) * self.rate, len(self.loop.ring) - 1, self.loop.seq))
        seq = self.loop.seq
        rows = self.loop.records(seq - n, seq)
        head, buf = array_frame(rows)
        return {"seq": seq - n, "fields": [f for f, _ in RECORD_FIELDS],
                "units": [u for _, u in RECORD_FIELDS], **head, "data": buf}

    def c_excite(self, p, frames):
        """Open-loop identification signal (2.2.3) in volts: the controller switches to open
        loop without hysteresis compensation, whose law inverts the model curve exactly, and
        is given positions curve(u); it is restored when the run ends.  Voltage and slew
        limits hold; position limits do not (0 V is below them)."""
        from piezod.offline.identify import SIGNALS

        self._need_running()
        self._refresh_trajs()
        if any(t["state"] in ("queued", "running") for t in self.trajs.values()):
            raise ProtocolError(Code.BUSY, "a trajectory is running: stop it first")
        sig = p.get("signal")
        if sig not in SIGNALS:
            raise ProtocolError(Code.BAD_PARAMS, f"signal must be one of {', '.join(SIGNALS)}")
        hold = self._float(p, "settle", 1.0)
        if not 0.0 <= hold <= 10.0:
            raise ProtocolError(Code.BAD_PARAMS, "settle must be 0-10 s")
        ref = references.make(SIGNALS[sig])
        n = int(round(ref.duration * self.rate))
        u = ref.volts(np.arange(n) / self.rate)[0]
        if u.min() < self.cp.u_min - 1e-9 or u.max() > self.cp.u_max + 1e-9:
            raise ProtocolError(Code.LIMIT, f"{sig} spans {u.min():g}-{u.max():g} V, outside the "
                                            f"voltage limits {self.cp.u_min:g}-{self.cp.u_max:g} V")
        u = np.clip(u, self.cp.u_min, self.cp.u_max)      # the signals' ends round to 1e-17 V
        curve = self.ctrl.model.curve
        # from the voltage the open law will hold (the model inverse of the held setpoint)
        # to the signal's first voltage at 50 V/s, then `settle` s at rest there
        s0 = self.loop.setpoint_state(self._start_tick())
        u_hold = core.curve_inverse(curve, float(s0[0]), strict=False)
        n_ramp = max(1, int(abs(u[0] - u_hold) / 50.0 * self.rate))
        pre = np.concatenate([np.linspace(u_hold, u[0], n_ramp), np.full(int(hold * self.rate), u[0])])
        volts = np.concatenate([pre, u])
        x = curve(volts)                          # the cubic, evaluated on the whole array
        zeros = np.zeros_like(x)
        old = self.cp
        open_cp = dataclasses.replace(old, kind="open", hysteresis_compensation=False)
        if not self.loop.set_params(self.ctrl.params_struct(open_cp)):
            raise ProtocolError(Code.BUSY, "the previous controller change is not applied yet")
        self.cp = open_cp
        tid = self._new_traj(x, zeros, zeros, kind="excite")
        self.trajs[tid]["restore"] = old
        out = self._queue(tid, self._start_tick())
        out.update(prefix=len(pre), signal=sig)
        return out

    def _restore_after_excite(self) -> None:
        for t in self.trajs.values():
            if t.get("restore") is not None and t["state"] in ("done", "cancelled"):
                if self.loop.set_params(self.ctrl.params_struct(t["restore"])):
                    self.cp = t["restore"]
                    t["restore"] = None

    def c_zero_sensor(self, p, frames):
        if not self.backend.has_zero:
            raise ProtocolError(Code.BAD_PARAMS, f"the {self.backend.name} backend has no "
                                                 f"sensor to zero")
        if self.loop.state == "running":
            raise ProtocolError(Code.BUSY, "disable the output before zeroing the sensor")
        try:
            self.backend.request_zero()
        except AptDeviceError as exc:                 # the sensor is not connected
            raise ProtocolError(Code.FAULT, str(exc)) from None
        return {"zeroing": True}

    def c_debug_stall(self, p, frames):
        secs = self._float(p, "seconds")
        if not 0 < secs <= 30:
            raise ProtocolError(Code.BAD_PARAMS, "seconds must be in (0, 30]")
        self.loop.stall(secs)
        return {"stalling": secs}

    def c_shutdown(self, p, frames):
        self._stop = True
        return {"shutting_down": True}

    # ------------------------------------------------------------------ serving
    def _handle(self, sock: zmq.Socket, frames: list[bytes]) -> None:
        ident = frames[0]
        rest = frames[1:]
        delim = []
        if rest and rest[0] == b"":        # a REQ client: keep its delimiter
            delim, rest = [b""], rest[1:]
        self.stats["requests"] += 1
        self.clients[ident] = time.monotonic()
        rid: Any = None
        try:
            rid, cmd, params, extra = decode_request(rest)
            key = (ident, rid)
            if key in self.replies:           # a retry: answer again, do not execute twice
                self.stats["deduplicated"] += 1
                sock.send_multipart([ident, *delim, *self.replies[key]])
                return
            h = self.handlers.get(cmd)
            if h is None:
                raise ProtocolError(Code.UNKNOWN_COMMAND, f"unknown command {cmd!r}")
            reply = [encode_reply(rid, h(params, extra))]
        except ProtocolError as exc:
            self.stats["errors"] += 1
            reply = [encode_reply(rid, error=exc)]
            key = None
        except Exception as exc:   # a bug in a handler: report it, keep serving
            log.exception("command failed")
            self.stats["errors"] += 1
            reply = [encode_reply(rid, error=ProtocolError(Code.INTERNAL, f"{type(exc).__name__}: {exc}"))]
            key = None
        if key is not None:
            self.replies[key] = reply
            while len(self.replies) > 1000:
                self.replies.popitem(last=False)
        sock.send_multipart([ident, *delim, *reply])

    def _publish(self) -> None:
        seq = self.loop.seq
        start = self._pub_seq
        if seq - start > len(self.loop.ring) - 1:       # fell behind the ring: count the loss
            lost = seq - start - (len(self.loop.ring) - 1)
            self.stats["dropped"] += lost
            start += lost
        if seq > start:
            rows = self.loop.records(start, seq)
            head, buf = array_frame(rows)
            hdr = {"seq": int(start), "n": int(seq - start), "t0": float(rows[0, 0]),
                   "rate": self.rate, "fields": [f for f, _ in RECORD_FIELDS], **head}
            self._publish_parts([b"telemetry/", msgpack.packb(hdr), buf], copy=False)
            self.stats["published"] += 1
            self._pub_seq = seq

    def status_line(self) -> str:
        """One line for systemd's STATUS=: state, rate, jitter, controller, clients, fault."""
        t = self.loop.timing()
        now = time.monotonic()
        n = sum(1 for c in self.clients.values() if now - c < 10.0)
        return (f"{self.loop.state}, {self.rate:g} Hz, jitter p99 {t['p99_us']:.0f} us, "
                f"{t['misses']} missed, {self.cp.kind}, {n} client{'s' if n != 1 else ''}, "
                f"fault: {self.loop.fault or 'none'}")

    def serve(self, on_ready: Callable[[], None] | None = None) -> int:
        """Run until SIGTERM/SIGINT or `shutdown`; ramps the output down, returns 0.

        Under systemd: READY=1 once the sockets are bound and the loop has ticked, STATUS=
        with every status publication, WATCHDOG=1 only while the loop advances, STOPPING=1
        at shutdown."""
        notify = Notifier()
        self.bind()
        self._pub_seq = 0
        self.loop.start()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: setattr(self, "_stop", True))
        poller = zmq.Poller()
        for r in self.routers:
            poller.register(r, zmq.POLLIN)
        if not self.loop.wait_ticking(5.0):
            self.loop.shutdown(hold=False)
            self.loop.join(2.0)
            raise RuntimeError("the control loop did not start ticking within 5 s")
        self.backend.activate(self.loop)
        next_tel = next_status = time.monotonic()
        if on_ready:
            on_ready()
        notify.ready(self.status_line())
        wd_every = notify.watchdog_s / 2 if notify.watchdog_s else None
        next_wd = time.monotonic()
        wd_tick = -1
        try:
            while not self._stop and self.loop.alive:
                events = dict(poller.poll(timeout=5))
                for r in self.routers:
                    if r not in events:
                        continue
                    for _ in range(50):       # bounded work per pass
                        try:
                            frames = r.recv_multipart(zmq.NOBLOCK)
                        except zmq.Again:
                            break
                        self._handle(r, frames)
                now = time.monotonic()
                if now >= next_tel:
                    self._publish()
                    next_tel = now + 1.0 / self.cfg.telemetry_hz
                if now >= next_status:
                    self._publish_parts([b"status/", msgpack.packb(self.status())])
                    notify.status(self.status_line())
                    next_status = now + 1.0 / self.cfg.status_hz
                if wd_every and now >= next_wd:
                    tick = self.tick
                    if tick != wd_tick:       # only a loop that advanced is alive
                        notify.watchdog()
                        wd_tick = tick
                    next_wd = now + wd_every
        finally:
            notify.stopping(f"stopping: ramping the output to {self.cfg.safe_u:g} V")
            self.loop.shutdown(hold=True)
            deadline = time.monotonic() + 150.0 / self.cfg.ramp_rate + 2.0
            while self.loop.alive and time.monotonic() < deadline:
                self._publish()
                time.sleep(0.02)
            self.loop.join(1.0)
            self.backend.deactivate()
            self.backend.close()
            self._publish()
            try:
                self._publish_parts([b"status/", msgpack.packb(self.status())])
            except zmq.ZMQError:
                pass
            time.sleep(0.05)            # let the last telemetry leave
            for sock in (*self.routers, *self.pubs):
                sock.close(0)
            if getattr(self, "auth", None) is not None:
                self.auth.stop()
            self.ctx.term()
            notify.close()
        return 0 if not self.loop.alive else 1
