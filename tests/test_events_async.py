"""Events on the telemetry PUB, the AsyncClient that awaits them, and Client shared between
threads (issue 19, parts 3 and 4), against a real daemon on the simulated plant."""

from __future__ import annotations

import asyncio
import threading

import pytest

from piezod.client import Client, DaemonError, NotOnTarget
from piezod.client.aio import AsyncClient
from piezod.protocol import Code
from helpers import RATE, start_sim_daemon, stop_daemon, wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    rd = tmp_path_factory.mktemp("events")
    proc = start_sim_daemon(rd)
    with Client(runtime_dir=rd) as c:
        c.enable()
        wait_for(lambda: c.status()["state"] == "running", what="closed loop")
    yield rd
    stop_daemon(proc)


def test_a_move_gives_started_done_and_on_target_at_its_ticks(daemon):
    import msgpack
    import zmq

    with Client(runtime_dir=daemon) as c:
        hello = c.hello()
        sub = c.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        for topic in (b"events/", b"status/"):
            sub.setsockopt(zmq.SUBSCRIBE, topic)
        sub.connect(c.telemetry_endpoint)
        try:
            # a status publication (2 Hz) received: both subscriptions are in force
            while True:
                assert sub.poll(5000), "no status publication in 5 s"
                if sub.recv_multipart()[0] == b"status/":
                    break
            r = c.move_to(21e-6, on_target=True)
            got = []
            while not any(e["event"] == "on_target" and e["on_target"]
                          and e.get("id") == r["id"] for e in got):
                assert sub.poll(5000), ("no on_target event in 5 s", got)
                parts = sub.recv_multipart()
                if parts[0] == b"events/":
                    got.append(msgpack.unpackb(parts[1], raw=False))
        finally:
            sub.close(0)
    names = [(e["event"], e.get("id")) for e in got if e.get("id") == r["id"]]
    assert names[-3:] == [("started", r["id"]), ("done", r["id"]), ("on_target", r["id"])]
    ev = {e["event"]: e for e in got if e.get("id") == r["id"]}
    assert ev["started"]["time"] == pytest.approx(r["start_time"], abs=0.5 / RATE)
    assert ev["done"]["time"] == pytest.approx(r["start_time"] + r["duration"], abs=1.5 / RATE)
    assert ev["started"]["kind"] == "move"
    clock = hello["clock"]
    for e in got:     # host clocks of the tick: the loop's schedule, and the wall clock
        assert e["monotonic"] == pytest.approx(clock["tick0_monotonic"] + e["time"], abs=1e-6)
        assert e["realtime"] == pytest.approx(clock["tick0_realtime"] + e["time"], abs=1e-6)


def test_the_async_client_awaits_a_move_on_its_events(daemon):
    async def main():
        async with AsyncClient(runtime_dir=daemon) as c:
            done = []
            for x in (18e-6, 20e-6, 19e-6):
                r = await c.move_to(x, on_target=True)
                st = await c.status()
                assert st["on_target"] and abs(st["setpoint"] - x) < 1e-12
                ts = await c.call("trajectory_status", {"id": r["id"]})
                assert ts["on_target"] is True
                done.append(r["id"])
            # errors are the daemon's, raised at once
            with pytest.raises(DaemonError) as ei:
                await c.call("move_to", {"x": 1.0})
            assert ei.value.code == Code.LIMIT
            # concurrent coroutines take turns on the one socket
            replies = await asyncio.gather(*(c.status() for _ in range(20)))
            assert all(r["state"] == "running" for r in replies)
            return done
    ids = asyncio.run(main())
    assert len(ids) == 3 and ids == sorted(ids) and len(set(ids)) == 3


def test_the_async_client_says_a_cancelled_trajectory_will_not_be_on_target(daemon):
    async def main():
        async with AsyncClient(runtime_dir=daemon) as c:
            info = await c.load_trajectory("sine")
            s = await c.start_trajectory(info["id"], approach=True)
            await c.call("cancel_trajectory", {"id": info["id"]})
            with pytest.raises(NotOnTarget, match="cancelled"):
                await c.wait_on_target(s["id"], timeout=30)
            async for block in c.subscribe(timeout=5):
                assert block.data.shape[1] == len(block.fields)
                break
    asyncio.run(main())


def test_one_client_shared_by_threads_gets_each_its_own_reply(daemon):
    errors: list = []
    with Client(runtime_dir=daemon) as c:
        def work(k):
            try:
                for _ in range(50):
                    st = c.call("trajectory_status", {"id": k})
                    assert st["id"] == k
            except Exception as exc:          # noqa: BLE001 - reported below
                errors.append(exc)
        ids = [c.load_trajectory("ramp")["id"] for _ in range(4)]
        threads = [threading.Thread(target=work, args=(k,)) for k in ids]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
    assert errors == []
