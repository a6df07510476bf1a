"""The client's side of a reply (docs/protocol.md, Requests and replies): whose it is, and
its result or error.  A reply comes from whatever answers on the endpoint, so every field
is checked before it is used."""

from __future__ import annotations

import os
from typing import Any

import msgpack

from piezod.errors import PiezodError
from piezod.protocol import PROTOCOL_VERSION

__all__ = ["BadReply", "DaemonError", "new_routing_id", "read_reply", "ROUTING_ID_BYTES"]

ROUTING_ID_BYTES = 16
MAX_REPLY = 64 * 1024 * 1024      # bytes of a reply envelope the client decodes at most


class DaemonError(PiezodError, RuntimeError):
    """The daemon answered with an error {code, name, message}."""

    def __init__(self, code: int, name: str, message: str) -> None:
        super().__init__(f"{name} ({code}): {message}")
        self.code, self.name, self.message = code, name, message


class BadReply(PiezodError, RuntimeError):
    """What answered on the endpoint is not a reply of this protocol."""


def new_routing_id() -> bytes:
    """A random ZeroMQ routing id (16 bytes) whose first byte is not zero: ids starting
    with a zero byte are reserved for the ones a ROUTER makes up itself."""
    rid = bytearray(os.urandom(ROUTING_ID_BYTES))
    rid[0] = rid[0] % 255 + 1
    return bytes(rid)


def _error(err: Any, unread_id: bool) -> DaemonError:
    err = err if isinstance(err, dict) else {}
    code, name, message = err.get("code"), err.get("name"), err.get("message")
    code = code if isinstance(code, int) and not isinstance(code, bool) else 0
    name = name if isinstance(name, str) else "?"
    message = message if isinstance(message, str) else repr(message)
    if unread_id:
        message += " (the daemon could not read the request's id)"
    return DaemonError(code, name, message)


def read_reply(frames: list[bytes], rid: Any, endpoint: str) -> tuple[bool, Any]:
    """(True, result) for the reply to request `rid`; (False, None) for a reply to another
    request (a late answer to one that timed out).  An error reply to `rid`, or one with
    `"id": null` (the daemon answers so when it could not read the id; this client has one
    request out at a time, so it is this one's), raises DaemonError; anything that is not a
    reply raises BadReply."""
    data = frames[0] if frames else b""
    try:
        if len(data) > MAX_REPLY:
            raise ValueError(f"{len(data)} bytes")
        rep = msgpack.unpackb(data, raw=False)
    except Exception as exc:          # msgpack raises several types for malformed input
        raise BadReply(f"{endpoint} answered with something that is not msgpack "
                       f"({type(exc).__name__})") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("ok"), bool):
        raise BadReply(f"{endpoint} answered with something that is not a reply "
                       f"(a map with ok true or false)")
    if rep.get("v") != PROTOCOL_VERSION:
        raise BadReply(f"{endpoint} answered in protocol version {rep.get('v')!r}, "
                       f"not {PROTOCOL_VERSION}")
    rep_id = rep.get("id")
    unread = rep_id is None and not rep["ok"]
    if rep_id != rid and not unread:
        return False, None
    if rep["ok"]:
        return True, rep.get("result")
    raise _error(rep.get("error"), unread)
