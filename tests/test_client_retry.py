"""Client retries against a real daemon (issue 16, items 12 and 13): a request whose first
answer comes too late is retried with the same id from the same routing id, so the daemon
runs it once; an error the daemon answers is raised at once, never a DaemonTimeout.

The late answer is made without timing: the daemon is stopped (SIGSTOP) while the request
is out, and continued (SIGCONT) from the client's own reopening of its socket, so the first
try is certainly unanswered and the retry certainly goes out while the first one is still
in the daemon's queue.  Whether that first try is then read is ZeroMQ's race, not ours: a
ROUTER drops the unread messages of a connection that closes or is handed over to a new one
with the same routing id.  So the client test asserts one execution either way, and the
daemon's deduplication is tested on its own, with both tries on one connection."""

from __future__ import annotations

import os
import signal

import pytest

from piezod.client import Client, DaemonError, DaemonTimeout
from piezod.protocol import Code
from helpers import start_sim_daemon, stop_daemon

TRY_S = 1.0          # s: one try's timeout, far above a round trip to a running daemon


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    rd = tmp_path_factory.mktemp("retry")
    proc = start_sim_daemon(rd)
    yield proc, rd
    stop_daemon(proc)


def _continue_on_reopen(c: Client, pid: int) -> list[int]:
    """Make `c` continue the daemon `pid` when it reopens its socket after a timeout;
    returns the list its reopenings are counted in."""
    reopened: list[int] = []
    real_open = c._open

    def reopen() -> None:
        real_open()
        if not reopened:
            os.kill(pid, signal.SIGCONT)
        reopened.append(1)

    c._open = reopen                     # type: ignore[method-assign]
    return reopened


def test_a_retried_load_trajectory_runs_once(daemon):
    proc, rd = daemon
    with Client(runtime_dir=rd, timeout=TRY_S, retries=3) as c:
        first = c.load_trajectory("sine")["id"]       # the connection is up, ids counted
        before = c.status()["server"]
        reopened = _continue_on_reopen(c, proc.pid)
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            info = c.load_trajectory("sine")
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        assert reopened, "the first try was answered in time: nothing was retried"
        after = c.status()["server"]
        # one execution: the next id, and no trajectory after it
        assert info["id"] == first + 1, (first, info, before, after)
        with pytest.raises(DaemonError) as ei:
            c.call("trajectory_status", {"id": first + 2})
        assert ei.value.code == Code.NOT_FOUND
        # the tries that reached the daemon besides the executed one were answered from the
        # cache (none, when ZeroMQ dropped the first with its closed connection)
        tries = after["requests"] - before["requests"] - 1    # less the status call itself
        assert 1 <= tries <= len(reopened) + 1, (tries, reopened)
        assert after["deduplicated"] - before["deduplicated"] == tries - 1
        # the next upload gets the next id: nothing else was made meanwhile
        assert c.load_trajectory("sine")["id"] == first + 2


def test_a_request_sent_twice_on_one_connection_runs_once(daemon):
    """The daemon's side of a retry, without ZeroMQ's races: the same request id twice
    from one routing id gets the same reply twice, and runs once."""
    import msgpack
    import zmq

    from piezod.client.replies import new_routing_id
    from piezod.paths import endpoints
    from piezod.protocol import encode_request

    _, rd = daemon
    with Client(runtime_dir=rd, timeout=TRY_S, retries=0) as c:
        first = c.load_trajectory("ramp")["id"]
        before = c.status()["server"]
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.ROUTING_ID, new_routing_id())
        sock.connect(endpoints(rd)[0])
        try:
            req = encode_request("twice-1", "load_trajectory", {"name": "ramp"})
            sock.send(req)
            sock.send(req)
            replies = []
            for _ in range(2):
                assert sock.poll(int(10_000 * TRY_S)), "no reply in 10 s"
                replies.append(msgpack.unpackb(sock.recv(), raw=False))
        finally:
            sock.close(0)
        after = c.status()["server"]
        assert replies[0] == replies[1]
        assert replies[0]["ok"] and replies[0]["id"] == "twice-1"
        assert replies[0]["result"]["id"] == first + 1
        assert after["requests"] - before["requests"] == 3      # both tries and this status
        assert after["deduplicated"] - before["deduplicated"] == 1
        assert c.load_trajectory("ramp")["id"] == first + 2


