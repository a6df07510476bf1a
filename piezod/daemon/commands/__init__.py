"""The command table: every command the daemon answers, its handler and a one-line summary.

`hello` lists these names; docs/protocol.md's command table lists the same
(tests/test_daemon_commands.py checks it).  A handler is `(daemon, params, frames) -> dict`:
the request's params map and its extra data frames; it raises ProtocolError to answer
with an error code.  An `ordered` command changes or depends on the loop's state: it runs
only once the loop has taken the requests made before it (piezod.daemon.dispatch).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from piezod.daemon.commands import (admin, controller, excite, info, motion, output,
                                    trajectories)

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["Command", "Handler", "COMMANDS", "TEST_COMMANDS", "command_table"]

Handler = Callable[["Daemon", dict[str, Any], list[bytes]], dict[str, Any]]


@dataclass(frozen=True)
class Command:
    name: str
    handler: Handler
    summary: str
    ordered: bool = False


def _table(*cmds: Command) -> dict[str, Command]:
    return {c.name: c for c in cmds}


COMMANDS: dict[str, Command] = _table(
    Command("hello", info.hello, "protocol, version, rate, commands, units and limits"),
    Command("describe", info.hello, "the same as hello"),
    Command("status", info.status, "state, position, voltage, trajectory, timing, counters"),
    Command("get_controller", info.get_controller, "the controller's gains"),
    Command("snapshot", info.snapshot, "the last seconds of the telemetry ring"),
    Command("set_controller", controller.set_controller, "new gains, applied at the next tick",
            ordered=True),
    Command("move_to", motion.move_to, "a smooth move of the setpoint to x", ordered=True),
    Command("stop", motion.stop, "decelerate smoothly to rest", ordered=True),
    Command("abort", motion.abort, "hold the present setpoint now", ordered=True),
    Command("load_trajectory", trajectories.load_trajectory,
            "validate and keep a named reference or uploaded samples"),
    Command("start_trajectory", trajectories.start_trajectory, "play a loaded trajectory",
            ordered=True),
    Command("cancel_trajectory", trajectories.cancel_trajectory,
            "end a queued or running trajectory with a smooth stop", ordered=True),
    Command("trajectory_status", trajectories.trajectory_status,
            "a trajectory's state and progress"),
    Command("enable_output", output.enable_output, "close the loop where the actuator is",
            ordered=True),
    Command("disable_output", output.disable_output, "hold, then ramp to the safe voltage",
            ordered=True),
    Command("clear_fault", output.clear_fault, "fault -> idle", ordered=True),
    Command("zero_sensor", output.zero_sensor, "zero the sensor (apt backend)", ordered=True),
    Command("excite", excite.excite, "an open-loop identification signal", ordered=True),
    Command("shutdown", admin.shutdown, "ramp to the safe voltage and exit"),
)

# fault injection for the test suite only (PIEZOD_TEST_HOOKS=1): never on in a service
TEST_COMMANDS: dict[str, Command] = _table(
    Command("debug_stall", admin.debug_stall, "the loop's next tick sleeps `seconds`"),
)


def command_table(test_hooks: bool = False) -> dict[str, Command]:
    """The commands a daemon answers: COMMANDS, with TEST_COMMANDS when `test_hooks`."""
    return {**COMMANDS, **(TEST_COMMANDS if test_hooks else {})}
