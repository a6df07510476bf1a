"""Issue 16 on apt, gaps the audit found (items 7 and 8).

- Item 7: the envelope's u_max on apt is min([limits] u_max, apt.voltage_limit)
  (DaemonConfig.from_config), and set_controller refuses a u_max above the KPZ101's
  configured limit with LIMIT, the gains unchanged: an in-process daemon on the apt backend
  over the in-process emulator's pseudo-terminals (marked hil, as the other emulator tests).
- Item 8: the emulator's fault injection is seeded: `piezod emulate --seed N` (a subprocess)
  twice with the same seed and the same requests, corruption and garbage on, sends the same
  bytes back; another seed sends other bytes.

Every wait polls with a deadline."""

from __future__ import annotations

import os
import select
import time

import pytest

from piezod.daemon.config import ConfigError, parse_config
from piezod.daemon.server import Daemon, DaemonConfig
from piezod.hw.apt import codec
from piezod.hw.apt.codec import MsgId, Parser
from piezod.hw.apt.emulator import Emulator as InProcessEmulator
from piezod.protocol import Code, ProtocolError
from piezod.testing.apt import EmulatorProcess

RATE = 250.0                 # Hz, as the other apt tests

APT = ('[daemon]\nbackend = "{backend}"\n{daemon}[apt]\nkpz101 = "{kpz}"\nksg101 = "{ksg}"\n'
       'voltage_limit = "{limit} V"\n{apt}')


# ---------------------------------------------------------------- item 7

def _cfg(backend="apt", limit=75, u_max=None, kpz="/dev/ttyUSB0", ksg="/dev/ttyUSB1",
         daemon="", apt=""):
    text = APT.format(backend=backend, daemon=daemon, kpz=kpz, ksg=ksg, limit=limit, apt=apt)
    if u_max is not None:
        text += f'[limits]\nu_max = "{u_max} V"\n'
    return parse_config(text)


@pytest.mark.parametrize("backend,limit,u_max,want", [
    ("apt", 75, 75, 75.0), ("apt", 75, 60, 60.0), ("apt", 100, 75, 75.0),
    ("apt", 150, None, 150.0), ("sim", 75, None, 150.0)])
def test_the_envelope_s_u_max_is_the_lower_of_the_limits_and_the_kpz101_s(backend, limit,
                                                                          u_max, want):
    dc = DaemonConfig.from_config(_cfg(backend, limit, u_max))
    assert dc.loop.envelope.u_max == want       # sim: the KPZ101's limit is not in play


def test_the_envelope_is_bounded_by_the_kpz101_even_past_the_checks():
    # the configuration's checks refuse [limits] u_max above apt.voltage_limit ...
    with pytest.raises(ConfigError, match="limits.u_max: 150 V is above apt.voltage_limit"):
        _cfg("apt", 75)
    # ... and from_config bounds the envelope by the KPZ101's limit by itself
    cfg = _cfg("apt", 150)
    cfg.values["apt"]["voltage_limit"] = 75.0
    assert cfg.get("limits.u_max") == 150.0
    assert DaemonConfig.from_config(cfg).loop.envelope.u_max == 75.0


@pytest.fixture
def apt_daemon(tmp_path):
    """An in-process daemon on the apt backend at 250 Hz, the KPZ101 set to 75 V."""
    emu = InProcessEmulator(link_dir=tmp_path / "dev")
    emu.start()
    try:
        cfg = _cfg("apt", 75, 75, emu.kpz.port.path, emu.ksg.port.path,
                   daemon=f'rate = "{RATE:g} Hz"\nruntime_dir = "{tmp_path / "rt"}"\n',
                   # 200 ms, as the other apt tests: a VM stall of the I/O thread is not
                   # what this is about
                   apt='timeout = "200 ms"\n')
        d = Daemon(DaemonConfig.from_config(cfg))
        try:
            d.start_loop()
            yield d, emu
        finally:
            d.stop_loop()
    finally:
        emu.stop()


@pytest.mark.hil
def test_set_controller_above_the_kpz101_s_limit_is_limit_and_changes_nothing(apt_daemon):
    d, emu = apt_daemon
    assert emu.state()["kpz"]["voltage_limit"] == 75.0       # the device was set to it
    set_gains = d.commands["set_controller"].handler
    before = d.commands["get_controller"].handler(d, {}, [])
    assert before["u_max"] == 75.0
    assert d.commands["hello"].handler(d, {}, [])["limits"]["u_max"] == 75.0
    for u_max in (75.5, 100.0, 150.0):
        with pytest.raises(ProtocolError) as ei:
            set_gains(d, {"u_max": u_max}, [])
        assert ei.value.code == Code.LIMIT and "never widen" in ei.value.message, ei.value
        assert d.commands["get_controller"].handler(d, {}, []) == before
        assert d.retune is None and d.cp.u_max == 75.0
    # a new kind keeps the present limit, so it cannot widen it either
    with pytest.raises(ProtocolError) as ei:
        set_gains(d, {"kind": "pi", "u_max": 80.0}, [])
    assert ei.value.code == Code.LIMIT and d.cp.kind == before["kind"]
    # tightening is taken
    assert set_gains(d, {"u_max": 70.0}, [])["u_max"] == 70.0
    deadline = time.monotonic() + 5.0
    while d.retune is not None:
        d.periodic()
        assert time.monotonic() < deadline, "the retune's verdict"
        time.sleep(0.005)
    assert d.cp.u_max == 70.0 and d.controller_refused is None


