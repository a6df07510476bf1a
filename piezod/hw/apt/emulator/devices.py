"""The emulated KPZ101 and KSG101: state machines with a handler per message id, over one
simulated stage (the C plant) that the KPZ101 drives and the KSG101 measures.

A handler takes the frame and the time its last byte arrived, and returns the reply, or
None when the message has none.  Frames not addressed to the device, and ids it does not
know, are ignored, as the devices do.
"""

from __future__ import annotations

import collections
import random
import time
from typing import Callable

import numpy as np

from piezod import core
from piezod.hw.apt import codec
from piezod.hw.apt.codec import RACK, USB_UNIT, Frame, MsgId
from piezod.hw.apt.emulator.faults import LinkOptions
from piezod.hw.apt.emulator.wire import Port, Schedule
from piezod.params import PlantOptions, load_preset

__all__ = ["Stage", "Device", "KpzDevice", "KsgDevice", "DEFAULT_SERIALS"]

Handler = Callable[[Frame, float], "bytes | None"]

DEFAULT_SERIALS = {m: p * 1_000_000 + 1 for m, p in codec.SERIAL_PREFIX.items()}
HW_TYPE = 16                           # HW_GET_INFO's hardware type
OPEN_LOOP_MODES = (1, 3)               # position control modes that take a voltage
UNREQUESTED_AFTER = 0.05               # s from an enable to its GET_INPUTVOLTSSRC
OUTPUT_LOG = 200_000                   # KPZ101 output events kept (about 13 min at 250 Hz)
SAMPLES_KEPT = 100_000                 # KSG101 readings kept with their instants (4 min at 390 Hz)
TRUTH_KEPT = 1 << 20                   # plant steps of true position kept (105 s at 10 kHz)
# the frames a device takes without an answer or a change the emulator models
IGNORED = (MsgId.HW_NO_FLASH_PROGRAMMING, MsgId.HW_YES_FLASH_PROGRAMMING,
           MsgId.PZ_ACK_PZSTATUSUPDATE, MsgId.MOD_IDENTIFY, MsgId.HW_DISCONNECT)


class Stage:
    """The C plant behind both devices, advanced in wall-clock time under the voltage its
    driver (`output`, the KPZ101) holds."""

    def __init__(self, plant: str, noise: float, seed: int, rate: float) -> None:
        preset = load_preset(plant)
        self.rate = rate
        x0 = core.curve_eval(preset.plant.curve, 0.0)
        self.plant = core.Plant(preset.plant, PlantOptions(noise_rms=noise), rate, x0=x0,
                                seed=seed)
        self.t0 = time.monotonic()
        self.output: KpzDevice | None = None
        # the true position (m) at each plant step i, at t0 + i / rate, the last TRUTH_KEPT
        self._truth = np.zeros(TRUTH_KEPT)
        self._steps = int(round(self.plant.t * rate))   # steps recorded so far

    @property
    def enabled(self) -> bool:
        return self.output is not None and self.output.enabled

    def advance(self, now: float) -> None:
        """Bring the plant up to `now` under the voltage held since the last change."""
        n = int((now - self.t0) * self.rate) - int(round(self.plant.t * self.rate))
        if n > 0:
            volts = self.output.volts if self.output else 0.0
            _, x_true, _ = core.run_open_loop(self.plant, np.full(n, volts))
            self._record(x_true)

    def _record(self, x_true: np.ndarray) -> None:
        """The true positions of the steps just run (each at its step's start)."""
        n, i = len(x_true), self._steps % TRUTH_KEPT
        if n >= TRUTH_KEPT:
            x_true, i = x_true[-TRUTH_KEPT:], (self._steps + n - TRUTH_KEPT) % TRUTH_KEPT
        k = min(len(x_true), TRUTH_KEPT - i)
        self._truth[i:i + k] = x_true[:k]
        self._truth[:len(x_true) - k] = x_true[k:]
        self._steps += n

    def truth(self, seconds: float) -> tuple[np.ndarray, np.ndarray]:
        """The true position (m) at every plant step of the last `seconds` (as far as kept),
        and each step's instant (s, monotonic)."""
        n = min(self._steps, TRUTH_KEPT, max(0, int(seconds * self.rate)))
        idx = np.arange(self._steps - n, self._steps)
        return self.t0 + idx / self.rate, self._truth[idx % TRUTH_KEPT].copy()

    def measure(self, now: float) -> float:
        self.advance(now)
        return self.plant.measure()


