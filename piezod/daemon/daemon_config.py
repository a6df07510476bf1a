"""What the daemon runs with, taken from a validated configuration file in one place.

`DaemonConfig.from_config` is the only mapping from the file (piezod.daemon.config) to the
daemon's and the loop's settings.  Its fields have no defaults: every value comes from the
file's schema, whose defaults are the defaults.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from piezod.core.rtloop import LoopConfig
from piezod.loop_config import Envelope
from piezod.params import ControllerParams
from piezod.paths import default_runtime_dir, recording_dir
from piezod.trajectory import Limits

if TYPE_CHECKING:
    from piezod.daemon.config import Config

__all__ = ["DaemonConfig"]

_APT_KEYS = ("kpz101", "ksg101", "voltage_limit", "timeout", "latency_timer", "stuck_samples",
             "max_jump")


@dataclass(frozen=True)
class DaemonConfig:
    runtime_dir: Path                    # sockets and lock
    name: str                            # instance name
    backend: str                         # "sim" or "apt"
    plant: str                           # preset of the simulated plant
    noise: float                         # sensor noise of the simulated plant, m RMS
    sim_delays: tuple[float, float]      # its sensor and actuator delays, s
    seed: int                            # of the simulated sensor noise
    model: str | None                    # the controller's nominal model; None = the plant's
    controller_params: ControllerParams  # the gains the daemon starts with (SI)
    limits: Limits                       # position limits (m) and move limits
    loop: LoopConfig                     # rate (Hz), safety and real-time settings
    telemetry_hz: float                  # telemetry batches per second, Hz
    status_hz: float                     # status publications per second, Hz
    apt: dict[str, Any]                  # the [apt] table, SI
    tcp_command: str                     # extra TCP endpoints ("" = ipc only)
    tcp_telemetry: str
    curve_secret_key: str                # zmq.auth secret key file of the server
    curve_clients: str                   # directory of authorised client public keys
    recording_dir: Path                  # where recordings go ([recording] directory)

    @property
    def rate(self) -> float:
        """The loop rate, Hz."""
        return self.loop.rate

    @classmethod
    def from_config(cls, cfg: "Config") -> "DaemonConfig":
        """From a validated configuration file (piezod.daemon.config), SI units throughout."""
        g = cfg.get
        u_max = g("limits.u_max")
        if g("daemon.backend") == "apt":
            u_max = min(u_max, g("apt.voltage_limit"))
        env = Envelope(x_min=g("limits.x_min"), x_max=g("limits.x_max"), v_max=g("limits.v_max"),
                       u_min=g("limits.u_min"), u_max=u_max, slew=g("limits.slew"))
        loop = LoopConfig(rate=g("daemon.rate"), overrun_limit=g("safety.overrun_limit"),
                          sensor_min=g("safety.sensor_min"), sensor_max=g("safety.sensor_max"),
                          safe_u=g("safety.safe_voltage"), ramp_rate=g("safety.ramp_rate"),
                          ring_seconds=g("telemetry.ring"), rt_priority=g("realtime.priority"),
                          rt_mlock=g("realtime.mlock"), rt_cpu=g("realtime.cpu"),
                          spin=g("realtime.spin"), keep_awake=g("realtime.keep_awake"),
                          envelope=env,
                          measured_age=(g("daemon.backend") == "apt"
                                        and g("controller.sensor_delay") is None),
                          osc_u_rms=g("safety.oscillation_voltage"),
                          osc_e_rms=g("safety.oscillation_error"),
                          osc_time=g("safety.oscillation_time"),
                          osc_swings=g("safety.rail_swings"),
                          on_target_tolerance=g("on_target.tolerance"),
                          on_target_settle=g("on_target.settle"))
        rd = g("daemon.runtime_dir")
        return cls(runtime_dir=Path(rd) if rd else default_runtime_dir(), name=g("daemon.name"),
                   backend=g("daemon.backend"), plant=g("sim.plant"), noise=g("sim.noise"),
                   seed=g("sim.seed"), model=g("model.file") or None,
                   sim_delays=(g("sim.sensor_delay"), g("sim.actuator_delay")),
                   controller_params=cfg.controller, limits=cfg.limits, loop=loop,
                   telemetry_hz=g("telemetry.rate"), status_hz=g("telemetry.status_rate"),
                   apt={k: g(f"apt.{k}") for k in _APT_KEYS},
                   tcp_command=g("endpoints.tcp_command"),
                   tcp_telemetry=g("endpoints.tcp_telemetry"),
                   curve_secret_key=g("endpoints.curve_secret_key"),
                   curve_clients=g("endpoints.curve_clients"),
                   recording_dir=recording_dir(g("recording.directory")))