# ---------------------------------------------------------------- item 8

KPZ_REQUESTS = [codec.hw_req_info(), codec.short(MsgId.MOD_REQ_CHANENABLESTATE),
                codec.short(MsgId.PZ_REQ_POSCONTROLMODE), codec.req_tpz_io_settings(),
                codec.short(MsgId.PZ_REQ_INPUTVOLTSSRC), codec.req_status_update()]
KSG_REQUESTS = [codec.hw_req_info(), codec.req_max_travel(), codec.req_tsg_io_settings()]
ROUNDS = 8                 # each list sent this many times
GARBAGE = 48               # bytes of garbage each device sends first
CORRUPT = 0.3              # the chance of a corrupted reply


def _requests(model: str) -> list[bytes]:
    """Requests whose replies do not depend on time (no readings): the same every run;
    the KPZ101's output set to a new code (disabled: nothing moves) between rounds."""
    if model == "KSG101":
        return KSG_REQUESTS * ROUNDS
    out = []
    for i in range(ROUNDS):
        out += [codec.set_output_volts(1000 * i + 7), codec.req_output_volts(), *KPZ_REQUESTS]
    return out


def _read(fd: int, n: int, timeout: float = 10.0) -> bytes:
    """n bytes from fd, waiting at most `timeout` s for them."""
    out = b""
    deadline = time.monotonic() + timeout
    while len(out) < n:
        left = deadline - time.monotonic()
        assert left > 0, f"{len(out)} of {n} bytes in {timeout} s"
        if select.select([fd], [], [], left)[0]:
            out += os.read(fd, n - len(out))
    return out


def _answered(req: bytes) -> bool:
    return int.from_bytes(req[:2], "little") != MsgId.PZ_SET_OUTPUTVOLTS


def _clean(tmp_path) -> dict[str, list[bytes]]:
    """Each device's reply to each request (b"" for none) on a clean link, read frame by
    frame; a corrupted reply has one bit flipped, never a byte more or less."""
    emu = EmulatorProcess(tmp_path / "dev-clean")
    try:
        out = {}
        for m, path in emu.paths.items():
            fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
            try:
                parser, replies = Parser(), []
                for req in _requests(m):
                    os.write(fd, req)
                    raw = b""
                    while _answered(req):
                        raw += _read(fd, 1)
                        if list(parser.feed(raw[-1:])):
                            break
                    replies.append(raw)
            finally:
                os.close(fd)
            out[m] = replies
        return out
    finally:
        emu.close()


def _run(tmp_path, seed: int, lengths: dict[str, list[int]]) -> dict[str, bytes]:
    """Every byte each device sent back to the request stream, corruption and garbage on."""
    emu = EmulatorProcess(tmp_path / f"dev-{seed}-{time.monotonic_ns()}", "--seed", str(seed))
    try:
        emu.inject("corrupt", "both", CORRUPT)
        fds = {m: os.open(p, os.O_RDWR | os.O_NOCTTY) for m, p in emu.paths.items()}
        try:
            emu.inject("garbage", "both", GARBAGE)
            got = {m: _read(fd, GARBAGE) for m, fd in fds.items()}
            for m, fd in fds.items():
                for req, n in zip(_requests(m), lengths[m]):
                    os.write(fd, req)
                    got[m] += _read(fd, n)       # one at a time: the next after its reply
            return got
        finally:
            for fd in fds.values():
                os.close(fd)
    finally:
        emu.close()


@pytest.mark.hil
def test_the_emulator_s_faults_are_the_same_for_the_same_seed(tmp_path):
    replies = _clean(tmp_path)
    lengths = {m: [len(r) for r in rs] for m, rs in replies.items()}
    clean = {m: b"".join(rs) for m, rs in replies.items()}
    assert len(clean["KPZ101"]) > 500 and len(clean["KSG101"]) > 500, lengths
    first, again, other = (_run(tmp_path, s, lengths) for s in (16, 16, 17))
    for m in lengths:
        assert len(first[m]) == GARBAGE + sum(lengths[m])
        assert first[m] == again[m], f"{m}: the same seed sent other bytes"
        assert first[m] != other[m], f"{m}: another seed sent the same bytes"
        assert first[m][:GARBAGE] != other[m][:GARBAGE]
        assert first[m][GARBAGE:] != clean[m] and other[m][GARBAGE:] != clean[m]   # corrupted
