"""The APT codec and stream parser, against byte fixtures and garbage."""

import random
import struct

import pytest

from piezod.hw.apt import codec
from piezod.hw.apt.codec import AptValueError, Frame, MsgId, Parser


# Byte fixtures.  Framing: yaq-project/thorlabs-apt-protocol README (mot_move_home and
# mot_move_absolute, source 1, dest 0x50, channel 1, position 2048).  KPZ101 and KSG101
# messages: the layouts of shared/docs/apt-protocol.md section 3 (pyLabLib kinesis.py, kcube).
YAQ_MOVE_HOME = b"C\x04\x01\x00P\x01"
YAQ_MOVE_ABSOLUTE = b"S\x04\x06\x00\xd0\x01\x01\x00\x00\x08\x00\x00"


def test_framing_matches_the_yaq_fixtures():
    assert Frame(0x0443, 0x50, 0x01, 1, 0).encode() == YAQ_MOVE_HOME
    assert (Frame(0x0453, 0x50, 0x01, data=struct.pack("<Hi", 1, 2048)).encode()
            == YAQ_MOVE_ABSOLUTE)


@pytest.mark.parametrize("got,want", [
    # PZ_SET_OUTPUTVOLTS, long, 4 data bytes: chan 1, i16 code (75 V at a 150 V limit)
    (codec.set_output_volts(codec.volts_to_code(75.0, 150.0)),
     b"\x43\x06\x04\x00\xd0\x01\x01\x00\x00\x40"),
    # MOD_SET_CHANENABLESTATE, short: chan 1, 1 = enable / 2 = disable
    (codec.set_enable(True), b"\x10\x02\x01\x01\x50\x01"),
    (codec.set_enable(False), b"\x10\x02\x01\x02\x50\x01"),
    # HW_REQ_INFO, HW_NO_FLASH_PROGRAMMING, HW_STOP_UPDATEMSGS
    (codec.hw_req_info(), b"\x05\x00\x00\x00\x50\x01"),
    (codec.no_flash_programming(), b"\x18\x00\x00\x00\x50\x01"),
    (codec.stop_update_msgs(), b"\x12\x00\x00\x00\x50\x01"),
    # PZ_REQ_TSG_READING is 0x07DD (the KSG header; YAQ has it off by one)
    (codec.req_tsg_reading(), b"\xdd\x07\x01\x00\x50\x01"),
    # PZ_SET_POSCONTROLMODE open loop; PZ_SET_INPUTVOLTSSRC software only
    (codec.set_pos_control_mode(1), b"\x40\x06\x01\x01\x50\x01"),
    (codec.set_input_volts_src(0), b"\x52\x06\x04\x00\xd0\x01\x01\x00\x00\x00"),
    # PZ_SET_TPZ_IOSETTINGS 150 V (code 3), hub input SMA (3)
    (codec.set_tpz_io_settings(150.0),
     b"\xd4\x07\x0a\x00\xd0\x01\x01\x00\x03\x00\x03\x00\x00\x00\x00\x00"),
    # PZ_SET_TSG_IOSETTINGS display mode position: 14 data bytes
    (codec.set_tsg_io_settings(1), b"\xda\x07\x0e\x00\xd0\x01\x01\x00\x01\x00\x01\x00"
                                   b"\x00\x00\x00\x00\x00\x00\x00\x00"),
])
def test_encoders_give_the_documented_bytes(got, want):
    assert got == want


def test_data_lengths_are_the_documented_ones():
    # apt-protocol.md section 3: data packet sizes in bytes
    documented = {MsgId.HW_GET_INFO: 84, MsgId.HW_RICHRESPONSE: 68, MsgId.PZ_SET_OUTPUTVOLTS: 4,
                  MsgId.PZ_GET_OUTPUTVOLTS: 4, MsgId.PZ_GET_MAXTRAVEL: 4,
                  MsgId.PZ_SET_INPUTVOLTSSRC: 4, MsgId.PZ_GET_INPUTVOLTSSRC: 4,
                  MsgId.PZ_GET_PZSTATUSBITS: 6, MsgId.PZ_GET_PZSTATUSUPDATE: 10,
                  MsgId.PZ_SET_TPZ_IOSETTINGS: 10, MsgId.PZ_GET_TPZ_IOSETTINGS: 10,
                  MsgId.PZ_SET_TSG_IOSETTINGS: 14, MsgId.PZ_GET_TSG_IOSETTINGS: 14,
                  MsgId.PZ_GET_TSG_READING: 6}
    assert codec.LONG_LENGTHS == documented


def test_device_side_frames_round_trip():
    f = next(Parser().feed(codec.pack(MsgId.PZ_GET_TSG_READING, -77, 3, to_host=True)))
    assert (f.source, f.dest) == (0x50, 0x01) and codec.decode(f) == codec.TsgReading(-77, 3)
    f = next(Parser().feed(codec.short_to_host(MsgId.PZ_GET_POSCONTROLMODE, 2)))
    assert codec.decode(f) == 2


def test_device_replies_decode():
    reading = b"\xde\x07\x06\x00\x81\x50" + struct.pack("<HhH", 1, -1234, 0)
    f = next(Parser().feed(reading))
    assert f.msg_id == MsgId.PZ_GET_TSG_READING and f.source == 0x50 and f.dest == 0x01
    assert codec.decode(f) == codec.TsgReading(-1234, 0)
    status = b"\x61\x06\x0a\x00\x81\x50" + struct.pack("<HhHI", 1, 16384, 0, 0x80000101)
    st = codec.decode(next(Parser().feed(status)))
    assert st.voltage_code == 16384 and st.has("enabled") and st.has("gauge_connected")
    assert not st.has("closed_loop")
    info = codec.HwInfo(29000001, "KPZ101", 16, (1, 2, 3), "notes", 4, 0, 1)
    raw = codec.encode_hw_info(info)
    assert len(raw) == 90                            # the documented 90-byte reply
    assert codec.decode(next(Parser().feed(raw))) == info


