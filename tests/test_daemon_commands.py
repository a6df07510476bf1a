"""The daemon's command handlers in-process: a real RtLoop on the simulated plant at 1 kHz,
no subprocess and no sockets; handlers called through the command table.

Waits are polls with generous deadlines; `serve_until` also does the serve loop's
periodic work, as `Daemon.serve` does between polls."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

from piezod.daemon.commands import COMMANDS, TEST_COMMANDS
from piezod.daemon.config import parse_config
from piezod.daemon.registry import Registry, TrajState
from piezod.daemon.server import Daemon, DaemonConfig
from piezod.protocol import Code, ProtocolError, decode_reply, encode_request
from piezod.records import FIELD_NAMES

RATE = 1000.0                         # Hz
TRAJ = FIELD_NAMES.index("traj")      # the record column of the trajectory id
ROOT = Path(__file__).resolve().parent.parent


def until(pred, timeout=10.0, what="", d=None):
    """pred()'s first true value, polled (with the serve loop's periodic work when d is given)
    until `timeout` s."""
    deadline = time.monotonic() + timeout
    while True:
        if d is not None:
            d.periodic()
        v = pred()
        if v:
            return v
        assert time.monotonic() < deadline, f"not within {timeout} s: {what}"
        time.sleep(0.002)


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    # position limits that admit the excitation signals' 0-150 V (-2.60 to 41.04 um)
    cfg = parse_config("").override(**{"daemon.runtime_dir": str(tmp_path_factory.mktemp("rt")),
                                       "daemon.rate": RATE, "limits.x_min": -2.6e-6,
                                       "limits.x_max": 41.04e-6})
    daemon = Daemon(DaemonConfig.from_config(cfg))
    daemon.start_loop()
    yield daemon
    daemon.stop_loop()


def call(d, name, frames=(), **params):
    return d.commands[name].handler(d, params, list(frames))


def taken(d):
    """Wait until the loop has taken every request made so far (and held what an abort
    stopped), as the dispatcher does before an ordered command."""
    until(lambda: not d.settling(), d=d, what="the loop takes the requests")


def enabled(d):
    if d.loop.state != "running":
        call(d, "enable_output")
        until(lambda: d.loop.state == "running", what="running")


def finished(d, tid, timeout=10.0):
    return until(lambda: call(d, "trajectory_status", id=tid)["state"] in ("done", "cancelled"),
                 timeout, f"trajectory {tid} ends", d=d)


def doc_commands() -> set[str]:
    """The command names in docs/protocol.md's table under "## Commands" (first column)."""
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split("\n## Commands\n", 1)[1].split("\n## ", 1)[0]
    names: set[str] = set()
    for line in section.splitlines():
        cells = line.split("|")
        if len(cells) < 3 or cells[1].strip() in ("cmd", "---"):
            continue
        names.update(re.findall(r"`([^`]+)`", cells[1]))
    return names


def test_the_protocol_document_lists_exactly_the_command_table():
    assert doc_commands() == set(COMMANDS)
    assert not set(TEST_COMMANDS) & set(COMMANDS)


def test_excite_knows_the_signals_the_offline_tools_know():
    from piezod.daemon.commands.excite import SIGNALS
    from piezod.offline.identify import SIGNALS as OFFLINE

    assert SIGNALS == OFFLINE


def test_hello_lists_the_command_table(d):
    h = call(d, "hello")
    assert h["commands"] == sorted(d.commands)
    assert set(COMMANDS) <= set(h["commands"]) <= set(COMMANDS) | set(TEST_COMMANDS)
    assert h["rate_hz"] == RATE and h["units"]["position"] == "m"


def test_enable_and_disable_answer_at_once_with_reached(d):
    call(d, "disable_output")
    until(lambda: d.loop.state == "idle", what="idle")
    r = call(d, "enable_output")
    assert r["requested"] == "running" and r["reached"] == (r["state"] == "running")
    until(lambda: d.loop.state == "running", what="running")
    assert call(d, "enable_output") == {"requested": "running", "state": "running",
                                        "reached": True}
    assert not d.loop.enable_refused and call(d, "status")["enable_refused"] is False
    r = call(d, "disable_output")
    assert r["requested"] == "idle" and r["reached"] == (r["state"] == "idle")
    until(lambda: d.loop.state == "idle", what="idle")
    assert call(d, "disable_output")["reached"] is True
    assert call(d, "clear_fault") == {"requested": None, "state": "idle", "reached": True}


