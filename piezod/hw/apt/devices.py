"""KPZ101 and KSG101 over their serial APT links: opening, the start-up sequence, settings.

These are the blocking set-up calls (used before the loop runs and when reconnecting); the
per-tick traffic is pipelined by piezod.hw.apt.backend.
"""

from __future__ import annotations

import errno
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import serial

from piezod.hw.apt import codec
from piezod.hw.apt.codec import AptError, Frame, MsgId, Parser

__all__ = ["find_port", "AptLink", "Kpz101", "Ksg101", "AptDeviceError", "OutputState"]

log = logging.getLogger("piezod.hw.apt")

VID, PID = 0x0403, 0xFAF0


class AptDeviceError(AptError):
    """A device that cannot be opened, is not the one configured, or does not answer;
    `model` names the device whose link failed, when one did."""

    def __init__(self, message: str, model: str | None = None) -> None:
        super().__init__(message)
        self.model = model


def find_port(spec: str, model: str) -> str:
    """A device path from a path or an 8-digit serial (pyserial's port list, 0403:faf0)."""
    if spec.startswith("/"):
        return spec
    from serial.tools import list_ports

    if not codec.serial_matches(spec, model):
        prefix = codec.SERIAL_PREFIX[model]
        raise AptDeviceError(f"{model} serial {spec!r} must be 8 digits starting {prefix}")
    found = [p for p in list_ports.comports() if p.vid == VID and p.pid == PID]
    for p in found:
        if p.serial_number == spec:
            return p.device
    have = ", ".join(f"{p.serial_number} ({p.device})" for p in found) or "none"
    raise AptDeviceError(f"no Thorlabs device with serial {spec} (connected: {have})")


@dataclass
class AptLink:
    """One serial APT link (one USB cable, one device)."""

    path: str
    model: str
    serial_number: int | None = None
    timeout: float = 0.05
    port: serial.Serial | None = None
    parser: Parser = field(default_factory=Parser)
    info: codec.HwInfo | None = None
    notes: list[str] = field(default_factory=list)
    on_frame: Callable[[Frame], None] | None = None    # frames not awaited

    def _error(self, what: str) -> AptDeviceError:
        return AptDeviceError(f"{self.model} at {self.path}{what}", model=self.model)

    def open(self) -> "AptLink":
        """The documented start-up: 115200 8N1 RTS/CTS, RTS cycle and purge, no flash
        programming, update messages off, purge, then HW_GET_INFO checked against the
        configured model and serial."""
        try:
            # exclusive: flock()ed, so a second daemon (another runtime directory, the same
            # cubes) is refused instead of writing the same output interleaved with ours
            self.port = serial.Serial(self.path, 115200, bytesize=8, parity="N", stopbits=1,
                                      rtscts=True, timeout=0, write_timeout=self.timeout,
                                      exclusive=True)
        except (serial.SerialException, OSError) as exc:
            if "exclusively lock" in str(exc):
                raise self._error(": in use by another program (another piezod?); it is "
                                  "opened exclusively") from None
            raise self._error(f": {exc}") from None
        try:
            self.port.rts = True
            time.sleep(0.05)
            self.port.reset_input_buffer()
            self.port.reset_output_buffer()
            self.port.rts = False
        except OSError as exc:
            if exc.errno != errno.ENOTTY:
                raise self._error(f": {exc}") from None
            self.notes.append("no modem-control lines (a pseudo-terminal?): RTS/CTS not cycled")
            self.port.reset_input_buffer()
        self.notes.append(self._low_latency())
        self.send(codec.no_flash_programming())
        self.send(codec.stop_update_msgs())
        time.sleep(0.05)
        self.port.reset_input_buffer()
        self.parser = Parser()
        reply = self.request(codec.hw_req_info(), MsgId.HW_GET_INFO, timeout=max(0.5, self.timeout))
        info = codec.decode(reply)
        assert isinstance(info, codec.HwInfo)
        self.info = info
        if info.model.strip() != self.model:
            self.close()
            raise AptDeviceError(f"{self.path} is a {info.model!r} (serial {info.serial}), "
                                 f"not the configured {self.model}")
        if self.serial_number is not None and info.serial != self.serial_number:
            self.close()
            raise AptDeviceError(f"{self.path}: {self.model} serial {info.serial}, not the "
                                 f"configured {self.serial_number}")
        return self

    def _low_latency(self) -> str:
        """Set the FTDI latency timer to 1 ms through sysfs where the kernel offers it."""
        real = Path(os.path.realpath(self.path)).name
        f = Path("/sys/bus/usb-serial/devices") / real / "latency_timer"
        if not f.exists():
            return f"latency timer: not an FTDI usb-serial device ({real}); left as it is"
        try:
            if f.read_text().strip() != "1":
                f.write_text("1")
            return "latency timer: 1 ms"
        except OSError as exc:
            return f"latency timer: could not set 1 ms ({exc.strerror}); the udev rule sets it"

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except (OSError, serial.SerialException):
                pass
            self.port = None

    @property
    def fd(self) -> int:
        assert self.port is not None
        return self.port.fileno()

    def send(self, data: bytes) -> None:
        if self.port is None:
            raise self._error(" is not open")
        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise self._error(f": write failed ({exc})") from None

    def read_frames(self) -> list[Frame]:
        """Whatever whole frames have arrived (non-blocking)."""
        if self.port is None:
            raise self._error(" is not open")
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return []
        except OSError as exc:
            raise self._error(f": read failed ({exc.strerror})") from None
        if not data:
            raise self._error(": the device went away")
        return list(self.parser.feed(data))

    def request(self, data: bytes, want: int, timeout: float | None = None) -> Frame:
        """Send and wait for the frame with id `want`; others go to on_frame (routed by id,
        never mistaken for the reply)."""
        import select

        self.send(data)
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                wait = self.timeout if timeout is None else timeout
                raise self._error(f": no {codec.NAMES.get(want)} reply within {wait * 1e3:.0f} ms")
            r, _, _ = select.select([self.fd], [], [], left)
            if not r:
                continue
            for f in self.read_frames():
                if f.msg_id == want:
                    return f
                self._other(f)

    def _other(self, f: Frame) -> None:
        if f.msg_id in (codec.MsgId.HW_RESPONSE, codec.MsgId.HW_RICHRESPONSE):
            log.warning("%s: device reports %s", self.model, codec.decode(f))
        if self.on_frame:
            self.on_frame(f)


