"""`piezod systemd`: install or show the service's files (piezod.daemon.service)."""

from __future__ import annotations

import argparse
from pathlib import Path

from piezod.cli._common import add_commands

__all__ = ["register"]


def _cmd_install(a: argparse.Namespace) -> int:
    from piezod.daemon.service import AFTER, install

    for line in install(Path(a.root), Path(a.exe) if a.exe else None, a.dry_run):
        print(line)
    if not a.dry_run:
        print("then, as root: " + "; ".join(AFTER))
    return 0


def _cmd_show(a: argparse.Namespace) -> int:
    from piezod.daemon.service import render

    print(render(a.name, Path(a.exe) if a.exe else None), end="")
    return 0


def _add_systemd(sub) -> None:
    from piezod.daemon.service import NAMES

    s = sub.add_parser("systemd", help="install or show the systemd units, sysusers entry, "
                                       "udev rule and example configuration")
    ss = s.add_subparsers(dest="action", required=True)
    i = ss.add_parser("install", help="write the service files under --root, their ExecStart "
                                      "naming this installation's piezod")
    i.add_argument("--root", default="/", help="directory to install under (default /)")
    i.add_argument("--exe", help="absolute path of the piezod command the units run "
                                 "(default: the one beside this Python, else on PATH)")
    i.add_argument("--dry-run", action="store_true",
                   help="say what would be written, write nothing")
    i.set_defaults(func=_cmd_install)
    sh = ss.add_parser("show", help="print one service file as install would write it")
    sh.add_argument("name", choices=NAMES)
    sh.add_argument("--exe", help="absolute path of the piezod command the units run")
    sh.set_defaults(func=_cmd_show)


COMMANDS = {"systemd": _add_systemd}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
