"""Requests to handlers and replies back: decoding, parameter checks, the retry cache,
ordering.

- Every request's params are checked against its command's declaration
  (piezod.daemon.commands.params) before its handler runs, and before it is parked.
- A retry (the same id from the same connection) gets the stored reply, error or not, never
  a second run; but a `readonly` command's reply is not stored, and its retry runs again
  (it changes nothing).  The store keeps at most CACHE_REPLIES replies and CACHE_BYTES bytes
  (oldest dropped first); a reply over CACHE_MAX_REPLY bytes is not stored, only its key,
  and a retry of it is answered BUSY (send it again with a new id).
- An error reply echoes the request's id whenever it was readable.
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

from piezod.daemon.commands.params import check
from piezod.protocol import Code, ProtocolError, decode_request, encode_reply

if TYPE_CHECKING:
    from piezod.daemon.commands import Command
    from piezod.daemon.server import Daemon

__all__ = ["Dispatcher", "ReplyCache", "CACHE_REPLIES", "CACHE_BYTES", "CACHE_MAX_REPLY",
           "PARK_S"]

log = logging.getLogger("piezod")

CACHE_REPLIES = 1000             # replies kept for retries
CACHE_BYTES = 16 * 1024 * 1024   # bytes of replies (and their keys' ids) kept for retries
CACHE_MAX_REPLY = 1024 * 1024    # bytes: a larger reply is not kept, only its key
PARK_S = 1.0             # s an ordered command waits at most for the loop to take requests
CLIENT_S = 10.0          # s since its last request a client counts as connected
MAX_SHOWN = 60           # characters of an unknown command's name quoted back

Key = tuple[bytes, Any]


def _key_bytes(key: Key) -> int:
    rid = key[1]
    return len(key[0]) + (len(rid) if isinstance(rid, str) else 8)


class ReplyCache:
    """Replies by (identity, id), oldest dropped first beyond `count` replies or `size`
    bytes; a reply over `max_reply` bytes is remembered as too large (None)."""

    def __init__(self, count: int = CACHE_REPLIES, size: int = CACHE_BYTES,
                 max_reply: int = CACHE_MAX_REPLY) -> None:
        self.count, self.size, self.max_reply = count, size, max_reply
        self._items: collections.OrderedDict[Key, tuple[list[bytes] | None, int]] = \
            collections.OrderedDict()
        self.bytes = 0

    def __contains__(self, key: Key) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key: Key) -> list[bytes] | None:
        """The stored reply frames, or None when it was too large to keep."""
        return self._items[key][0]

    def put(self, key: Key, reply: list[bytes]) -> None:
        n = sum(len(f) for f in reply)
        kept: list[bytes] | None = reply if n <= self.max_reply else None
        cost = _key_bytes(key) + (n if kept is not None else 0)
        old = self._items.pop(key, None)
        if old is not None:
            self.bytes -= old[1]
        self._items[key] = (kept, cost)
        self.bytes += cost
        while self._items and (len(self._items) > self.count or self.bytes > self.size):
            _, (_, c) = self._items.popitem(last=False)
            self.bytes -= c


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
    def key(self) -> Key:
        return retry_key(self.route[0], self.rid)


UNIQUE_ID = 32     # characters: a string id this long is the client's own, unique


def retry_key(identity: bytes, rid: Any) -> Key:
    """What a retry is known by: a string id of UNIQUE_ID or more characters alone (a client
    that makes such ids unique, as piezod.client does, is recognised across reconnections,
    even when ZeroMQ hands its old connection a new routing id); any other id with the
    connection's routing id."""
    if isinstance(rid, str) and len(rid) >= UNIQUE_ID:
        return b"", rid
    return identity, rid


class Dispatcher:
    def __init__(self, d: Daemon) -> None:
        self.d = d
        self.replies = ReplyCache()
        self.parked: collections.deque[_Request] = collections.deque()
        self.closing: str | None = None            # why ordered commands are refused now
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
        command: Command | None = None
        try:
            try:
                rid, cmd, params, extra = decode_request(rest)
            except ProtocolError as exc:
                rid = exc.rid
                if rid is not None and self._retry(sock, route, retry_key(frames[0], rid)):
                    return
                raise
            key = retry_key(frames[0], rid)
            if self._retry(sock, route, key):
                return
            if any(p.key == key for p in self.parked):
                stats["deduplicated"] += 1     # a retry of a parked one: its reply will come
                return
            command = self.d.commands.get(cmd)
            if command is None:
                shown = cmd[:MAX_SHOWN] + ("..." if len(cmd) > MAX_SHOWN else "")
                raise ProtocolError(Code.UNKNOWN_COMMAND, f"unknown command {shown!r}")
            params = check(command.params, params, self.d)
            closing = self.closing or ("the daemon is shutting down" if self.d.stopping
                                       else None)        # a signal came in this pass
            if closing is not None and command.ordered:
                raise ProtocolError(Code.BUSY, closing)
        except ProtocolError as exc:
            self._error(sock, route, rid, exc, command)
            return
        req = _Request(sock, route, rid, command, params, extra, now + PARK_S)
        if command.ordered and (self.parked or self.d.settling()):
            self.parked.append(req)
        else:
            self._run(req)

    def _retry(self, sock: zmq.Socket, route: list[bytes], key: Key) -> bool:
        """Answer a retry from the store; False if `key` is not a retry."""
        if key not in self.replies:
            return False
        self.d.stats["deduplicated"] += 1
        reply = self.replies.get(key)
        if reply is None:
            err = ProtocolError(Code.BUSY, f"the reply to this request was over "
                                           f"{self.replies.max_reply} bytes and is not kept for "
                                           f"retries: send the request again with a new id")
            reply = [encode_reply(key[1], error=err)]
        sock.send_multipart([*route, *reply])
        return True

    def _error(self, sock: zmq.Socket, route: list[bytes], rid: Any, exc: ProtocolError,
               command: Command | None = None) -> None:
        """Answer `exc` and keep it for retries (when the id was readable)."""
        self.d.stats["errors"] += 1
        reply = [encode_reply(rid, error=exc)]
        if rid is not None and not (command is not None and command.readonly):
            self.replies.put(retry_key(route[0], rid), reply)
        sock.send_multipart([*route, *reply])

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
            self._error(req.sock, req.route, req.rid, ProtocolError(Code.BUSY, why), req.command)

    def _run(self, req: _Request) -> None:
        try:
            reply = [encode_reply(req.rid, req.command.handler(self.d, req.params, req.frames))]
        except ProtocolError as exc:
            self._error(req.sock, req.route, req.rid, exc, req.command)
            return
        except Exception as exc:   # a bug in a handler: report it, keep serving
            log.exception("command %s failed", req.command.name)
            err = ProtocolError(Code.INTERNAL, f"{type(exc).__name__}: {exc}")
            self._error(req.sock, req.route, req.rid, err, req.command)
            return
        if not req.command.readonly:
            self.replies.put(req.key, reply)
        req.sock.send_multipart([*req.route, *reply])
