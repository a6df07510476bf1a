"""The APT wire format: message ids, frames, and the stream parser.  Pure, no I/O.

- Short frame, 6 bytes: msg_id u16, param1 u8, param2 u8, dest u8, source u8.
- Long frame: msg_id u16, data_len u16, dest | 0x80 u8, source u8, then data_len bytes.

Layouts follow shared/docs/apt-protocol.md; piezod.hw.apt.codec builds the messages on top
and re-exports everything here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterator

__all__ = ["HOST", "USB_UNIT", "RACK", "CHAN", "MAX_DATA", "MsgId", "NAMES", "LAYOUTS",
           "LONG_LENGTHS", "CHAN_FIRST", "SHORT_IDS", "Frame", "Parser"]

HOST = 0x01          # the PC
USB_UNIT = 0x50      # a generic USB unit: the KPZ101 and the KSG101
RACK = 0x11          # a rack or hub controller: devices answer it as well
CHAN = 0x01
MAX_DATA = 255       # no APT data packet is longer


class MsgId:
    """Message ids (apt-protocol.md section 3)."""

    HW_DISCONNECT = 0x0002
    HW_REQ_INFO = 0x0005
    HW_GET_INFO = 0x0006
    HW_START_UPDATEMSGS = 0x0011
    HW_STOP_UPDATEMSGS = 0x0012
    HW_YES_FLASH_PROGRAMMING = 0x0017
    HW_NO_FLASH_PROGRAMMING = 0x0018
    HW_RESPONSE = 0x0080
    HW_RICHRESPONSE = 0x0081
    MOD_SET_CHANENABLESTATE = 0x0210
    MOD_REQ_CHANENABLESTATE = 0x0211
    MOD_GET_CHANENABLESTATE = 0x0212
    MOD_IDENTIFY = 0x0223
    PZ_SET_POSCONTROLMODE = 0x0640
    PZ_REQ_POSCONTROLMODE = 0x0641
    PZ_GET_POSCONTROLMODE = 0x0642
    PZ_SET_OUTPUTVOLTS = 0x0643
    PZ_REQ_OUTPUTVOLTS = 0x0644
    PZ_GET_OUTPUTVOLTS = 0x0645
    PZ_REQ_MAXTRAVEL = 0x0650
    PZ_GET_MAXTRAVEL = 0x0651
    PZ_SET_INPUTVOLTSSRC = 0x0652
    PZ_REQ_INPUTVOLTSSRC = 0x0653
    PZ_GET_INPUTVOLTSSRC = 0x0654
    PZ_SET_ZERO = 0x0658
    PZ_REQ_PZSTATUSBITS = 0x065B
    PZ_GET_PZSTATUSBITS = 0x065C
    PZ_REQ_PZSTATUSUPDATE = 0x0660
    PZ_GET_PZSTATUSUPDATE = 0x0661
    PZ_ACK_PZSTATUSUPDATE = 0x0662
    PZ_SET_TPZ_IOSETTINGS = 0x07D4
    PZ_REQ_TPZ_IOSETTINGS = 0x07D5
    PZ_GET_TPZ_IOSETTINGS = 0x07D6
    PZ_SET_TSG_IOSETTINGS = 0x07DA
    PZ_REQ_TSG_IOSETTINGS = 0x07DB
    PZ_GET_TSG_IOSETTINGS = 0x07DC
    PZ_REQ_TSG_READING = 0x07DD
    PZ_GET_TSG_READING = 0x07DE


NAMES = {v: k for k, v in vars(MsgId).items() if not k.startswith("_")}

# The data packets that start with the channel word: their struct layouts, the one place
# each is written down (encoders, decode and the emulator all use it).
LAYOUTS = {
    MsgId.PZ_SET_OUTPUTVOLTS: "<Hh", MsgId.PZ_GET_OUTPUTVOLTS: "<Hh",            # chan, code
    MsgId.PZ_GET_MAXTRAVEL: "<HH",                                               # 100 nm units
    MsgId.PZ_SET_INPUTVOLTSSRC: "<HH", MsgId.PZ_GET_INPUTVOLTSSRC: "<HH",        # flags
    MsgId.PZ_GET_PZSTATUSBITS: "<HI",
    MsgId.PZ_GET_PZSTATUSUPDATE: "<HhHI",            # code, position, status bits
    MsgId.PZ_SET_TPZ_IOSETTINGS: "<HHHHH",           # voltage limit, hub input, 0, 0
    MsgId.PZ_GET_TPZ_IOSETTINGS: "<HHHHH",
    MsgId.PZ_SET_TSG_IOSETTINGS: "<HHHIHH",          # hub output, display mode, force cal, 0, 0
    MsgId.PZ_GET_TSG_IOSETTINGS: "<HHHIHH",
    MsgId.PZ_GET_TSG_READING: "<HhH",                # reading, smoothed
}
# Long frames and their data lengths: a header claiming another length is garbage.
LONG_LENGTHS = {MsgId.HW_GET_INFO: 84, MsgId.HW_RICHRESPONSE: 68,
                **{m: struct.calcsize(f) for m, f in LAYOUTS.items()}}
CHAN_FIRST = set(LAYOUTS)
SHORT_IDS = {
    MsgId.HW_DISCONNECT, MsgId.HW_REQ_INFO, MsgId.HW_START_UPDATEMSGS, MsgId.HW_STOP_UPDATEMSGS,
    MsgId.HW_YES_FLASH_PROGRAMMING, MsgId.HW_NO_FLASH_PROGRAMMING, MsgId.HW_RESPONSE,
    MsgId.MOD_SET_CHANENABLESTATE, MsgId.MOD_REQ_CHANENABLESTATE, MsgId.MOD_GET_CHANENABLESTATE,
    MsgId.MOD_IDENTIFY, MsgId.PZ_SET_POSCONTROLMODE, MsgId.PZ_REQ_POSCONTROLMODE,
    MsgId.PZ_GET_POSCONTROLMODE, MsgId.PZ_REQ_OUTPUTVOLTS, MsgId.PZ_REQ_MAXTRAVEL,
    MsgId.PZ_REQ_INPUTVOLTSSRC, MsgId.PZ_SET_ZERO, MsgId.PZ_REQ_PZSTATUSBITS,
    MsgId.PZ_REQ_PZSTATUSUPDATE, MsgId.PZ_ACK_PZSTATUSUPDATE, MsgId.PZ_REQ_TPZ_IOSETTINGS,
    MsgId.PZ_REQ_TSG_IOSETTINGS, MsgId.PZ_REQ_TSG_READING,
}


@dataclass(frozen=True)
class Frame:
    msg_id: int
    dest: int
    source: int
    param1: int = 0
    param2: int = 0
    data: bytes | None = None        # None for a short frame

    @property
    def name(self) -> str:
        return NAMES.get(self.msg_id, f"0x{self.msg_id:04X}")

    def encode(self) -> bytes:
        if self.data is None:
            return struct.pack("<HBBBB", self.msg_id, self.param1, self.param2, self.dest,
                               self.source)
        return struct.pack("<HHBB", self.msg_id, len(self.data), self.dest | 0x80,
                           self.source) + self.data


# ---------------------------------------------------------------- stream parser

class Parser:
    """Frames out of a byte stream that arrives in arbitrary chunks.

    A frame is accepted only if its id is known, its addresses are plausible (a source and a
    destination among the host and the USB unit/rack/bays) and, for a long frame, its length
    is the one that id has and its channel word (where it has one) is channel 1.  Anything
    else is one byte of garbage: the parser drops it and tries again at the next byte, so
    it resynchronises after noise or a truncated frame.  `dropped` counts bytes thrown
    away, `runs` the runs of them (a garbled frame is one run, however many bytes of it go,
    and even when its tail spills into the next chunk), `frames` frames accepted; the
    buffer is capped."""

    MAX_BUFFER = 4096
    _ADDR = {HOST, RACK, USB_UNIT, *range(0x21, 0x2B)}

    def __init__(self) -> None:
        self.buf = bytearray()
        self.dropped = 0
        self.runs = 0
        self.frames = 0
        self._in_run = False

    def _header_ok(self, b: bytearray) -> int:
        """0: garbage at b[0]; -1: need more bytes; else the frame's total length."""
        if len(b) < 6:
            # an incomplete header can still be judged by its id
            if len(b) >= 2:
                mid = b[0] | b[1] << 8
                if mid not in SHORT_IDS and mid not in LONG_LENGTHS:
                    return 0
            return -1
        mid, = struct.unpack_from("<H", b, 0)
        dest, src = b[4], b[5]
        if dest & 0x80:
            n = b[2] | b[3] << 8
            if LONG_LENGTHS.get(mid) != n or (dest & 0x7F) not in self._ADDR or src not in self._ADDR:
                return 0
            # data packets that start with the channel word must carry channel 1
            if mid in CHAN_FIRST and len(b) >= 8 and (b[6] != CHAN or b[7] != 0):
                return 0
            return 6 + n
        if mid not in SHORT_IDS or dest not in self._ADDR or src not in self._ADDR:
            return 0
        return 6

    def feed(self, chunk: bytes) -> Iterator[Frame]:
        self.buf += chunk
        b = self.buf
        while b:
            n = self._header_ok(b)
            if n == 0:
                del b[0]
                self.dropped += 1
                if not self._in_run:
                    self._in_run = True
                    self.runs += 1
                continue
            if n < 0 or len(b) < n:
                break
            mid, = struct.unpack_from("<H", b, 0)
            if n == 6:
                f = Frame(mid, b[4], b[5], b[2], b[3])
            else:
                f = Frame(mid, b[4] & 0x7F, b[5], data=bytes(b[6:n]))
            del b[:n]
            self.frames += 1
            self._in_run = False
            yield f
        if len(b) > self.MAX_BUFFER:          # cannot happen with the caps above; stay bounded
            self.dropped += len(b)
            self.runs += not self._in_run
            self._in_run = True
            b.clear()
