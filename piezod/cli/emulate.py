"""`piezod emulate`: a simulated KPZ101 + KSG101 on pseudo-terminals (piezod.hw.apt.emulator),
which parses its own arguments."""

from __future__ import annotations

import argparse

from piezod.cli._common import add_commands

__all__ = ["register"]


def _cmd_emulate(a: argparse.Namespace) -> int:
    from piezod.hw.apt.emulator import main

    return main(a.rest)


def _add_emulate(sub) -> None:
    # No prefix character this parser knows: every argument after `emulate`, `-h` and
    # `--link-dir DIR` included, lands in `rest` for the emulator's own parser.
    em = sub.add_parser("emulate", help="a simulated KPZ101 + KSG101 on pseudo-terminals",
                        add_help=False, prefix_chars="\0")
    em.add_argument("rest", nargs=argparse.REMAINDER)
    em.set_defaults(func=_cmd_emulate)


COMMANDS = {"emulate": _add_emulate}


def register(subparsers, *names: str) -> None:
    """Add the commands `names` (default all) to `subparsers`."""
    add_commands(COMMANDS, subparsers, names)
