"""The daemon's sockets: command ROUTERs and telemetry PUBs (ipc, optional TCP with CURVE),
and the publisher that sends the loop's ring to the PUBs in batches."""

from __future__ import annotations

import os
import stat
from typing import TYPE_CHECKING, Any

import msgpack
import zmq

from piezod.paths import endpoints
from piezod.protocol import MAX_MESSAGE, array_frame, is_loopback
from piezod.records import RECORD_FIELDS

if TYPE_CHECKING:
    from piezod.core.rtloop import RtLoop
    from piezod.daemon.daemon_config import DaemonConfig

__all__ = ["Sockets", "TelemetryPublisher"]

Curve = tuple[bytes, bytes]          # (public, secret) key of the server


class Sockets:
    """Binds ipc://DIR/command.sock (ROUTER) and ipc://DIR/telemetry.sock (PUB), mode 0660,
    and the configured TCP endpoints; a non-loopback TCP endpoint needs CURVE."""

    def __init__(self, cfg: DaemonConfig) -> None:
        self.cfg = cfg
        self.ctx = zmq.Context()
        self.auth: Any = None
        self.routers: list[zmq.Socket] = []
        self.pubs: list[zmq.Socket] = []
        try:
            self._bind()
        except BaseException:
            self.close()
            raise

    def _bind(self) -> None:
        cfg = self.cfg
        cmd_ep, tel_ep = endpoints(cfg.runtime_dir)
        self.routers.append(self._router(cmd_ep))
        self.pubs.append(self._pub(tel_ep))
        for ep in (cmd_ep, tel_ep):
            # never through a symlink swapped in after the bind: the socket itself, or refuse
            path = ep[len("ipc://"):]
            if not stat.S_ISSOCK(os.lstat(path).st_mode):
                raise RuntimeError(f"{path} is not the socket just bound: refusing to serve")
            mode = stat.S_IRUSR | stat.S_IWUSR | stat.S_IRGRP | stat.S_IWGRP
            try:
                os.chmod(path, mode, follow_symlinks=False)
            except NotImplementedError:          # no fchmodat(AT_SYMLINK_NOFOLLOW) here
                os.chmod(path, mode)
        if not (cfg.tcp_command or cfg.tcp_telemetry):
            return
        curve = self._start_curve() if cfg.curve_secret_key else None
        for ep in (cfg.tcp_command, cfg.tcp_telemetry):
            if ep and not is_loopback(ep) and curve is None:
                raise RuntimeError(f"refusing to bind {ep} without CURVE: set "
                                   f"endpoints.curve_secret_key and endpoints.curve_clients")
        if cfg.tcp_command:
            self.routers.append(self._router(cfg.tcp_command, curve))
        if cfg.tcp_telemetry:
            self.pubs.append(self._pub(cfg.tcp_telemetry, curve))

    def _start_curve(self) -> Curve:
        """The server's key pair, with a ZAP handler admitting the keys in curve_clients."""
        from zmq.auth import load_certificate
        from zmq.auth.thread import ThreadAuthenticator

        path = os.path.expandvars(self.cfg.curve_secret_key)
        public, secret = load_certificate(path)
        if not secret:
            raise RuntimeError(f"{path} holds no secret key")
        clients = os.path.expandvars(self.cfg.curve_clients)
        if not clients or not os.path.isdir(clients):
            raise RuntimeError(f"endpoints.curve_clients {clients!r} is not a directory of "
                               f"authorised client public keys")
        self.auth = ThreadAuthenticator(self.ctx)
        self.auth.start()
        self.auth.configure_curve(domain="*", location=clients)
        return public, secret

    @staticmethod
    def _secure(sock: zmq.Socket, curve: Curve | None) -> None:
        if curve is not None:
            sock.curve_publickey, sock.curve_secretkey = curve
            sock.curve_server = True

    def _router(self, ep: str, curve: Curve | None = None) -> zmq.Socket:
        r = self.ctx.socket(zmq.ROUTER)
        r.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE)
        r.setsockopt(zmq.LINGER, 0)
        r.setsockopt(zmq.ROUTER_HANDOVER, 1)
        self._secure(r, curve)
        self._bind_or_close(r, ep)
        return r

    def _pub(self, ep: str, curve: Curve | None = None) -> zmq.Socket:
        p = self.ctx.socket(zmq.PUB)
        p.setsockopt(zmq.SNDHWM, 1000)
        p.setsockopt(zmq.LINGER, 0)
        self._secure(p, curve)
        self._bind_or_close(p, ep)
        return p

    @staticmethod
    def _bind_or_close(sock: zmq.Socket, ep: str) -> None:
        """Bind, or close the socket and say which endpoint could not be bound: a socket
        left open would keep the context's term() (close) waiting for ever."""
        try:
            sock.bind(ep)
        except zmq.ZMQError as exc:
            sock.close(0)
            raise RuntimeError(f"cannot bind {ep}: {exc.strerror}") from None

    def publish(self, parts: list[Any], copy: bool = True) -> None:
        """One multipart message to every PUB (never blocks: PUB drops at its high-water mark)."""
        for p in self.pubs:
            p.send_multipart(parts, copy=copy)

    def publish_status(self, status: dict[str, Any]) -> None:
        self.publish([b"status/", msgpack.packb(status)])

    def close(self) -> None:
        for sock in (*self.routers, *self.pubs):
            sock.close(0)
        self.routers, self.pubs = [], []
        if self.auth is not None:
            self.auth.stop()
            self.auth = None
        self.ctx.term()


class TelemetryPublisher:
    """Sends the ring's rows that are new since the last call as one telemetry batch;
    counts in `stats` the batches sent and the rows lost to a publisher that fell behind."""

    def __init__(self, loop: RtLoop, sockets: Sockets, stats: dict[str, int], rate: float) -> None:
        self.loop, self.sockets, self.stats, self.rate = loop, sockets, stats, rate   # rate, Hz
        self.next_seq = 0
        self.fields = [f for f, _ in RECORD_FIELDS]

    def publish(self) -> None:
        seq = self.loop.seq
        start = self.next_seq
        keep = self.loop.capacity - 1
        if seq - start > keep:             # fell behind the ring: count the loss
            lost = seq - start - keep
            self.stats["dropped"] += lost
            start += lost
        if seq <= start:
            return
        rows = self.loop.records(start, seq)
        head, buf = array_frame(rows)
        hdr = {"seq": int(start), "n": int(seq - start), "t0": float(rows[0, 0]),
               "rate": self.rate, "fields": self.fields, **head}
        self.sockets.publish([b"telemetry/", msgpack.packb(hdr), buf], copy=False)
        self.stats["published"] += 1
        self.next_seq = seq
