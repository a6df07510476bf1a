"""Thorlabs APT framing and the KPZ101 / KSG101 messages piezod uses: pure, no I/O.

Layouts follow shared/docs/apt-protocol.md (cross-checked there against pyLabLib, kcube,
thorlabs-apt-device and the Kinesis headers).  Little-endian throughout.

- Short frame, 6 bytes: msg_id u16, param1 u8, param2 u8, dest u8, source u8.
- Long frame: msg_id u16, data_len u16, dest | 0x80 u8, source u8, then data_len bytes.

Encoders return bytes; `decode(frame)` returns a typed message; `Parser` turns arbitrary chunks
into frames, resynchronising after garbage.  Unit conversions live in `volts_to_code`,
`code_to_volts`, `reading_to_metres` and `metres_to_reading`; out-of-range values raise
`AptValueError` rather than being clipped.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterator

from piezod.errors import PiezodError

__all__ = [
    "HOST", "USB_UNIT", "CHAN", "MsgId", "Frame", "AptError", "AptValueError", "short", "long_",
    "pack", "short_to_host", "LAYOUTS",
    "Parser", "decode", "volts_to_code", "code_to_volts", "reading_to_metres",
    "metres_to_reading", "VOLTAGE_LIMITS", "HwInfo", "PzStatus", "TsgReading", "RichResponse",
    "HwResponse", "STATUS_BITS",
]

HOST = 0x01          # the PC
USB_UNIT = 0x50      # a generic USB unit: the KPZ101 and the KSG101
CHAN = 0x01
CODE_FULL = 32767    # i16 full scale of voltage codes and gauge readings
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

VOLTAGE_LIMITS = {75.0: 1, 100.0: 2, 150.0: 3}     # V -> PZ_SET_TPZ_IOSETTINGS code
STATUS_BITS = {"piezo_connected": 0x1, "zeroed": 0x10, "zeroing": 0x20,
               "gauge_connected": 0x100, "closed_loop": 0x400, "active": 0x20000000,
               "enabled": 0x80000000}


class AptError(PiezodError):
    """A protocol-level problem (bad frame, unexpected reply, device refusal)."""


class AptValueError(AptError, ValueError):
    """A value that does not fit the device's range."""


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


def short(msg_id: int, p1: int = CHAN, p2: int = 0, dest: int = USB_UNIT,
          source: int = HOST) -> bytes:
    return Frame(msg_id, dest, source, p1, p2).encode()


def long_(msg_id: int, data: bytes, dest: int = USB_UNIT, source: int = HOST) -> bytes:
    if len(data) > MAX_DATA:
        raise AptValueError(f"data packet of {len(data)} bytes (at most {MAX_DATA})")
    return Frame(msg_id, dest, source, data=data).encode()


def pack(msg_id: int, *values: int, to_host: bool = False) -> bytes:
    """A long frame of msg_id: channel 1, then `values` in its LAYOUTS order; from the host
    to the USB unit, or the other way with to_host (the device side, for the emulator)."""
    data = struct.pack(LAYOUTS[msg_id], CHAN, *values)
    return long_(msg_id, data, dest=HOST, source=USB_UNIT) if to_host else long_(msg_id, data)


def short_to_host(msg_id: int, p2: int = 0) -> bytes:
    """A short frame from the USB unit to the host, channel 1."""
    return short(msg_id, CHAN, p2, dest=HOST, source=USB_UNIT)


def check_voltage_limit(limit: float) -> None:
    if limit not in VOLTAGE_LIMITS:
        raise AptValueError(f"voltage limit {limit:g} V is not one of 75, 100, 150 V")


# ---------------------------------------------------------------- units

def volts_to_code(u: float, limit: float) -> int:
    """Output voltage (V) -> PZ_SET_OUTPUTVOLTS code against the device's voltage limit."""
    check_voltage_limit(limit)
    if not 0.0 <= u <= limit:
        raise AptValueError(f"{u:g} V is outside 0 .. {limit:g} V")
    return round(u / limit * CODE_FULL)


def code_to_volts(code: int, limit: float) -> float:
    return code / CODE_FULL * limit