class Device:
    """What both models share: identity, the common messages, update messages, counters."""

    model = ""

    def __init__(self, serial: int, stage: Stage, schedule: Schedule, opts: LinkOptions,
                 firmware: tuple[int, int, int] = (1, 0, 3)) -> None:
        self.serial, self.stage, self.schedule = serial, stage, schedule
        self.opts, self.firmware = opts, firmware
        self.port = Port()
        self.rng = random.Random()         # for faults.py; the Emulator seeds it from --seed
        self.requests = self.replies = 0
        self.unplugs = 0
        self.updates = False
        self.last_update = 0.0
        ignore: Handler = lambda f, now: None
        self.handlers: dict[int, Handler] = {
            **dict.fromkeys(IGNORED, ignore),
            MsgId.HW_REQ_INFO: self._info,
            MsgId.HW_START_UPDATEMSGS: self._start_updates,
            MsgId.HW_STOP_UPDATEMSGS: self._stop_updates,
            MsgId.PZ_REQ_PZSTATUSUPDATE: lambda f, now: self.status(),
            **self._handlers(),
        }

    def _handlers(self) -> dict[int, Handler]:
        return {}

    def handle(self, f: Frame, now: float) -> bytes | None:
        """The reply to one frame from the host, if it has one."""
        self.requests += 1
        if f.dest not in (USB_UNIT, RACK):
            return None                                  # not addressed to us
        h = self.handlers.get(f.msg_id)
        return h(f, now) if h else None

    def _info(self, f: Frame, now: float) -> bytes:
        return codec.encode_hw_info(codec.HwInfo(
            self.serial, self.model, HW_TYPE, self.firmware,
            f"piezod emulated {self.model}", 1, 0, 1))

    def _start_updates(self, f: Frame, now: float) -> None:
        self.updates = True

    def _stop_updates(self, f: Frame, now: float) -> None:
        self.updates = False

    def _status_code(self) -> int:
        return 0

    def _status_position(self) -> int:
        return 0

    def status(self) -> bytes:
        """PZ_GET_PZSTATUSUPDATE: both report the piezo and the gauge connected and zeroed."""
        names = ["piezo_connected", "gauge_connected", "active", "zeroed"]
        if self.stage.enabled:
            names.append("enabled")
        return codec.pack(MsgId.PZ_GET_PZSTATUSUPDATE, self._status_code(),
                          self._status_position(), codec.status_bits(*names), to_host=True)


class KpzDevice(Device):
    """The piezo driver: output enable, position control mode, voltage, limit, input source."""

    model = "KPZ101"

    def __init__(self, *args, **kw) -> None:
        self.voltage_limit = 150.0         # V
        self.code = 0                      # output code
        self.enabled = False
        self.mode = 1                      # open loop
        self.input_src = 1
        # what the host did to the output, in order: (t s monotonic, event, volts set V,
        # enabled, volts out V); event is "volts" (a PZ_SET_OUTPUTVOLTS received, taken or
        # not), "enable", "disable", "limit" or "inject"
        self.output_log: collections.deque[tuple[float, str, float, bool, float]] = \
            collections.deque(maxlen=OUTPUT_LOG)
        super().__init__(*args, **kw)
        self.stage.output = self

    @property
    def volts(self) -> float:
        """The output, V: the voltage set while enabled; a disabled output is at 0 V."""
        return codec.code_to_volts(self.code, self.voltage_limit) if self.enabled else 0.0

    def _log(self, now: float, event: str) -> None:
        self.output_log.append((now, event, codec.code_to_volts(self.code, self.voltage_limit),
                                self.enabled, self.volts))

    def set_output(self, volts: float) -> None:
        """As if another program had left it: open loop, software input, enabled at `volts`
        (V) (the emulator's `output kpz V`)."""
        self.stage.advance(time.monotonic())
        self.mode, self.input_src = 1, 0
        self.code = codec.volts_to_code(volts, self.voltage_limit)
        self.enabled = True
        self._log(time.monotonic(), "inject")

    def _handlers(self) -> dict[int, Handler]:
        M = MsgId
        return {
            M.MOD_SET_CHANENABLESTATE: self._set_enable,
            M.MOD_REQ_CHANENABLESTATE:
                lambda f, now: codec.short_to_host(M.MOD_GET_CHANENABLESTATE, 1),
            M.PZ_SET_POSCONTROLMODE: self._set_mode,
            M.PZ_REQ_POSCONTROLMODE:
                lambda f, now: codec.short_to_host(M.PZ_GET_POSCONTROLMODE, self.mode),
            M.PZ_SET_OUTPUTVOLTS: self._set_volts,
            M.PZ_REQ_OUTPUTVOLTS:
                lambda f, now: codec.pack(M.PZ_GET_OUTPUTVOLTS, self.code, to_host=True),
            M.PZ_SET_INPUTVOLTSSRC: self._set_input_src,
            M.PZ_REQ_INPUTVOLTSSRC: lambda f, now: self._input_src_frame(),
            M.PZ_SET_TPZ_IOSETTINGS: self._set_io,
            M.PZ_REQ_TPZ_IOSETTINGS: lambda f, now: codec.pack(
                M.PZ_GET_TPZ_IOSETTINGS, codec.VOLTAGE_LIMITS[self.voltage_limit], 3, 0, 0,
                to_host=True),
        }

    def _status_code(self) -> int:
        return self.code

    def _input_src_frame(self) -> bytes:
        return codec.pack(MsgId.PZ_GET_INPUTVOLTSSRC, self.input_src, to_host=True)

    def _set_enable(self, f: Frame, now: float) -> None:
        self.stage.advance(now)
        self.enabled = f.param2 == 1
        self._log(now, "enable" if self.enabled else "disable")
        if self.enabled and self.opts.unrequested:
            # the real device sends this unasked some time after an enable
            self.schedule.push(now + UNREQUESTED_AFTER, self.port, self._input_src_frame())

    def _set_mode(self, f: Frame, now: float) -> None:
        self.mode = f.param2

    def _set_volts(self, f: Frame, now: float) -> None:
        if f.data is None:
            return
        code = codec.decode(f)
        if 0 <= code <= codec.CODE_FULL and self.mode in OPEN_LOOP_MODES:
            self.stage.advance(now)
            self.code = code
        self._log(now, "volts")

    def _set_input_src(self, f: Frame, now: float) -> None:
        if f.data is not None:
            self.input_src = codec.decode(f)

    def _set_io(self, f: Frame, now: float) -> None:
        if f.data is None:
            return
        lim = codec.decode(f)["voltage_limit"]
        if lim is not None:
            self.stage.advance(now)
            self.voltage_limit = lim
            self._log(now, "limit")