@dataclass(frozen=True)
class OutputState:
    """A KPZ101's high-voltage output as read back: enabled or not, and the voltage it is at
    (V; a disabled output is at 0 V, whatever voltage is set)."""

    enabled: bool
    volts: float


INPUT_SOURCES = {0: "software only", 1: "EXT IN + software", 2: "potentiometer + software"}


class Kpz101:
    """The piezo driver: voltage limit, open loop, software-only input, enable, set volts."""

    def __init__(self, link: AptLink, voltage_limit: float) -> None:
        codec.check_voltage_limit(voltage_limit)
        self.link, self.voltage_limit = link, voltage_limit

    def configure(self) -> OutputState:
        """Read the output's state first, then set what does not move it; the state found.

        An enabled output stays enabled at its voltage (the loop ramps it from there).  Each
        setting is read first and sent only when it differs.  With the output disabled any
        of them may change.  With it enabled, each that would move the output is refused
        (AptDeviceError: the daemon does not start, and nothing has moved):
        - the voltage limit: the output is its code as a fraction of the limit, so a new
          limit rescales it;
        - the position control mode, from closed loop (2, 4), where the device's own loop set
          the voltage, to open loop; open loop smooth (3) to open loop (1) keeps the voltage;
        - the input source, from EXT IN or the potentiometer (added to the software voltage)
          to software only: that input's share would go.  PZ_GET_OUTPUTVOLTS reports the
          software voltage only, so the share cannot be read and ramped out first."""
        L = self.link
        st = self.status()
        on = st.has("enabled")
        volts = codec.code_to_volts(st.voltage_code, self.voltage_limit)

        def refuse(what: str) -> AptDeviceError:
            return AptDeviceError(
                f"KPZ101 at {L.path}: its output is enabled (set to {volts:.1f} V) with {what}; "
                f"changing that would move the output, so it is not taken over. Ramp it down "
                f"and disable it first (the program that set it, or `piezod safe-off`)",
                model="KPZ101")

        got = codec.decode(L.request(codec.req_tpz_io_settings(), MsgId.PZ_GET_TPZ_IOSETTINGS))
        if got["voltage_limit"] != self.voltage_limit:
            if on:
                raise refuse(f"a voltage limit of {got['voltage_limit']} V, not the configured "
                             f"{self.voltage_limit:g} V")
            L.send(codec.set_tpz_io_settings(self.voltage_limit))
            got = codec.decode(L.request(codec.req_tpz_io_settings(),
                                         MsgId.PZ_GET_TPZ_IOSETTINGS))
            if got["voltage_limit"] != self.voltage_limit:
                raise AptDeviceError(f"KPZ101 kept its voltage limit at {got['voltage_limit']} "
                                     f"V, not {self.voltage_limit:g} V")
        mode = self.mode()
        if mode != 1:
            if on and mode != 3:
                raise refuse(f"position control mode {mode} (closed loop)")
            L.send(codec.set_pos_control_mode(1))                  # open loop
            mode = self.mode()
            if mode != 1:
                raise AptDeviceError(f"KPZ101 is in position control mode {mode}, not open loop")
        src = codec.decode(L.request(codec.short(MsgId.PZ_REQ_INPUTVOLTSSRC),
                                     MsgId.PZ_GET_INPUTVOLTSSRC))
        if src != 0:
            if on:
                raise refuse(f"input source {INPUT_SOURCES.get(src, src)}")
            L.send(codec.set_input_volts_src(0))                   # software only
        if on:
            # the voltage set, read after the settings (none of them moved it)
            return OutputState(True, self.read_volts())
        L.send(codec.set_output_volts(0))     # disabled: 0 V out either way; enabling starts low
        return OutputState(False, 0.0)

    def mode(self) -> int:
        """The position control mode (1 open loop, 2 closed, 3 open smooth, 4 closed smooth)."""
        return codec.decode(self.link.request(codec.short(MsgId.PZ_REQ_POSCONTROLMODE),
                                              MsgId.PZ_GET_POSCONTROLMODE))

    def state(self) -> OutputState:
        """The output as it is now (enabled, V)."""
        on = self.status().has("enabled")
        return OutputState(on, self.read_volts() if on else 0.0)

    def set_volts_bytes(self, u: float) -> bytes:
        return codec.set_output_volts(codec.volts_to_code(u, self.voltage_limit))

    def enable(self, on: bool) -> None:
        self.link.send(codec.set_enable(on))

    def read_volts(self) -> float:
        code = codec.decode(self.link.request(codec.req_output_volts(), MsgId.PZ_GET_OUTPUTVOLTS))
        return codec.code_to_volts(code, self.voltage_limit)

    def status(self) -> codec.PzStatus:
        return codec.decode(self.link.request(codec.req_status_update(), MsgId.PZ_GET_PZSTATUSUPDATE))