def test_move_to_answers_and_the_setpoint_arrives(d):
    enabled(d)
    r = call(d, "move_to", x=15e-6)
    assert r["samples"] > 0 and 0 < r["duration"] < 4.0
    assert r["start_time"] > d.loop.tick / RATE            # it starts ahead of now
    assert finished(d, r["id"])
    assert call(d, "trajectory_status", id=r["id"])["state"] == "done"
    assert d.loop.setpoint_state(d.loop.tick)[0] == pytest.approx(15e-6, abs=1e-12)
    until(lambda: abs(call(d, "status")["setpoint"] - 15e-6) < 1e-12, what="the setpoint")


def test_status_changes_nothing(d):
    enabled(d)
    taken(d)
    before = ({t.id: t.state for t in d.registry}, d.cp, d.loop.state, d.retune)
    for _ in range(5):
        st = call(d, "status")
    assert ({t.id: t.state for t in d.registry}, d.cp, d.loop.state, d.retune) == before
    assert st["state"] == "running" and st["controller_refused"] is None


def test_the_gains_come_back_after_an_excitation_in_the_serve_loop_not_in_status(d):
    enabled(d)
    call(d, "move_to", x=12e-6)
    finished(d, max(t.id for t in d.registry))
    kind = d.cp.kind
    info = call(d, "excite", signal="sine", settle=0.0)
    assert d.cp.kind == "open"
    call(d, "abort")
    until(lambda: not d.loop.requests_pending, what="the hold taken")    # no periodic work
    d.refresh()
    assert d.registry.get(info["id"]).state is TrajState.CANCELLED
    for _ in range(3):
        call(d, "status")
    assert d.cp.kind == "open"                              # reading status restored nothing
    until(lambda: d.cp.kind == kind and d.excite is None and d.retune is None, d=d,
          what="the gains restored by the periodic work")
    assert d.controller_refused is None
    # had the loop not taken the excitation from its mailbox yet, it is held once it does
    until(lambda: d.loop.mailbox() is None, d=d, what="the mailbox empties")
    until(lambda: (lambda p: p[0] == p[2])(d.loop.progress()), d=d, what="nothing plays")


def test_a_trajectory_asked_for_while_the_mailbox_is_full_waits_in_python(d):
    # ... and supersedes the one in the mailbox, which the loop takes back unplayed: a move
    # asked for now is not put off until a trajectory queued for later has played
    enabled(d)
    taken(d)
    # from mid-range: held where the loop was enabled, at 0 V, the setpoint is at x_min
    # give or take the sensor's noise, and a hold there may be outside the limits
    finished(d, call(d, "move_to", x=20e-6)["id"])
    x0 = d.loop.setpoint_state(d.loop.tick)[0]
    hold = call(d, "load_trajectory", frames=[np.full(200, x0).tobytes()],
                x={"frame": 1, "dtype": "<f8", "shape": [200]})
    a = call(d, "start_trajectory", id=hold["id"], at=d.loop.tick / RATE + 1.0)
    assert d.loop.mailbox() == (a["id"], round(a["start_time"] * RATE))   # in the mailbox
    seq0 = d.loop.seq
    t0 = time.monotonic()
    b = call(d, "move_to", x=x0 + 1e-6)
    assert time.monotonic() - t0 < 0.5                      # answered without waiting
    waiting = d.registry.waiting
    assert waiting is not None and waiting.id == b["id"] and not waiting.handed
    assert b["start_time"] < a["start_time"]                 # now, not after it
    assert d.registry.get(a["id"]).state is TrajState.CANCELLED      # superseded
    assert finished(d, b["id"]) and call(d, "trajectory_status", id=b["id"])["state"] == "done"
    assert d.loop.withdrawn_id == a["id"]
    until(lambda: d.loop.tick > round(a["start_time"] * RATE) + 10, d=d, what="a's start passed")
    assert a["id"] not in d.loop.records(seq0, d.loop.seq)[:, TRAJ]     # it never played
    assert d.registry.waiting is None
    assert d.loop.setpoint_state(d.loop.tick)[0] == pytest.approx(x0 + 1e-6, abs=1e-12)


