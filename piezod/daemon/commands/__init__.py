"""The command table: every command the daemon answers, its handler, a one-line summary and
its parameters (piezod.daemon.commands.params).

`hello` lists these names and parameters; docs/protocol.md's command table lists the same
(tests/test_daemon_commands.py checks it).  A handler is `(daemon, params, frames) -> dict`:
the request's params map, already checked against `params` by the dispatcher (ints made
floats where a number is wanted, defaults filled in), and its extra data frames; it raises
ProtocolError to answer with an error code.  An `ordered` command changes or depends on the
loop's state: it runs only once the loop has taken the requests made before it
(piezod.daemon.dispatch).  A `readonly` command changes nothing: a retry of it is run again,
its reply is not kept for retries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from piezod import references
from piezod.daemon.commands import (admin, controller, excite, info, motion, output,
                                    trajectories)
from piezod.daemon.commands import recording
from piezod.daemon.commands.params import Param
from piezod.params import CONTROLLER_KINDS, HYSTERESIS_MODES

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["Command", "Handler", "COMMANDS", "TEST_COMMANDS", "command_table", "Param"]

Handler = Callable[["Daemon", dict[str, Any], list[bytes]], dict[str, Any]]


@dataclass(frozen=True)
class Command:
    name: str
    handler: Handler
    summary: str
    ordered: bool = False
    params: tuple[Param, ...] = ()
    readonly: bool = False


def _table(*cmds: Command) -> dict[str, Command]:
    return {c.name: c for c in cmds}


def _positions(d: Daemon) -> tuple[float, float]:
    return d.cfg.limits.x_min, d.cfg.limits.x_max


ID = Param("id", "integer", min=1, max=2**53, required=True)
ON_TARGET = (Param("tolerance", "number", "m", 0.0, 1e-3, above_min=True,
                   note="on target after it: |e| within this; default [on_target] tolerance"),
             Param("settle", "number", "s", 0.0, 10.0,
                   note="for this long (at least a tick); default [on_target] settle"))
_GAINS = (
    Param("kind", "string", choices=tuple(CONTROLLER_KINDS)),
    Param("switching", "string", choices=("sat", "sgn")),
    Param("hysteresis_compensation", "bool"),
    Param("hysteresis_mode", "string", choices=HYSTERESIS_MODES),
    Param("lambda1", "number", "1/s", 0.0, 1e6),
    Param("lambda2", "number", "1/s^2", 0.0, 1e12),
    Param("eta", "number", "V", 0.0, 1e4),
    Param("delta", "number", "m/s", 0.0, 1.0, above_min=True),
    Param("reach", "number", "1/s", 0.0, 1e6, note="at most 2 pi filter_hz"),
    Param("kp", "number", "V/m", 0.0, 1e12),
    Param("ki", "number", "V/(m s)", 0.0, 1e15),
    Param("filter_hz", "number", "Hz", 0.0, 1e6, above_min=True,
          note="below the controller's fraction of the loop rate"),
    Param("accel_filter_hz", "number", "Hz", 0.0, 1e6,
          note="0: filter_hz's x''; else below the controller's fraction of the loop rate"),
    # the configured envelope bounds these three (LIMIT): set_controller checks it
    Param("u_min", "number", "V", note="within the configured voltage limits (LIMIT)"),
    Param("u_max", "number", "V", note="within the configured voltage limits (LIMIT)"),
    Param("slew", "number", "V/s", 0.0, above_min=True,
          note="at most the configured slew limit (LIMIT)"),
    Param("predictor", "bool", note="act on the position predicted at the actuation instant"),
    Param("sensor_delay", "number", "s", 0.0, 1.0,
          note="a sample's age when the law uses it (apt: each sample's own, measured, "
               "stands for it)"),
    Param("actuator_delay", "number", "s", 0.0, 1.0,
          note="from a tick to the instant its voltage reaches the actuator"),
)

COMMANDS: dict[str, Command] = _table(
    Command("hello", info.hello, "protocol, version, rate, commands, units and limits",
            readonly=True),
    Command("describe", info.hello, "the same as hello", readonly=True),
    Command("status", info.status, "state, position, voltage, trajectory, timing, counters",
            readonly=True),
    Command("get_controller", info.get_controller, "the controller's gains", readonly=True),
    Command("snapshot", info.snapshot, "the last seconds of the telemetry ring", readonly=True,
            params=(Param("seconds", "number", "s", 0.0, info.MAX_SNAPSHOT, default=1.0,
                          note="clamped to what the ring holds"),)),
    Command("set_controller", controller.set_controller, "new gains, applied at the next tick",
            ordered=True, params=_GAINS),
    Command("move_to", motion.move_to, "a smooth move of the setpoint to x", ordered=True,
            params=(Param("x", "number", "m", required=True, limit=_positions), *ON_TARGET)),
    Command("stop", motion.stop, "decelerate smoothly to rest", ordered=True),
    Command("abort", motion.abort, "hold the present setpoint now", ordered=True),
    Command("load_trajectory", trajectories.load_trajectory,
            "validate and keep a named reference or uploaded samples",
            params=(Param("name", "string", choices=references.NAMES,
                          note="either name (with params) or x (with v and a)"),
                    Param("params", "map", note="the reference's fields: hello's "
                                                "reference_params"),
                    Param("x", "frame", "m"), Param("v", "frame", "m/s"),
                    Param("a", "frame", "m/s^2"))),
    Command("start_trajectory", trajectories.start_trajectory, "play a loaded trajectory",
            ordered=True,
            params=(ID, Param("at", "number", "s", note=f"daemon time, at most "
                                                         f"{trajectories.MAX_AHEAD:g} s after "
                                                         f"now (LIMIT)"),
                    Param("at_monotonic", "number", "s",
                          note="instead of at: the host's CLOCK_MONOTONIC (hello's clock)"),
                    Param("at_realtime", "number", "s",
                          note="instead of at: the host's CLOCK_REALTIME, Unix time"),
                    Param("approach", "bool", default=False), *ON_TARGET,
                    Param("record", "bool", default=False,
                          note="record its rows, start tick to end, to HDF5 (record_start)"))),
    Command("cancel_trajectory", trajectories.cancel_trajectory,
            "end a queued or running trajectory with a smooth stop", ordered=True, params=(ID,)),
    Command("trajectory_status", trajectories.trajectory_status,
            "a trajectory's state and progress", readonly=True, params=(ID,)),
    Command("enable_output", output.enable_output, "close the loop where the actuator is",
            ordered=True),
    Command("disable_output", output.disable_output, "hold, then ramp to the safe voltage",
            ordered=True),
    Command("clear_fault", output.clear_fault, "fault -> idle", ordered=True),
    Command("zero_sensor", output.zero_sensor, "zero the sensor (apt backend)", ordered=True),
    Command("excite", excite.excite, "an open-loop identification signal", ordered=True,
            params=(Param("signal", "string", choices=tuple(excite.SIGNALS), required=True),
                    Param("settle", "number", "s", 0.0, excite.MAX_SETTLE, default=1.0))),
    Command("shutdown", admin.shutdown, "ramp to the safe voltage and exit"),
    Command("record_start", recording.record_start,
            "record every row of the loop to NAME.h5 in the recording directory",
            params=(Param("name", "string", note="a file stem: 1-64 of A-Z a-z 0-9 . _ -, "
                                                 "not starting with a dot; default "
                                                 "piezod-DATE-TIME"),
                    Param("seconds", "number", "s", 0.0, recording.MAX_SECONDS,
                          above_min=True, note="default: until record_stop"))),
    Command("record_stop", recording.record_stop, "end the recording now"),
    Command("record_status", recording.record_status,
            "the recording running and the last one", readonly=True),
)

# fault injection for the test suite only (PIEZOD_TEST_HOOKS=1): never on in a service
TEST_COMMANDS: dict[str, Command] = _table(
    Command("debug_stall", admin.debug_stall, "the loop's next tick sleeps `seconds`",
            params=(Param("seconds", "number", "s", 0.0, admin.MAX_STALL, above_min=True,
                          required=True),)),
)


def command_table(test_hooks: bool = False) -> dict[str, Command]:
    """The commands a daemon answers: COMMANDS, with TEST_COMMANDS when `test_hooks`."""
    return {**COMMANDS, **(TEST_COMMANDS if test_hooks else {})}
