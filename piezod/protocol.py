"""The wire protocol (docs/protocol.md): msgpack envelopes, error codes, numpy frames.

Pure encode/decode; no sockets here.
"""

from __future__ import annotations

import ipaddress
import re
from enum import IntEnum
from typing import Any

import msgpack
import numpy as np

from piezod.errors import PiezodError

__all__ = ["PROTOCOL_VERSION", "MAX_MESSAGE", "is_loopback", "Code", "ProtocolError",
           "decode_request", "readable_id", "encode_request", "encode_reply", "decode_reply",
           "array_frame", "frame_array"]

PROTOCOL_VERSION = 1
MAX_MESSAGE = 64 * 1024 * 1024       # bytes in any one frame (a 2e6-sample upload is 16 MB)
MAX_ENVELOPE = 64 * 1024             # bytes of the msgpack envelope itself


class Code(IntEnum):
    """Every error a reply can carry."""

    BAD_MESSAGE = 1        # not msgpack, not a map, too large, wrong frame count
    BAD_VERSION = 2        # protocol version not supported
    UNKNOWN_COMMAND = 3
    BAD_PARAMS = 4         # missing, unknown or wrongly typed parameter
    LIMIT = 5              # a setpoint or trajectory breaks a limit
    BUSY = 6               # the loop is doing something that forbids this now
    NOT_ENABLED = 7        # the output is disabled
    FAULT = 8              # the loop is in a fault state
    NOT_FOUND = 9          # no such trajectory
    INTERNAL = 10          # a bug: the message says what happened


class ProtocolError(PiezodError):
    """An error to send back as {code, message}; `rid` is the request's id when
    decode_request could read it (None otherwise)."""

    def __init__(self, code: Code, message: str, rid: Any = None) -> None:
        super().__init__(message)
        self.code = Code(code)
        self.message = message
        self.rid = rid


def _unpack(data: bytes) -> Any:
    if len(data) > MAX_ENVELOPE:
        raise ProtocolError(Code.BAD_MESSAGE, f"envelope of {len(data)} bytes is over {MAX_ENVELOPE}")
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True,
                               max_bin_len=MAX_ENVELOPE, max_str_len=MAX_ENVELOPE,
                               max_array_len=100000, max_map_len=1000, max_ext_len=0)
    except Exception as exc:  # msgpack raises several types for malformed input
        raise ProtocolError(Code.BAD_MESSAGE, f"malformed msgpack: {type(exc).__name__}") from None


def readable_id(env: Any) -> Any:
    """The id of a decoded envelope if it is a map with a string or integer id, else None."""
    if not isinstance(env, dict):
        return None
    rid = env.get("id")
    return rid if isinstance(rid, (str, int)) and not isinstance(rid, bool) else None


def decode_request(frames: list[bytes]) -> tuple[Any, str, dict[str, Any], list[bytes]]:
    """(id, cmd, params, extra frames) of a request, or ProtocolError carrying the id
    (`rid`) whenever it was readable."""
    if not frames:
        raise ProtocolError(Code.BAD_MESSAGE, "empty message")
    env = _unpack(frames[0])
    if not isinstance(env, dict):
        raise ProtocolError(Code.BAD_MESSAGE, "the envelope must be a map")
    rid = readable_id(env)
    if rid is None:
        raise ProtocolError(Code.BAD_MESSAGE, "id must be a string or an integer")
    v = env.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        shown = repr(v) if not isinstance(v, (str, bytes, list, dict)) else type(v).__name__
        raise ProtocolError(Code.BAD_VERSION, f"protocol version {shown} not supported (v must "
                                              f"be the integer {PROTOCOL_VERSION})", rid)
    cmd = env.get("cmd")
    if not isinstance(cmd, str):
        raise ProtocolError(Code.BAD_MESSAGE, "cmd must be a string", rid)
    params = env.get("params", {})
    if not isinstance(params, dict):
        raise ProtocolError(Code.BAD_PARAMS, "params must be a map", rid)
    return rid, cmd, params, frames[1:]


def encode_request(rid: Any, cmd: str, params: dict[str, Any] | None = None) -> bytes:
    return msgpack.packb({"v": PROTOCOL_VERSION, "id": rid, "cmd": cmd, "params": params or {}})


def encode_reply(rid: Any, result: Any = None, error: ProtocolError | None = None) -> bytes:
    if error is not None:
        return msgpack.packb({"v": PROTOCOL_VERSION, "id": rid, "ok": False,
                              "error": {"code": int(error.code), "name": error.code.name,
                                        "message": error.message}})
    return msgpack.packb({"v": PROTOCOL_VERSION, "id": rid, "ok": True, "result": result})


def decode_reply(data: bytes) -> dict[str, Any]:
    return msgpack.unpackb(data, raw=False)


def array_frame(a: np.ndarray) -> tuple[dict[str, Any], bytes]:
    """Header {dtype, shape} and the raw little-endian bytes of an array."""
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">" or a.dtype.kind == "O":
        raise ValueError("only little-endian numeric arrays go over the wire")
    return {"dtype": a.dtype.str, "shape": list(a.shape)}, a.tobytes()


def frame_array(header: Any, frames: list[bytes], key: str) -> np.ndarray:
    """The array a params entry {frame, dtype, shape} points at, checked."""
    if not isinstance(header, dict):
        raise ProtocolError(Code.BAD_PARAMS, f"{key} must be a map {{frame, dtype, shape}}")
    idx, dtype, shape = header.get("frame"), header.get("dtype"), header.get("shape")
    if not isinstance(idx, int) or isinstance(idx, bool) or not 1 <= idx <= len(frames):
        raise ProtocolError(Code.BAD_PARAMS, f"{key}.frame must name an extra frame (1..{len(frames)})")
    if dtype not in ("<f8",):
        raise ProtocolError(Code.BAD_PARAMS, f"{key}.dtype must be '<f8' (got {dtype!r})")
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int)
            and not isinstance(shape[0], bool) and shape[0] >= 0):
        raise ProtocolError(Code.BAD_PARAMS, f"{key}.shape must be [n]")
    buf = frames[idx - 1]
    if len(buf) != 8 * shape[0]:
        raise ProtocolError(Code.BAD_PARAMS, f"{key}: frame holds {len(buf)} bytes, shape needs {8 * shape[0]}")
    return np.frombuffer(buf, dtype="<f8")


def is_loopback(endpoint: str) -> bool:
    """True for a tcp:// endpoint on a loopback address (127.0.0.0/8, ::1, localhost)."""
    m = re.match(r"^tcp://(\[[^\]]+\]|[^:]+):(\d+|\*)$", endpoint)
    if not m:
        return False
    host = m.group(1).strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