def test_an_aborted_trajectory_in_the_mailbox_never_plays_on(d):
    enabled(d)
    taken(d)
    assert finished(d, call(d, "move_to", x=10e-6)["id"])   # inside the limits, wherever
    x0 = d.loop.setpoint_state(d.loop.tick)[0]             # earlier tests left the stage
    x = np.concatenate([np.full(50, x0), x0 + 0.25e-6 * (1 - np.cos(np.linspace(0, np.pi, 350)))])
    up = call(d, "load_trajectory", frames=[x.tobytes()],
              x={"frame": 1, "dtype": "<f8", "shape": [400]})
    a = call(d, "start_trajectory", id=up["id"], at=d.loop.tick / RATE + 0.5, approach=True)
    assert d.loop.mailbox() is not None
    call(d, "abort")
    # the loop takes it back from its mailbox with the hold: it never plays
    until(lambda: d.loop.mailbox() is None and not d.settling(), d=d, what="taken back")
    playing, _, done, _ = d.loop.progress()
    assert d.loop.withdrawn_id == a["id"] and playing < a["id"]
    assert abs(d.loop.setpoint_state(d.loop.tick)[0] - x0) < 0.05e-6
    assert call(d, "trajectory_status", id=a["id"])["state"] == "cancelled"
    assert finished(d, call(d, "move_to", x=x0 + 1e-6)["id"])


@pytest.mark.parametrize("name", ["trajectory_status", "start_trajectory", "cancel_trajectory"])
@pytest.mark.parametrize("tid", [99999, "7", None, True])
def test_an_unknown_trajectory_id_gets_not_found(d, name, tid):
    enabled(d)
    with pytest.raises(ProtocolError) as ei:
        call(d, name, id=tid)
    assert ei.value.code == Code.NOT_FOUND and "no trajectory with id" in ei.value.message


class FakeRouter:
    def __init__(self):
        self.sent = []

    def send_multipart(self, parts, copy=True):
        self.sent.append(parts)


def test_enable_then_move_at_once_runs_the_move_after_the_loop_took_the_enable(d):
    call(d, "disable_output")
    until(lambda: d.loop.state == "idle", what="idle")
    sock = FakeRouter()
    d.dispatch.handle(sock, [b"id1", encode_request(1, "enable_output")])
    d.dispatch.handle(sock, [b"id1", encode_request(2, "move_to", {"x": 14e-6})])
    until(lambda: d.dispatch.run_parked() or len(sock.sent) == 2, d=d, what="both replies")
    replies = [decode_reply(p[-1]) for p in sock.sent]
    assert [r["id"] for r in replies] == [1, 2] and all(r["ok"] for r in replies), replies
    assert replies[0]["result"]["requested"] == "running"
    finished(d, replies[1]["result"]["id"])
    # a retry of the same id from the same client is answered from the cache, not run again
    n = len(d.registry)
    d.dispatch.handle(sock, [b"id1", encode_request(2, "move_to", {"x": 14e-6})])
    assert decode_reply(sock.sent[-1][-1]) == replies[1] and len(d.registry) == n


def _traj(r: Registry, kind="upload"):
    return r.new(kind, np.zeros(10), np.zeros(10), np.zeros(10))