class KsgDevice(Device):
    """The strain-gauge reader: readings of the stage's position, max travel, display mode,
    zeroing."""

    model = "KSG101"

    def __init__(self, *args, max_travel: float = 40e-6, **kw) -> None:
        self.max_travel = max_travel       # m
        self.display_mode = 1
        self.zero_offset = 0.0             # m, set by PZ_SET_ZERO
        self.stuck_reading: int | None = None
        # every reading sent: (t s monotonic, when it was taken; the reading code; the true
        # position then, m, in the reading's frame: the plant's position less the zero)
        self.samples: collections.deque[tuple[float, int, float]] = \
            collections.deque(maxlen=SAMPLES_KEPT)
        super().__init__(*args, **kw)

    def _handlers(self) -> dict[int, Handler]:
        M = MsgId
        return {
            M.PZ_REQ_TSG_READING: self._reading_frame,
            M.PZ_REQ_MAXTRAVEL: lambda f, now: codec.pack(
                M.PZ_GET_MAXTRAVEL, round(self.max_travel / codec.MAX_TRAVEL_UNIT),
                to_host=True),
            M.PZ_SET_TSG_IOSETTINGS: self._set_io,
            M.PZ_REQ_TSG_IOSETTINGS: lambda f, now: codec.pack(
                M.PZ_GET_TSG_IOSETTINGS, 1, self.display_mode, 0, 0, 0, to_host=True),
            M.PZ_SET_ZERO: self._set_zero,
        }

    def position(self, now: float) -> float:
        return self.stage.measure(now) - self.zero_offset

    def reading(self, now: float) -> int:
        """The position as an i16 fraction of max travel, clipped to its range."""
        r = round(self.position(now) / self.max_travel * codec.CODE_FULL)
        return max(codec.READING_MIN, min(codec.CODE_FULL, r))

    def _status_position(self) -> int:
        frac = self.position(time.monotonic()) / self.max_travel
        return max(0, min(codec.STATUS_POSITION_FULL, int(frac * codec.STATUS_POSITION_FULL)))

    def _reading_frame(self, f: Frame, now: float) -> bytes:
        if self.opts.stuck:
            if self.stuck_reading is None:
                self.stuck_reading = self.reading(now)
            r = self.stuck_reading
        else:
            self.stuck_reading = None
            r = self.reading(now)
        self.samples.append((now, r, self.stage.plant.x - self.zero_offset))
        return codec.pack(MsgId.PZ_GET_TSG_READING, r, 0, to_host=True)

    def _set_io(self, f: Frame, now: float) -> None:
        if f.data is not None:
            self.display_mode = codec.decode(f)["display_mode"]

    def _set_zero(self, f: Frame, now: float) -> None:
        self.zero_offset += self.position(now)
