"""What Client and AsyncClient share: their errors, the DEALER socket with its routing id and
CURVE keys, the load_trajectory request, and how the telemetry PUB's messages read."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import zmq

from piezod.errors import PiezodError
from piezod.protocol import array_frame

__all__ = ["ClientError", "DaemonTimeout", "NotOnTarget", "TelemetryBlock", "EVENTS",
           "curve_keys", "secure", "dealer", "load_request", "read_event", "telemetry_block",
           "on_target_reached", "followed"]

Curve = tuple[bytes, bytes, bytes]      # the server's public key, this client's public, secret


class ClientError(PiezodError, ValueError):
    """The client's own arguments are wrong (before anything is sent)."""


class DaemonTimeout(PiezodError, TimeoutError):
    """No answer from the daemon in time."""


class NotOnTarget(PiezodError, RuntimeError):
    """A wait for on target that cannot end well: the trajectory was cancelled, or another
    one followed it."""


@dataclass
class TelemetryBlock:
    seq: int              # sequence number of the first row
    t0: float             # daemon time of the first row, s
    data: np.ndarray      # rows x fields
    fields: list[str]
    gap: int              # rows missed before this block (0 when none)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self.fields.index(name)]


def curve_keys(server_key: str | os.PathLike | None,
               client_key: str | os.PathLike | None) -> Curve | None:
    """The CURVE keys from the server's public key file and this client's secret key file
    (zmq.auth.create_certificates'); None for neither."""
    if not (server_key or client_key):
        return None
    if not (server_key and client_key):
        raise ClientError("CURVE needs both server_key and client_key")
    from zmq.auth import load_certificate

    server_public, _ = load_certificate(server_key)
    public, secret = load_certificate(client_key)
    if not secret:
        raise ClientError(f"{client_key} holds no secret key")
    return server_public, public, secret


def secure(sock: zmq.Socket, curve: Curve | None) -> None:
    if curve is not None:
        sock.curve_serverkey, sock.curve_publickey, sock.curve_secretkey = curve


def dealer(ctx: zmq.Context, routing_id: bytes, endpoint: str, curve: Curve | None) -> Any:
    """A DEALER of `ctx` (sync or asyncio) with the client's routing id, connected."""
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.ROUTING_ID, routing_id)
    secure(sock, curve)
    sock.connect(endpoint)
    return sock


def load_request(name: str | None, x: Any, v: Any, a: Any, params: dict[str, Any]
                 ) -> tuple[dict[str, Any], list[bytes]]:
    """load_trajectory's params and frames: a named reference with its parameters, or
    positions x (m) at the loop rate with x' (m/s) and x'' (m/s^2) if given."""
    if name is not None:
        return {"name": name, "params": params}, []
    if x is None:
        raise ClientError("give a name or x")
    frames: list[bytes] = []
    p: dict[str, Any] = {}
    for key, arr in (("x", x), ("v", v), ("a", a)):
        if arr is not None:
            head, buf = array_frame(np.asarray(arr, dtype="<f8"))
            frames.append(buf)
            p[key] = {"frame": len(frames), **head}
    return p, frames


def on_target_reached(st: dict[str, Any], followed: bool) -> bool:
    """From a trajectory_status reply `st` (and, once it is done, whether another trajectory
    `followed` it, by status): True when on target after it; NotOnTarget when it cannot be
    any more."""
    if st.get("on_target"):
        return True
    if st["state"] == "cancelled":
        raise NotOnTarget(f"trajectory {st['id']} was cancelled: it will not be on target")
    if st["state"] == "done" and followed:
        raise NotOnTarget(f"another trajectory followed {st['id']}: on target after it is "
                          f"no longer asked")
    return False


def followed(status: dict[str, Any]) -> bool:
    """Whether a status shows a trajectory playing or queued."""
    return bool(status.get("trajectory") or status.get("queued"))


EVENTS = b"events/"       # the topic of the daemon's events


def read_event(parts: list[bytes]) -> dict[str, Any] | None:
    """An `events/` message as its map; None for anything else on the PUB."""
    if len(parts) != 2 or parts[0] != EVENTS:
        return None
    ev = msgpack.unpackb(parts[1], raw=False)
    return ev if isinstance(ev, dict) and isinstance(ev.get("event"), str) else None


def telemetry_block(parts: list[bytes], expect: int | None) -> TelemetryBlock:
    """A `telemetry/` message as a block; `expect` is the seq the previous one ended at."""
    hdr = msgpack.unpackb(parts[1], raw=False)
    data = np.frombuffer(parts[2], dtype=hdr["dtype"]).reshape(hdr["shape"])
    gap = 0 if expect is None else hdr["seq"] - expect
    return TelemetryBlock(seq=hdr["seq"], t0=hdr["t0"], data=data, fields=hdr["fields"],
                          gap=gap)