def test_units_convert_and_refuse_out_of_range():
    assert codec.volts_to_code(150.0, 150.0) == 32767
    assert codec.volts_to_code(0.0, 75.0) == 0
    assert codec.code_to_volts(32767, 100.0) == pytest.approx(100.0)
    assert codec.volts_to_code(37.5, 75.0) == 16384
    with pytest.raises(AptValueError, match="outside 0 .. 75 V"):
        codec.volts_to_code(80.0, 75.0)
    with pytest.raises(AptValueError, match="not one of"):
        codec.volts_to_code(10.0, 120.0)
    assert codec.reading_to_metres(32767, 40e-6) == pytest.approx(40e-6)
    assert codec.reading_to_metres(-16384, 40e-6) == pytest.approx(-20e-6, rel=1e-4)
    assert codec.metres_to_reading(10e-6, 40e-6) == 8192
    with pytest.raises(AptValueError, match="beyond"):
        codec.metres_to_reading(41e-6, 40e-6)
    with pytest.raises(AptValueError):
        codec.reading_to_metres(40000, 40e-6)


def _stream(n, seed):
    rnd = random.Random(seed)
    frames = []
    for i in range(n):
        if i % 3 == 0:
            frames.append(codec.long_(MsgId.PZ_GET_TSG_READING,
                                      struct.pack("<HhH", 1, rnd.randrange(-30000, 30000), 0),
                                      dest=1, source=0x50))
        elif i % 3 == 1:
            frames.append(codec.short(MsgId.MOD_GET_CHANENABLESTATE, 1, 1, dest=1, source=0x50))
        else:
            frames.append(codec.long_(MsgId.PZ_GET_INPUTVOLTSSRC, struct.pack("<HH", 1, 0),
                                      dest=1, source=0x50))
    return frames


def test_parser_takes_any_chunking():
    frames = _stream(60, 1)
    data = b"".join(frames)
    for size in (1, 2, 5, 7, 64, len(data)):
        p = Parser()
        got = [f.encode() for i in range(0, len(data), size) for f in p.feed(data[i:i + size])]
        assert got == frames and p.dropped == 0 and p.frames == len(frames)


def test_parser_resynchronises_after_garbage_and_counts_it():
    frames = _stream(30, 2)
    garbage = bytes([0xFF, 0xEE, 0x00, 0x13, 0x37]) * 20          # ids no message has
    p = Parser()
    got = [f.encode() for f in p.feed(garbage + frames[0] + garbage + b"".join(frames[1:]))]
    assert got == frames
    assert p.dropped == 2 * len(garbage)


def test_truncated_frame_costs_only_itself():
    frames = _stream(6, 3)
    cut = frames[0][:5]                       # a header cut short, then a new frame starts
    p = Parser()
    got = [f.encode() for f in p.feed(cut + b"".join(frames[1:]))]
    # the cut frame is lost; the parser may need a few frames to find the boundary, but
    # from there on every frame comes through
    assert got == frames[len(frames) - len(got):]
    assert len(got) >= len(frames) - 2


def test_a_header_with_the_wrong_length_is_garbage():
    bad = b"\xde\x07\x08\x00\x81\x50" + bytes(8)        # TSG_READING claims 8 data bytes
    good = codec.long_(MsgId.PZ_GET_TSG_READING, struct.pack("<HhH", 1, 5, 0), dest=1, source=0x50)
    p = Parser()
    got = list(p.feed(bad + good))
    assert [f.encode() for f in got] == [good] and p.dropped == len(bad)


def test_random_noise_never_raises_and_the_buffer_stays_bounded():
    rnd = random.Random(4)
    p = Parser()
    for _ in range(200):
        for f in p.feed(bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 300)))):
            codec.decode(f)                   # whatever noise forms, decoding does not crash
        assert len(p.buf) <= Parser.MAX_BUFFER


def test_a_garbled_frame_is_one_run_of_garbage_even_when_it_spills_into_the_next_chunk():
    frames = _stream(40, 5)
    p = Parser()
    for f in frames:                                 # one frame a read, as the link gives them
        list(p.feed(f))
    assert p.runs == 0 and p.dropped == 0
    reading = codec.pack(MsgId.PZ_GET_TSG_READING, 8192, 0, to_host=True)
    good = codec.pack(MsgId.PZ_GET_TSG_READING, 8193, 0, to_host=True)
    for i in range(6):                               # every header byte, each bit
        for bit in range(8):
            bad = bytearray(reading)
            bad[i] ^= 1 << bit
            p = Parser()
            got = list(p.feed(bytes(bad))) + list(p.feed(good)) + list(p.feed(good))
            if len(got) == 3:      # still a frame: dest 0x81 -> the rack 0x91 or bay 0 0xA1
                assert got[0].dest in (codec.RACK, 0x21) and p.runs == 0, (i, bit)
                assert codec.decode(got[0]).reading == 8192
                continue
            assert [f.encode() for f in got] == [good, good], (i, bit)
            assert p.runs == 1, (i, bit)
    p = Parser()
    burst = bytes([0xFF, 0xEE, 0x00, 0x13, 0x37]) * 100
    got = list(p.feed(burst[:200])) + list(p.feed(burst[200:] + good))
    assert [f.encode() for f in got] == [good] and p.runs == 1 and p.dropped == len(burst)
