"""Issue 16's retry cache, gaps the audit found (items 11 and 12), as piezod/daemon/dispatch.py
states the rules:

- a `readonly` command's reply is not stored: its retry (the same id, the same connection)
  runs again and gets a fresh reply, an error included; any other command's retry gets the
  stored reply and does not run again (item 11). Through the real Dispatcher over a real
  ROUTER/DEALER pair (tests/test_fuzz_requests.py's Link), the daemon in-process.
- `retry_key`: a string id of UNIQUE_ID (32) or more characters is known by itself, from
  any connection; any other id (shorter, or not a string) only with the connection's
  routing id (item 12). A real daemon (subprocess) and two DEALERs with their own routing
  ids."""

from __future__ import annotations

import msgpack
import pytest
import zmq

from piezod.client import Client
from piezod.client.replies import new_routing_id
from piezod.daemon.dispatch import UNIQUE_ID
from piezod.paths import endpoints
from piezod.protocol import encode_request
from helpers import in_process_daemon, start_sim_daemon, stop_daemon
from test_fuzz_requests import Link, link, until  # noqa: F401  (link: the fuzz tests' fixture)

RATE = 1000.0                         # Hz


# ---------------------------------------------------------------- item 11, in-process

@pytest.fixture(scope="module")
def d(tmp_path_factory):
    with in_process_daemon(tmp_path_factory.mktemp("rt"), rate=RATE) as daemon:
        yield daemon




def _twice(link: Link, rid: str, cmd: str, params: dict | None = None, between=None):
    """The same request (same id, same connection) twice, `between()` run in between; both
    replies."""
    msg = encode_request(rid, cmd, params)
    (a,) = link.exchange([msg])
    if between is not None:
        between()
    (b,) = link.exchange([msg])
    assert a["id"] == b["id"] == rid
    return a, b


def test_a_retried_readonly_command_gets_a_fresh_reply(d, link):
    link.ok("enable_output")
    until(lambda: d.loop.state == "running", d, what="running")
    dedup = d.stats["deduplicated"]

    def ticks(n):
        seq = d.loop.seq
        return lambda: until(lambda: d.loop.seq > seq + n, d, what=f"{n} ticks")

    a, b = _twice(link, "ro-status", "status", between=ticks(20))
    assert b["result"]["seq"] > a["result"]["seq"] + 20        # run again, not the stored one
    assert b["result"]["time"] > a["result"]["time"]
    assert b["result"]["server"]["requests"] == a["result"]["server"]["requests"] + 1
    a, b = _twice(link, "ro-snapshot", "snapshot", {"seconds": 0.01}, between=ticks(20))
    assert b["result"]["seq"] > a["result"]["seq"] + 20
    # a change in between shows in the retry's reply
    eta = d.cp.eta

    def retune():
        link.ok("set_controller", {"eta": eta * 1.5})
        until(lambda: d.retune is None, d, what="the retune applied")
    a, b = _twice(link, "ro-gains", "get_controller", between=retune)
    assert a["result"]["eta"] == eta and b["result"]["eta"] == eta * 1.5
    link.ok("set_controller", {"eta": eta})
    until(lambda: d.retune is None, d, what="the gains back")
    # and an error is not stored either: NOT_FOUND, then the trajectory exists
    tid = d.registry.last_id + 1
    a, b = _twice(link, "ro-traj", "trajectory_status", {"id": tid},
                  between=lambda: link.ok("load_trajectory", {"name": "ramp"}))
    assert not a["ok"] and a["error"]["name"] == "NOT_FOUND"
    assert b["ok"] and b["result"]["id"] == tid and b["result"]["state"] == "loaded"
    assert d.stats["deduplicated"] == dedup                    # none answered from the store