def test_the_routing_id_is_random_not_zero_led_and_kept_across_reopens(daemon):
    _, rd = daemon
    import zmq

    with Client(runtime_dir=rd) as a, Client(runtime_dir=rd) as b:
        rid = a.routing_id
        assert len(rid) == 16 and rid[0] != 0 and rid != b.routing_id
        a._open()
        assert a.sock.getsockopt(zmq.ROUTING_ID) == rid
        assert a.hello()["protocol"] == 1


def test_a_late_answer_to_an_abandoned_request_is_not_taken_for_the_next(daemon):
    proc, rd = daemon
    with Client(runtime_dir=rd, timeout=TRY_S, retries=0) as c:
        c.hello()
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            with pytest.raises(DaemonTimeout):
                c.load_trajectory("ramp")           # its answer comes after the daemon goes on
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        # the same routing id: the late answer reaches this client's new socket, and
        # must not be returned as the answer to this request
        assert c.hello()["protocol"] == 1
        assert "state" in c.status()


def test_an_error_whose_id_the_daemon_could_not_read_is_raised_not_a_timeout(daemon):
    _, rd = daemon
    with Client(runtime_dir=rd, timeout=TRY_S, retries=1) as c:
        with pytest.raises(DaemonError) as ei:
            c.call("status", "x")                   # params not a map
        assert ei.value.code == Code.BAD_PARAMS and "params" in ei.value.message
        with pytest.raises(DaemonError) as ei:
            c.call("no_such_command")
        assert ei.value.code == Code.UNKNOWN_COMMAND


# ---------------------------------------------------------------- replies the client checks
MINE = object()          # stands for the request's own id in the fake daemon's answers


def _env(**kw) -> dict:
    return {"v": 1, **kw}


def _fake_daemon(rd, answers: list):
    """A ROUTER on rd's command endpoint, in a thread, that answers the first request with
    `answers` in order: maps (MINE as a value is the request's id) packed with msgpack, or
    raw bytes as they are.  Closes after them, or after 5 s without a request."""
    import threading

    import msgpack
    import zmq

    from piezod.paths import endpoints

    router = zmq.Context.instance().socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    router.bind(endpoints(rd)[0])

    def serve() -> None:
        try:
            if router.poll(5000):
                ident, env = router.recv_multipart()[:2]
                rid = msgpack.unpackb(env, raw=False)["id"]
                for a in answers:
                    if isinstance(a, dict):
                        a = msgpack.packb({k: rid if v is MINE else v for k, v in a.items()})
                    router.send_multipart([ident, a])
        finally:
            router.close(0)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    return t


def test_an_error_answered_with_id_null_is_raised_not_a_timeout(tmp_path):
    err = {"code": 4, "name": "BAD_PARAMS", "message": "params must be a map"}
    t = _fake_daemon(tmp_path, [_env(id=None, ok=False, error=err)])
    with Client(runtime_dir=tmp_path, timeout=5.0, retries=0) as c:
        with pytest.raises(DaemonError) as ei:
            c.call("status")
    t.join(5)
    assert ei.value.code == Code.BAD_PARAMS and "could not read the request's id" in str(ei.value)


def test_a_late_answer_is_skipped_and_the_one_with_this_id_returned(tmp_path):
    t = _fake_daemon(tmp_path, [_env(id="someone-else-1", ok=True, result="stale"),
                                _env(id=None, ok=True, result="no id"),
                                _env(id=MINE, ok=True, result="mine")])
    with Client(runtime_dir=tmp_path, timeout=5.0, retries=0) as c:
        assert c.call("status") == "mine"
    t.join(5)


@pytest.mark.parametrize("reply,what", [(b"\xc1not msgpack", "not msgpack"),
                                        (b"\x93\x01\x02\x03", "not a reply"),
                                        (_env(id=MINE, ok="yes"), "not a reply"),
                                        ({"v": 2, "id": MINE, "ok": True},
                                         "protocol version 2")])
def test_what_is_not_a_reply_is_a_clear_error(tmp_path, reply, what):
    from piezod.client import BadReply

    t = _fake_daemon(tmp_path, [reply])
    with Client(runtime_dir=tmp_path, timeout=5.0, retries=0) as c:
        with pytest.raises(BadReply, match=what):
            c.call("status")
    t.join(5)


def test_an_error_with_fields_of_the_wrong_types_is_still_an_error(tmp_path):
    t = _fake_daemon(tmp_path, [_env(id=MINE, ok=False, error={"code": "x", "name": 5})])
    with Client(runtime_dir=tmp_path, timeout=5.0, retries=0) as c:
        with pytest.raises(DaemonError) as ei:
            c.call("status")
    t.join(5)
    assert ei.value.code == 0 and ei.value.name == "?"
