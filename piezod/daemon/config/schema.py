"""The option table: every table and key, its unit or type, default, bounds and help text."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from piezod.hw.apt.codec import SERIAL_PREFIX, VOLTAGE_LIMITS
from piezod.loop_config import Envelope, LoopConfig
from piezod.params import CONTROLLER_KINDS, HYSTERESIS_MODES
from piezod.trajectory import Limits

__all__ = ["Opt", "SCHEMA", "GAIN_UNITS", "TABLE_HELP", "REMOVED"]


@dataclass(frozen=True)
class Opt:
    """One option: its unit (a `units.UNITS` kind) or Python type, default, and bounds."""

    kind: str                    # a unit kind, or "str", "int", "bool", "choice"
    default: Any
    lo: float | None = None
    hi: float | None = None
    choices: tuple[Any, ...] = ()
    help: str = ""


GAIN_UNITS = {"lambda1": "1/s", "lambda2": "1/s^2", "eta": "V", "delta": "m/s", "reach": "1/s",
              "kp": "V/m",
              "ki": "V/(m s)", "filter_hz": "Hz", "accel_filter_hz": "Hz"}

_L = LoopConfig()                  # the loop's defaults are the file's
_E = Envelope()                    # and the envelope's, [limits]' voltage ones

SCHEMA: dict[str, dict[str, Opt]] = {
    "daemon": {
        "name": Opt("str", "piezod", help="instance name, shown in status"),
        "backend": Opt("choice", "sim", choices=("sim", "apt")),
        "rate": Opt("Hz", _L.rate, 100.0, 20000.0, help="control loop rate; with the apt "
                                                    "backend the default is 80 % of what the "
                                                    "links carry (558 Hz at a 1 ms latency timer)"),
        "runtime_dir": Opt("str", "", help="sockets and lock; default $RUNTIME_DIRECTORY"),
    },
    "sim": {
        "plant": Opt("str", "pk4fyc2", help="preset name or model file of the simulated plant"),
        "noise": Opt("m", 2e-9, 0.0, 1e-6, help="sensor noise, RMS"),
        "seed": Opt("int", 0, 0, 2**63 - 1),
        "sensor_delay": Opt("s", 0.0, 0.0, 0.1, help="age of each sample the simulated sensor "
                                                     "gives (a link's, e.g. \"4.6 ms\")"),
        "actuator_delay": Opt("s", 0.0, 0.0, 0.1, help="from a tick to the instant the "
                                                       "simulated actuator takes its voltage"),
    },
    "apt": {
        "kpz101": Opt("str", "", help=f"KPZ101 serial ({SERIAL_PREFIX['KPZ101']}xxxxxx) or device path"),
        "ksg101": Opt("str", "", help=f"KSG101 serial ({SERIAL_PREFIX['KSG101']}xxxxxx) or device path"),
        "voltage_limit": Opt("V", 150.0, choices=tuple(VOLTAGE_LIMITS)),
        "timeout": Opt("s", 0.05, 1e-3, 1.0, help="reply timeout; this long without a new "
                                                  "gauge sample is a stale-sensor fault"),
        "latency_timer": Opt("s", 1e-3, 1e-3, 16e-3, help="the FTDI latency timer the udev rule "
                                                        "sets; bounds the loop rate"),
        "max_jump": Opt("m", 0.5e-6, 0.0, 1e-4, help="a reading this far from the line through "
                                                    "the last two is held back until the next "
                                                    "confirms it (APT has no checksum); 0 = off"),
        "stuck_samples": Opt("int", 500, 0, 1_000_000, help="identical gauge readings in a row "
                                                            "that fault; 0 = never"),
    },
    "model": {
        "file": Opt("str", "", help="the controller's nominal model: preset name or model "
                                    "file; default the simulated plant's preset"),
    },
    "controller": {
        "kind": Opt("choice", "smcpe-pid", choices=CONTROLLER_KINDS),
        "switching": Opt("choice", "sat", choices=("sat", "sgn")),
        "hysteresis_compensation": Opt("bool", True),
        "hysteresis_mode": Opt("choice", "reference", choices=HYSTERESIS_MODES,
                               help="reference: h along the model's inverse of the reference; "
                                    "law: the paper's solve along the applied voltage "
                                    "(docs/controller.md)"),
        **{k: Opt(u, None, 0.0) for k, u in GAIN_UNITS.items()},
        "predictor": Opt("bool", True, help="act on the position predicted at the instant the "
                                            "voltage takes effect (a Smith predictor over the "
                                            "nominal model; docs/controller.md)"),
        "sensor_delay": Opt("s", None, 0.0, 1.0, help="age of each sample when the law uses it; "
                                                     "default: each sample's own, measured (apt; "
                                                     "setting it turns the measurement off), "
                                                     "[sim] sensor_delay (sim)"),
        "actuator_delay": Opt("s", None, 0.0, 1.0, help="from a tick to the instant its voltage "
                                                       "reaches the actuator; default: the link's "
                                                       "estimate (apt), [sim] actuator_delay "
                                                       "(sim)"),
    },
    "limits": {
        "u_min": Opt("V", _E.u_min, 0.0, 150.0),
        "u_max": Opt("V", _E.u_max, 0.0, 150.0),
        "slew": Opt("V/s", _E.slew, 1.0, 1e6),
        "x_min": Opt("m", Limits.x_min, -1e-3, 1e-3),
        "x_max": Opt("m", Limits.x_max, -1e-3, 1e-3),
        "v_max": Opt("m/s", Limits.v_max, 1e-9, 1.0),
        "a_max": Opt("m/s^2", Limits.a_max, 1e-9, 1e4),
        "j_max": Opt("m/s^3", Limits.j_max, 1e-9, 1e9),
        "max_samples": Opt("int", Limits.max_samples, 2, 100_000_000),
    },
    "safety": {
        "safe_voltage": Opt("V", _L.safe_u, 0.0, 150.0, help="where the output rests and ramps to"),
        "ramp_rate": Opt("V/s", _L.ramp_rate, 1.0, 1e5, help="ramp towards the safe voltage"),
        "overrun_limit": Opt("int", _L.overrun_limit, 1, 1_000_000, help="consecutive late ticks that fault"),
        "sensor_min": Opt("m", _L.sensor_min, -1e-3, 1e-3, help="plausible sensor range"),
        "sensor_max": Opt("m", _L.sensor_max, -1e-3, 1e-3),
        "oscillation_voltage": Opt("V", _L.osc_u_rms, 0.0, 150.0,
                                   help="the closed loop faults when its output's RMS above 5 Hz "
                                        "is over this and ..."),
        "oscillation_error": Opt("m", _L.osc_e_rms, 0.0, 1e-3,
                                 help="... its error's RMS above 5 Hz is over this and over "
                                      "twice the setpoint's (each RMS over 0.2 s) ..."),
        "oscillation_time": Opt("s", _L.osc_time, 1e-3, 10.0, help="... for this long; 0 V or "
                                                                   "0 m turns it off"),
        "rail_swings": Opt("int", _L.osc_swings, 0, 1000,
                           help="the closed loop faults after this many swings of its output "
                                "from one end of the voltage range to the other (within 5 % of "
                                "each), each within 0.5 s of the last; 0 = never"),
    },
    "on_target": {
        "tolerance": Opt("m", _L.on_target_tolerance, 1e-12, 1e-3,
                         help="on target: holding (no trajectory playing) with |e| within this "
                              "..."),
        "settle": Opt("s", _L.on_target_settle, 0.0, 10.0,
                      help="... for this long (at least a tick); a move or trajectory may "
                           "bring its own (docs/protocol.md)"),
    },
    "endpoints": {
        "tcp_command": Opt("str", "", help="extra command endpoint, e.g. \"tcp://127.0.0.1:5555\"; "
                                           "the ipc sockets in daemon.runtime_dir are always there"),
        "tcp_telemetry": Opt("str", "", help="extra telemetry endpoint, e.g. \"tcp://127.0.0.1:5556\""),
        "curve_secret_key": Opt("str", "", help="the server's zmq.auth secret key file; required for "
                                                "a non-loopback address; $CREDENTIALS_DIRECTORY "
                                                "expands (LoadCredential=)"),
        "curve_clients": Opt("str", "", help="directory of authorised client public keys (*.key)"),
    },
    "realtime": {
        "priority": Opt("int", _L.rt_priority, 0, 99, help="SCHED_FIFO priority, 0 = do not ask"),
        "mlock": Opt("bool", _L.rt_mlock),
        "cpu": Opt("int", _L.rt_cpu, -1, 4095, help="pin the loop thread, -1 = no"),
        "spin": Opt("s", _L.spin, 0.0, 0.01, help="busy-wait this long before each deadline: "
                                              "wake-up latency shorter than this leaves the tick "
                                              "on time; costs this share of each period of one "
                                              "CPU; below the period"),
        "keep_awake": Opt("bool", _L.keep_awake, help="keep the loop's CPU from going idle between "
                                              "ticks (a helper process spins there at "
                                              "SCHED_IDLE); needs cpu; costs that whole CPU"),
    },
    "telemetry": {
        "rate": Opt("Hz", 20.0, 1.0, 1000.0, help="telemetry batches per second"),
        "status_rate": Opt("Hz", 2.0, 0.1, 100.0),
        "ring": Opt("s", _L.ring_seconds, 1.0, 600.0, help="per-tick history kept in memory"),
    },
    "recording": {
        "directory": Opt("str", "", help="where record_start and start_trajectory "
                                         "record=true write NAME.h5; default "
                                         "$STATE_DIRECTORY (systemd's StateDirectory=), else "
                                         "$XDG_STATE_HOME/piezod, else ~/.local/state/piezod; "
                                         "$VARIABLES expand; an absolute path"),
    },
}

TABLE_HELP = {
    "daemon": "the daemon itself",
    "sim": "the simulated plant (daemon.backend = \"sim\")",
    "apt": "Thorlabs KPZ101 + KSG101 over serial APT (daemon.backend = \"apt\")",
    "model": "the nominal model the controller uses",
    "controller": "control law and gains; gains not given come from the model preset "
                  "for the kind (see docs/controller.md)",
    "limits": "output voltage, slew and trajectory limits",
    "safety": "safe state and fault thresholds",
    "on_target": "when the axis is in position (status.on_target, telemetry flag 16)",
    "endpoints": "TCP endpoints and CURVE security (ipc sockets need neither)",
    "realtime": "real-time settings, tried at start, a warning when refused",
    "telemetry": "what the daemon publishes and keeps",
    "recording": "the daemon's own recordings to HDF5 (docs/protocol.md, \"Recording\")",
}

# keys that were options once: refused as unknown, with the reason instead of a did-you-mean
REMOVED: dict[str, dict[str, str]] = {
    "daemon": {"state_dir": "removed: nothing read it; delete the line"},
}