def test_a_retried_command_that_changes_something_gets_the_stored_reply(d, link):
    link.ok("enable_output")
    until(lambda: d.loop.state == "running", d, what="running")
    until(lambda: not d.registry.active() and not d.settling(), d, what="at rest")
    x = d.loop.setpoint_state(d.loop.tick)[0]
    target = 12e-6 if abs(x - 12e-6) > 1e-6 else 10e-6
    n, dedup = d.registry.last_id, d.stats["deduplicated"]

    def done():
        until(lambda: not d.registry.active(), d, what="the move done")
    a, b = _twice(link, "ord-move", "move_to", {"x": target}, between=done)    # ordered
    assert a["ok"] and b == a, (a, b)                          # the stored reply
    assert d.registry.last_id == n + 1 and not d.registry.active()     # moved once, not again
    assert d.stats["deduplicated"] == dedup + 1
    a, b = _twice(link, "ord-load", "load_trajectory", {"name": "ramp"})   # neither
    assert a["ok"] and b == a and d.registry.last_id == n + 2
    assert d.stats["deduplicated"] == dedup + 2
    # the next request with a new id runs
    assert link.ok("load_trajectory", {"name": "ramp"})["id"] == n + 3


# ---------------------------------------------------------------- item 12, a real daemon

@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    rd = tmp_path_factory.mktemp("retry-ids")
    proc = start_sim_daemon(rd)
    yield rd
    stop_daemon(proc)


class Dealer:
    """A DEALER on the daemon with a routing id of its own."""

    def __init__(self, rd) -> None:
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.routing_id = new_routing_id()
        self.sock.setsockopt(zmq.ROUTING_ID, self.routing_id)
        self.sock.connect(endpoints(rd)[0])

    def ask(self, rid, cmd: str, params: dict | None = None) -> dict:
        self.sock.send(encode_request(rid, cmd, params))
        assert self.sock.poll(10_000), "no reply in 10 s"
        rep = msgpack.unpackb(self.sock.recv(), raw=False)
        assert rep["id"] == rid and rep["ok"], rep
        return rep

    def close(self) -> None:
        self.sock.close(0)


@pytest.fixture
def two(daemon):
    a, b = Dealer(daemon), Dealer(daemon)
    assert a.routing_id != b.routing_id
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def _counters(rd) -> tuple[int, dict]:
    """The id the next upload gets (it makes one), and the server counters before it."""
    with Client(runtime_dir=rd, timeout=5.0, retries=0) as c:
        before = c.status()["server"]
        return c.load_trajectory("ramp")["id"] + 1, before


def test_a_long_id_is_a_retry_from_any_connection(daemon, two):
    a, b = two
    rid = "f" * 16 + "-cafe-" + "0" * 10 + "1"            # 33 characters, as a Client's
    assert len(rid) >= UNIQUE_ID
    nxt, before = _counters(daemon)
    ra = a.ask(rid, "load_trajectory", {"name": "ramp"})
    rb = b.ask(rid, "load_trajectory", {"name": "ramp"})    # another routing id
    assert ra["result"]["id"] == nxt and rb == ra             # ran once, the same reply
    after_next, after = _counters(daemon)
    assert after_next == nxt + 2                              # only ours and _counters' since
    assert after["deduplicated"] - before["deduplicated"] == 1
    assert after["requests"] - before["requests"] == 4        # status, load, two tries


@pytest.mark.parametrize("rid", ["s-1", "x" * (UNIQUE_ID - 1), 7],
                         ids=["short", "31-characters", "integer"])
def test_any_other_id_is_a_retry_only_from_the_same_connection(daemon, two, rid):
    a, b = two
    nxt, before = _counters(daemon)
    ra = a.ask(rid, "load_trajectory", {"name": "ramp"})
    rb = b.ask(rid, "load_trajectory", {"name": "ramp"})    # the same id, another connection
    assert ra["result"]["id"] == nxt and rb["result"]["id"] == nxt + 1      # ran twice
    again = a.ask(rid, "load_trajectory", {"name": "ramp"})  # a's own retry: the stored reply
    assert again == ra
    after_next, after = _counters(daemon)
    assert after_next == nxt + 3
    assert after["deduplicated"] - before["deduplicated"] == 1