def test_registry_states_follow_the_loop_progress():
    r = Registry(keep=3)
    t = _traj(r)
    assert t.state is TrajState.LOADED and r.get(t.id) is t
    r.queue(t, start_tick=100, handed=True)
    r.refresh(playing=0, done=0)
    assert t.state is TrajState.QUEUED and r.active() == [t]
    r.refresh(playing=t.id, done=0)
    assert t.state is TrajState.RUNNING and r.running() is t
    r.refresh(playing=t.id, done=t.id)
    assert t.state is TrajState.DONE and r.active() == []
    # a newer one supersedes an active one; cancel ends the rest
    u, w = _traj(r), _traj(r)
    r.queue(u, 200, handed=True)
    r.refresh(playing=u.id, done=t.id)
    r.queue(w, 300, handed=True)
    assert u.state is TrajState.CANCELLED and w.state is TrajState.QUEUED
    r.refresh(playing=w.id, done=u.id)
    r.cancel_active()
    r.refresh(playing=w.id, done=u.id)
    assert w.state is TrajState.CANCELLED
    with pytest.raises(ProtocolError) as ei:
        r.get(12345)
    assert ei.value.code == Code.NOT_FOUND


def test_registry_waiting_handoff_abort_and_cap():
    r = Registry(keep=3)
    t = _traj(r)
    r.queue(t, 100, handed=False)
    assert r.waiting is t
    r.refresh(playing=t.id, done=0)              # not handed: the loop cannot play it
    assert t.state is TrajState.QUEUED
    assert r.handoff(lambda t: False) is None and r.waiting is t      # mailbox still full
    assert r.handoff(lambda t: True) is t and t.handed and r.waiting is None
    r.refresh(playing=t.id, done=0)
    assert t.state is TrajState.RUNNING
    u = _traj(r, "move")
    r.queue(u, 200, handed=True)
    r.abort()
    assert u.state is TrajState.CANCELLED and r.waiting is None
    assert r.must_hold(playing=u.id, done=t.id)                # taken after the abort: hold
    assert not r.must_hold(playing=u.id, done=u.id)            # held
    v = _traj(r)
    assert not r.must_hold(playing=v.id, done=u.id)            # newer than the abort
    for _ in range(5):
        _traj(r)
    assert len(r) == 3 and r.get(max(x.id for x in r)).state is TrajState.LOADED


def test_set_controller_answers_at_once_and_the_loop_s_verdict_follows(d):
    enabled(d)
    taken(d)
    until(lambda: not d.registry.active(), d=d, what="no trajectory active")
    eta = d.cp.eta
    r = call(d, "set_controller", eta=eta * 1.5)
    assert r["eta"] == pytest.approx(eta * 1.5) and d.retune is not None
    until(lambda: d.retune is None, d=d, what="the verdict")
    assert d.controller_refused is None and d.cp.eta == pytest.approx(eta * 1.5)
    call(d, "set_controller", eta=eta)
    until(lambda: d.retune is None, d=d, what="the verdict")


def test_a_refused_retune_puts_the_previous_gains_back_and_says_so():
    from types import SimpleNamespace

    from piezod.daemon.commands.controller import Retune, check_retune
    from piezod.gains import default_gains

    old, new = default_gains("smcpe-pid"), default_gains("smcpe")
    loop = SimpleNamespace(params_pending=True, params_refused=True)
    fake = SimpleNamespace(loop=loop, cp=new, retune=Retune(old, new), controller_refused=None,
                           excite=None)
    check_retune(fake)                           # not applied yet: nothing known
    assert fake.cp is new and fake.retune is not None
    loop.params_pending = False
    check_retune(fake)
    assert fake.cp is old and fake.retune is None
    assert "refused the smcpe gains" in fake.controller_refused


@pytest.mark.parametrize("kind", ["xx", "", "SMCPE"])
def test_an_unknown_controller_kind_is_bad_params_and_changes_nothing(d, kind):
    before = call(d, "get_controller")
    with pytest.raises(ProtocolError) as ei:
        call(d, "set_controller", kind=kind)
    assert ei.value.code == Code.BAD_PARAMS and "kind must be one of" in ei.value.message
    assert call(d, "get_controller") == before


