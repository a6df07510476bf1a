"""`piezod epics-ioc`: a Channel Access IOC for piezod daemons (piezod.epics; docs/epics.md).

caproto (the optional extra piezod[epics]) is imported only when the command runs.
"""

from __future__ import annotations

import argparse
import os

from piezod.cli._common import CliError, add_commands, positive, say

__all__ = ["register"]


def _cmd_ioc(a: argparse.Namespace) -> int:
    from pathlib import Path

    from piezod.epics.config import (DEFAULT_PREFIX, LOOPBACK, Axis, EpicsConfigError,
                                     axis_arg, check_axes, check_interfaces, check_prefix,
                                     load_file)

    try:
        prefix, interfaces, axes = None, None, []
        if a.config:
            prefix, interfaces, axes = load_file(Path(a.config))
        axes += [axis_arg(t) for t in a.axis or []]
        if not axes:
            from piezod.paths import default_runtime_dir

            axes = [Axis("m1", Path(a.runtime_dir) if a.runtime_dir else default_runtime_dir())]
        elif a.runtime_dir:
            raise CliError("--runtime-dir is for the one default axis: with --axis or "
                           "--config, give each axis its directory")
        prefix = check_prefix(a.prefix if a.prefix is not None else
                              prefix if prefix is not None else DEFAULT_PREFIX)
        given = [i.strip() for i in a.interfaces.split(",")] if a.interfaces else None
        interfaces = check_interfaces(given or interfaces or [LOOPBACK])
        axes = check_axes(axes, prefix)
    except EpicsConfigError as exc:
        raise CliError(str(exc)) from None
    try:
        import caproto  # noqa: F401
    except ImportError:
        raise CliError("piezod epics-ioc needs caproto: pip install 'piezod[epics]'") from None
    # the server reads these: serve on the interfaces asked (loopback by default), and send
    # beacons there only, unless the environment says where
    os.environ["EPICS_CAS_INTF_ADDR_LIST"] = " ".join(interfaces)
    if interfaces == [LOOPBACK] and "EPICS_CAS_BEACON_ADDR_LIST" not in os.environ:
        os.environ["EPICS_CAS_BEACON_ADDR_LIST"] = LOOPBACK
        os.environ["EPICS_CAS_AUTO_BEACON_ADDR_LIST"] = "NO"
    from piezod.epics.ioc import serve

    serve(prefix, axes, interfaces, a.timeout, say=say)
    return 0


def _add_ioc(sub) -> None:
    p = sub.add_parser(
        "epics-ioc", help="serve EPICS Channel Access PVs for daemons (needs piezod[epics])",
        description="A caproto IOC: a motor record PREFIX+NAME per axis (EGU m, one daemon "
        "per axis), with PREFIX+NAME:State, :Fault, :JitterP99, :Enable, :ClearFault and the "
        "trajectory PVs :Traj:* (docs/epics.md).  It serves on 127.0.0.1 only unless "
        "--interfaces says otherwise; the CA port is EPICS_CAS_SERVER_PORT's (default 5064).")
    p.add_argument("--prefix", help="the PV prefix (default 'piezod:', or the --config "
                   "file's)")
    p.add_argument("--axis", action="append", metavar="NAME=RUNTIME_DIR",
                   help="an axis: motor record PREFIX+NAME on the daemon of RUNTIME_DIR "
                   "(repeatable; default one axis m1 on --runtime-dir)")
    p.add_argument("--config", metavar="FILE", help="a TOML file: prefix, interfaces, "
                   "[[axis]] tables of name and runtime_dir (docs/epics.md)")
    p.add_argument("--runtime-dir", help="the daemon of the default axis m1 (default "
                   "$RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR/piezod, /run/piezod)")
    p.add_argument("--interfaces", metavar="ADDR[,ADDR...]",
                   help="IPv4 addresses to serve Channel Access on (default 127.0.0.1: "
                   "loopback only; 0.0.0.0 is every interface)")
    p.add_argument("--timeout", type=positive(float, "--timeout"), default=2.0,
                   help="seconds to wait for a daemon's answer (default 2)")
    p.set_defaults(func=_cmd_ioc)


COMMANDS = {"epics-ioc": _add_ioc}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
