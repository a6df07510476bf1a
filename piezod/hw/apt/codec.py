"""The KPZ101 / KSG101 messages piezod uses, their units and constants: pure, no I/O.

Layouts follow shared/docs/apt-protocol.md (cross-checked there against pyLabLib, kcube,
thorlabs-apt-device and the Kinesis headers).  Little-endian throughout.  The frames, ids
and the stream parser are in piezod.hw.apt.framing, re-exported here.

Encoders return bytes; `decode(frame)` returns a typed message; `Parser` turns arbitrary chunks
into frames, resynchronising after garbage.  Unit conversions live in `volts_to_code`,
`code_to_volts`, `reading_to_metres` and `metres_to_reading`; out-of-range values raise
`AptValueError` rather than being clipped.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from piezod.errors import PiezodError
from piezod.hw.apt.framing import (CHAN, CHAN_FIRST, HOST, LAYOUTS, LONG_LENGTHS, MAX_DATA,
                                   NAMES, RACK, SHORT_IDS, USB_UNIT, Frame, MsgId, Parser)

__all__ = [
    "HOST", "USB_UNIT", "RACK", "CHAN", "MAX_DATA", "MsgId", "NAMES", "Frame", "LONG_LENGTHS",
    "CHAN_FIRST", "SHORT_IDS", "AptError", "AptValueError", "short", "long_",
    "pack", "short_to_host", "LAYOUTS",
    "Parser", "decode", "volts_to_code", "code_to_volts", "reading_to_metres",
    "metres_to_reading", "VOLTAGE_LIMITS", "HwInfo", "PzStatus", "TsgReading", "RichResponse",
    "HwResponse", "STATUS_BITS", "CODE_FULL", "READING_MIN", "STATUS_POSITION_FULL",
    "MAX_TRAVEL_UNIT", "SERIAL_PREFIX", "serial_matches", "status_bits",
]

CODE_FULL = 32767    # i16 full scale of voltage codes and gauge readings
READING_MIN = -CODE_FULL - 1
STATUS_POSITION_FULL = 0xFFFF      # u16 full scale of the status update's position
MAX_TRAVEL_UNIT = 100e-9           # m: PZ_GET_MAXTRAVEL counts in 100 nm
# The first two digits of a Thorlabs 8-digit serial number name the model.
SERIAL_PREFIX = {"KPZ101": 29, "KSG101": 59}
VOLTAGE_LIMITS = {75.0: 1, 100.0: 2, 150.0: 3}     # V -> PZ_SET_TPZ_IOSETTINGS code
STATUS_BITS = {"piezo_connected": 0x1, "zeroed": 0x10, "zeroing": 0x20,
               "gauge_connected": 0x100, "closed_loop": 0x400, "active": 0x20000000,
               "enabled": 0x80000000}


def status_bits(*names: str) -> int:
    """The PZ_GET_PZSTATUSUPDATE bits of the named STATUS_BITS, or-ed."""
    bits = 0
    for n in names:
        bits |= STATUS_BITS[n]
    return bits


def serial_matches(serial: int | str, model: str) -> bool:
    """Whether `serial` is 8 digits starting with the model's SERIAL_PREFIX."""
    s = str(serial)
    return len(s) == 8 and s.isdigit() and int(s[:2]) == SERIAL_PREFIX[model]


class AptError(PiezodError):
    """A protocol-level problem (bad frame, unexpected reply, device refusal)."""


class AptValueError(AptError, ValueError):
    """A value that does not fit the device's range."""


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
    if not READING_MIN <= reading <= CODE_FULL:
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