class Ksg101:
    """The strain-gauge reader: display mode position, max travel, readings in metres."""

    def __init__(self, link: AptLink) -> None:
        self.link = link
        self.max_travel = 0.0      # m

    def configure(self) -> None:
        L = self.link
        L.send(codec.set_tsg_io_settings(display_mode=1))
        io = codec.decode(L.request(codec.req_tsg_io_settings(), MsgId.PZ_GET_TSG_IOSETTINGS))
        if io["display_mode"] != 1:
            raise AptDeviceError(f"KSG101 display mode is {io['display_mode']}, not position (1)")
        travel = codec.decode(L.request(codec.req_max_travel(), MsgId.PZ_GET_MAXTRAVEL))
        if not travel:
            raise AptDeviceError("KSG101 reports a max travel of 0: is a strain gauge connected?")
        self.max_travel = travel * codec.MAX_TRAVEL_UNIT

    def read(self) -> float:
        r = codec.decode(self.link.request(codec.req_tsg_reading(), MsgId.PZ_GET_TSG_READING))
        return codec.reading_to_metres(r.reading, self.max_travel)

    def zero(self) -> None:
        """Zero the reading at the present position.  Only sends the request: the device
        can take seconds, and the readings show when it is done."""
        self.link.send(codec.set_zero())
