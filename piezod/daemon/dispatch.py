"""Requests to handlers and replies back: decoding, the retry cache, ordering.

- A retry (the same id from the same connection) gets the stored reply, never a second run.
- An `ordered` command that arrives while the loop has not yet taken earlier requests
  (an enable, a hold, ...; `Daemon.settling`) is parked, not waited for: the serve loop
  runs it once the loop has taken them, at the latest after PARK_S; meanwhile other
  commands are answered.
"""

from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import zmq

from piezod.protocol import Code, ProtocolError, decode_request, encode_reply

if TYPE_CHECKING:
    from piezod.daemon.commands import Command
    from piezod.daemon.server import Daemon

__all__ = ["Dispatcher", "CACHE_REPLIES", "PARK_S"]

log = logging.getLogger("piezod")

CACHE_REPLIES = 1000     # replies kept for retries
PARK_S = 1.0             # s an ordered command waits at most for the loop to take requests
CLIENT_S = 10.0          # s since its last request a client counts as connected


@dataclass
class _Request:
    sock: zmq.Socket
    route: list[bytes]           # the identity, and a REQ client's empty delimiter
    rid: Any
    command: Command
    params: dict[str, Any]
    frames: list[bytes]
    deadline: float              # monotonic s: run by then, whatever the loop does

    @property
    def key(self) -> tuple[bytes, Any]:
        return self.route[0], self.rid


class Dispatcher:
    def __init__(self, d: Daemon) -> None:
        self.d = d
        self.replies: collections.OrderedDict[tuple[bytes, Any], list[bytes]] = \
            collections.OrderedDict()
        self.parked: collections.deque[_Request] = collections.deque()
        self.clients: dict[bytes, float] = {}      # identity -> monotonic s of its last request

    def recent_clients(self, now: float) -> int:
        return sum(1 for t in self.clients.values() if now - t < CLIENT_S)

    def handle(self, sock: zmq.Socket, frames: list[bytes]) -> None:
        """One message from a ROUTER: [identity, (b"" for REQ,) envelope, data frames...]."""
        stats = self.d.stats
        route, rest = [frames[0]], frames[1:]
        if rest and rest[0] == b"":            # a REQ client: keep its delimiter
            route, rest = [frames[0], b""], rest[1:]
        stats["requests"] += 1
        now = time.monotonic()
        self.clients[frames[0]] = now
        rid: Any = None
        try:
            rid, cmd, params, extra = decode_request(rest)
            key = (frames[0], rid)
            if key in self.replies:            # a retry: answer again, do not execute twice
                stats["deduplicated"] += 1
                sock.send_multipart([*route, *self.replies[key]])
                return
            if any(p.key == key for p in self.parked):
                stats["deduplicated"] += 1     # a retry of a parked one: its reply will come
                return
            command = self.d.commands.get(cmd)
            if command is None:
                raise ProtocolError(Code.UNKNOWN_COMMAND, f"unknown command {cmd!r}")
        except ProtocolError as exc:
            stats["errors"] += 1
            sock.send_multipart([*route, encode_reply(rid, error=exc)])
            return
        req = _Request(sock, route, rid, command, params, extra, now + PARK_S)
        if command.ordered and (self.parked or self.d.settling()):
            self.parked.append(req)
        else:
            self._run(req)

    def run_parked(self) -> None:
        """Run the parked commands, in order, for which the loop has taken earlier requests."""
        while self.parked:
            if self.d.settling() and time.monotonic() < self.parked[0].deadline:
                return
            self._run(self.parked.popleft())

    def refuse_parked(self, why: str) -> None:
        """Answer every parked command BUSY with `why` (the daemon is going away)."""
        while self.parked:
            req = self.parked.popleft()
            self.d.stats["errors"] += 1
            req.sock.send_multipart([*req.route,
                                     encode_reply(req.rid, error=ProtocolError(Code.BUSY, why))])

    def _run(self, req: _Request) -> None:
        stats = self.d.stats
        try:
            reply = [encode_reply(req.rid, req.command.handler(self.d, req.params, req.frames))]
        except ProtocolError as exc:
            stats["errors"] += 1
            req.sock.send_multipart([*req.route, encode_reply(req.rid, error=exc)])
            return
        except Exception as exc:   # a bug in a handler: report it, keep serving
            log.exception("command %s failed", req.command.name)
            stats["errors"] += 1
            err = ProtocolError(Code.INTERNAL, f"{type(exc).__name__}: {exc}")
            req.sock.send_multipart([*req.route, encode_reply(req.rid, error=err)])
            return
        self.replies[req.key] = reply
        while len(self.replies) > CACHE_REPLIES:
            self.replies.popitem(last=False)
        req.sock.send_multipart([*req.route, *reply])
