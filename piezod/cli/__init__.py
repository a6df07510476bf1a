"""The `piezod` command line."""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from piezod.cli import bench, client, control, daemon, emulate, epics, offline, service, tune
from piezod.cli._common import CliError
from piezod.errors import PiezodError

__all__ = ["CliError", "main"]

# (group, its commands) in the order `piezod --help` lists them
_ORDER = ((offline, ("simulate", "experiments")), (daemon, ("run",)),
          (offline, ("excite", "identify", "plot", "robustness")), (tune, ("tune",)), (daemon, ("check-config",)),
          (emulate, ("emulate",)), (daemon, ("safe-off",)), (control, ("list-devices",)),
          (client, ("status", "move")),
          (control, ("stop", "abort", "enable", "disable", "clear-fault")),
          (client, ("trajectory", "wait")), (control, ("controller", "monitor")),
          (client, ("record", "shutdown")), (bench, ("bench",)), (service, ("systemd",)),
          (epics, ("epics-ioc",)))


def _parser() -> argparse.ArgumentParser:
    from piezod import __version__

    p = argparse.ArgumentParser(prog="piezod", description=__doc__)
    p.add_argument("--version", action="version", version=f"piezod {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for group, names in _ORDER:
        group.register(sub, *names)
    return p


def _report(exc: PiezodError) -> None:
    """`piezod: error: ...` on stderr: a line per problem of a configuration file."""
    from piezod.daemon.config import ConfigError

    if isinstance(exc, ConfigError):
        for p in exc.problems:
            print(f"piezod: error: {p.format(exc.path)}", file=sys.stderr)
    else:
        print(f"piezod: error: {exc}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit status.  An error piezod raises on purpose (PiezodError) is
    one line and status 2, as is an OSError (a file or device named on the command line that
    cannot be opened); output cut off by its reader (a closed pipe) is status 141, without a
    message; any other exception is a bug and keeps its traceback."""
    a = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        return a.func(a)
    except PiezodError as exc:
        _report(exc)
        return 2
    except BrokenPipeError:           # stdout's reader stopped reading (`| head`): quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141                    # as a shell reports a process ended by SIGPIPE
    except OSError as exc:            # a path or device named on the command line
        print(f"piezod: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