def reading_to_metres(reading: int, max_travel: float) -> float:
    """KSG101 reading (i16, position mode: fraction of max travel) -> metres."""
    if not -CODE_FULL - 1 <= reading <= CODE_FULL:
        raise AptValueError(f"gauge reading {reading} is outside the i16 range")
    return reading / CODE_FULL * max_travel


def metres_to_reading(x: float, max_travel: float) -> int:
    if not abs(x) <= max_travel:
        raise AptValueError(f"{x * 1e6:g} um is beyond the gauge's +-{max_travel * 1e6:g} um")
    return round(x / max_travel * CODE_FULL)


# ---------------------------------------------------------------- messages

def hw_req_info(dest: int = USB_UNIT) -> bytes:
    return short(MsgId.HW_REQ_INFO, 0, 0, dest)


def no_flash_programming(dest: int = USB_UNIT) -> bytes:
    return short(MsgId.HW_NO_FLASH_PROGRAMMING, 0, 0, dest)


def stop_update_msgs(dest: int = USB_UNIT) -> bytes:
    return short(MsgId.HW_STOP_UPDATEMSGS, 0, 0, dest)


def start_update_msgs(dest: int = USB_UNIT) -> bytes:
    return short(MsgId.HW_START_UPDATEMSGS, 0, 0, dest)


def ack_status_update(dest: int = USB_UNIT) -> bytes:
    return short(MsgId.PZ_ACK_PZSTATUSUPDATE, 0, 0, dest)


def set_enable(on: bool) -> bytes:
    return short(MsgId.MOD_SET_CHANENABLESTATE, CHAN, 1 if on else 2)


def set_pos_control_mode(mode: int) -> bytes:
    if mode not in (1, 2, 3, 4):
        raise AptValueError(f"position control mode {mode} (1..4)")
    return short(MsgId.PZ_SET_POSCONTROLMODE, CHAN, mode)


def set_output_volts(code: int) -> bytes:
    if not 0 <= code <= CODE_FULL:
        raise AptValueError(f"voltage code {code} is outside 0 .. {CODE_FULL}")
    return pack(MsgId.PZ_SET_OUTPUTVOLTS, code)


def req_output_volts() -> bytes:
    return short(MsgId.PZ_REQ_OUTPUTVOLTS)


def set_input_volts_src(flags: int = 0) -> bytes:
    return pack(MsgId.PZ_SET_INPUTVOLTSSRC, flags)


def set_tpz_io_settings(limit: float, hub_input: int = 3) -> bytes:
    check_voltage_limit(limit)
    return pack(MsgId.PZ_SET_TPZ_IOSETTINGS, VOLTAGE_LIMITS[limit], hub_input, 0, 0)


def req_tpz_io_settings() -> bytes:
    return short(MsgId.PZ_REQ_TPZ_IOSETTINGS)


def req_status_update() -> bytes:
    return short(MsgId.PZ_REQ_PZSTATUSUPDATE)


def req_tsg_reading() -> bytes:
    return short(MsgId.PZ_REQ_TSG_READING)


def set_tsg_io_settings(display_mode: int = 1, hub_output: int = 1, force_cal: int = 0) -> bytes:
    if display_mode not in (1, 2, 3):
        raise AptValueError(f"display mode {display_mode} (1 position, 2 voltage, 3 force)")
    return pack(MsgId.PZ_SET_TSG_IOSETTINGS, hub_output, display_mode, force_cal, 0, 0)


def req_tsg_io_settings() -> bytes:
    return short(MsgId.PZ_REQ_TSG_IOSETTINGS)


def set_zero() -> bytes:
    return short(MsgId.PZ_SET_ZERO)


def req_max_travel() -> bytes:
    return short(MsgId.PZ_REQ_MAXTRAVEL)


# ---------------------------------------------------------------- typed replies

@dataclass(frozen=True)
class HwInfo:
    serial: int
    model: str
    hw_type: int
    firmware: tuple[int, int, int]      # major, interim, minor
    notes: str
    hw_version: int
    mod_state: int
    channels: int


@dataclass(frozen=True)
class PzStatus:
    voltage_code: int
    position: int
    bits: int

    def has(self, name: str) -> bool:
        return bool(self.bits & STATUS_BITS[name])