def test_commands_parked_at_shutdown_are_answered_busy(d):
    """A parked command still gets a coded reply when the daemon goes away."""
    from piezod.daemon.dispatch import _Request

    class Outbox:                       # stands in for the ROUTER socket: what was sent
        sent: list = []

        def send_multipart(self, parts):
            self.sent.append(parts)

    box = Outbox()
    req = _Request(box, [b"client"], 7, d.commands["enable_output"], {}, [], time.monotonic() + 1)
    d.dispatch.parked.append(req)
    d.dispatch.refuse_parked("the daemon is shutting down")
    assert not d.dispatch.parked and len(box.sent) == 1
    route, raw = box.sent[0]
    reply = decode_reply(raw)
    assert route == b"client" and reply["id"] == 7 and reply["ok"] is False
    assert reply["error"]["code"] == Code.BUSY and "shutting down" in reply["error"]["message"]


def test_after_a_fault_mid_trajectory_the_next_move_starts_where_the_stage_is(d):
    """The loop drops a trajectory a fault interrupted when it is enabled again, and says so:
    the next plan starts from the held position, not from the dead trajectory's samples."""
    enabled(d)
    taken(d)
    assert finished(d, call(d, "move_to", x=10e-6)["id"])
    up = d.commands["load_trajectory"].handler(d, {"name": "sine"}, [])
    t = call(d, "start_trajectory", id=up["id"], approach=True)
    until(lambda: call(d, "trajectory_status", id=t["id"])["state"] == "running", d=d,
          what="running")
    d.loop.stall(0.2)                   # 200 late ticks in a row: an overrun fault
    until(lambda: d.loop.state == "fault", d=d, what="fault")
    tick = d.loop.tick                  # the late ticks caught up, or they fault it again
    until(lambda: d.loop.tick > tick + 300 and d.loop.records(d.loop.seq - 1, d.loop.seq)[0][8]
          < 1e-3, d=d, what="on time again")
    call(d, "clear_fault")
    until(lambda: d.loop.state == "idle", d=d, what="idle")
    r = call(d, "enable_output")
    until(lambda: d.loop.state == "running", d=d,
          what=f"running again ({r}, {d.loop.state}, refused {d.loop.enable_refused}, "
               f"fault {d.loop.fault})")
    taken(d)
    playing, _, done, _ = d.loop.progress()
    assert done >= t["id"]                               # reported, not left playing
    assert call(d, "trajectory_status", id=t["id"])["state"] in ("done", "cancelled")
    held = d.loop.setpoint_state(d.loop.tick)[0]
    x_now = d.loop.records(d.loop.seq - 1, d.loop.seq)[0][1]
    assert abs(held - x_now) < 1e-6                      # the hold is where the stage is
    seq0 = d.loop.seq
    m = call(d, "move_to", x=held + 1e-6)
    assert finished(d, m["id"])
    xd = d.loop.records(seq0, d.loop.seq)[:, 2]          # from the hold through the move
    assert np.max(np.abs(np.diff(xd))) < 0.05e-6         # no step in the setpoint


def test_an_excitation_the_registry_refuses_leaves_the_gains_alone(d):
    # before: the open loop was put in force first, and a LIMIT from the registry left it
    # on with no excitation to restore the gains after
    enabled(d)
    taken(d)
    until(lambda: d.retune is None and d.excite is None, d=d, what="no change pending")
    before, room = d.cp, d.registry.max_bytes
    d.registry.max_bytes = 1                       # no room for anything new
    try:
        with pytest.raises(ProtocolError) as e:
            call(d, "excite", signal="sine", settle=0.0)
    finally:
        d.registry.max_bytes = room
    assert e.value.code == Code.LIMIT
    assert d.cp == before and d.excite is None and d.retune is None


def test_an_ideal_step_faster_than_v_max_is_refused_and_one_with_a_rise_is_taken(d):
    load = d.commands["load_trajectory"].handler
    with pytest.raises(ProtocolError) as ei:
        load(d, {"name": "step-10um"}, [])
    assert ei.value.code == Code.LIMIT
    assert "than a tick allows at the velocity limit" in ei.value.message and "sample 50" in ei.value.message
    assert load(d, {"name": "step-10um", "params": {"rise": 0.03}}, [])["samples"] == 850
    assert load(d, {"name": "step-1um"}, [])["samples"] == 850    # 1 um in a tick: v_max