@dataclass(frozen=True)
class TsgReading:
    reading: int
    smoothed: int


@dataclass(frozen=True)
class RichResponse:
    msg_id: int
    code: int
    text: str


@dataclass(frozen=True)
class HwResponse:
    param1: int
    param2: int


def _cstr(b: bytes) -> str:
    return b.split(b"\0", 1)[0].decode("latin-1")


def encode_hw_info(info: HwInfo, source: int = USB_UNIT) -> bytes:
    """The device side of HW_GET_INFO (for the emulator and fixtures)."""
    major, interim, minor = info.firmware
    data = (struct.pack("<I", info.serial) + info.model.encode()[:8].ljust(8, b"\0")
            + struct.pack("<H", info.hw_type) + bytes([minor, interim, major, 0])
            + info.notes.encode()[:48].ljust(48, b"\0") + bytes(12)
            + struct.pack("<HHH", info.hw_version, info.mod_state, info.channels))
    return long_(MsgId.HW_GET_INFO, data, dest=HOST, source=source)


def decode(f: Frame):
    """The typed content of a device frame, or the Frame itself when it has none."""
    d = f.data
    m = f.msg_id
    try:
        if m == MsgId.HW_GET_INFO and d is not None:
            serial, = struct.unpack_from("<I", d, 0)
            hw_type, = struct.unpack_from("<H", d, 12)
            minor, interim, major = d[14], d[15], d[16]
            hw_version, mod_state, channels = struct.unpack_from("<HHH", d, 78)
            return HwInfo(serial, _cstr(d[4:12]), hw_type, (major, interim, minor),
                          _cstr(d[18:66]), hw_version, mod_state, channels)
        if m in LAYOUTS and d is not None:
            v = struct.unpack(LAYOUTS[m], d)[1:]          # after the channel word
            if m == MsgId.PZ_GET_PZSTATUSUPDATE:
                return PzStatus(*v)
            if m == MsgId.PZ_GET_TSG_READING:
                return TsgReading(*v)
            if m in (MsgId.PZ_GET_TPZ_IOSETTINGS, MsgId.PZ_SET_TPZ_IOSETTINGS):
                return {"voltage_limit": {c: k for k, c in VOLTAGE_LIMITS.items()}.get(v[0]),
                        "hub_input": v[1]}
            if m in (MsgId.PZ_GET_TSG_IOSETTINGS, MsgId.PZ_SET_TSG_IOSETTINGS):
                return {"hub_output": v[0], "display_mode": v[1], "force_calibration": v[2]}
            return v[0] if len(v) == 1 else v
        if m == MsgId.HW_RICHRESPONSE and d is not None:
            mid, code = struct.unpack_from("<HH", d, 0)
            return RichResponse(mid, code, _cstr(d[4:68]))
        if m == MsgId.HW_RESPONSE:
            return HwResponse(f.param1, f.param2)
        if m in (MsgId.MOD_GET_CHANENABLESTATE, MsgId.PZ_GET_POSCONTROLMODE):
            return f.param2
    except struct.error as exc:
        raise AptError(f"{f.name}: malformed data ({exc})") from None
    return f


# ---------------------------------------------------------------- stream parser

class Parser:
    """Frames out of a byte stream that arrives in arbitrary chunks.

    A frame is accepted only if its id is known, its addresses are plausible (a source and a
    destination among the host and the USB unit/rack/bays) and, for a long frame, its length
    is the one that id has and its channel word (where it has one) is channel 1.  Anything else is one byte of garbage: the parser drops it and
    tries again at the next byte, so it resynchronises after noise or a truncated frame.
    `dropped` counts bytes thrown away, `frames` frames accepted; the buffer is capped."""

    MAX_BUFFER = 4096
    _ADDR = {HOST, 0x11, USB_UNIT, *range(0x21, 0x2B)}

    def __init__(self) -> None:
        self.buf = bytearray()
        self.dropped = 0
        self.frames = 0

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
            yield f
        if len(b) > self.MAX_BUFFER:          # cannot happen with the caps above; stay bounded
            self.dropped += len(b)
            b.clear()
