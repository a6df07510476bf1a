"""The daemon's own recordings: the loop's ring, every row, to an HDF5 file (h5py).

Gap-free by construction, and a gap, should one happen, is written down:
- The serve loop (`Recorder.feed`, from `Daemon.periodic`, at the telemetry rate) copies the
  ring's rows that are new since its cursor and hands the block, with the seq of its first
  row, to a writer thread through a bounded queue (`put_nowait`: the serving thread never
  waits for the writer, and the loop never waits for anything).  It does not read PUB,
  which drops at its high-water mark.
- A block the queue has no room for is not dropped: its rows stay in the ring (it holds
  `[telemetry] ring` seconds) and are offered again at the next pass.  Rows are lost only
  when the ring has overwritten them before they were copied: before the copy (the cursor
  is more than the ring behind the loop's seq) or during it (the loop's seq, read again
  after the copy, shows the oldest rows copied may have been rewritten meanwhile).  Those
  rows are a gap: (first missing seq, count).
- The writer sees each block's first seq, so it knows every gap from the discontinuity
  alone and writes it to the `gaps` dataset; `gap_rows` (an attribute) is their total.
  Every row's seq is in the `seq` dataset (int64): continuity anyone can check.
- The file is NAME.h5.part while it is written, renamed NAME.h5 once closed (never over an
  existing file); a recording that failed stays NAME.h5.part.

h5py is imported only when a recording starts (`pip install 'piezod[record]'`).
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import importlib.util
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from piezod import __version__
from piezod.protocol import Code, ProtocolError
from piezod.paths import sync_dir
from piezod.records import (FIELD_NAMES, FIELD_UNITS, H5_FORMAT, H5_SUFFIX, H5_VERSION,
                            NAME_RULE, NO_H5PY, PART_SUFFIX, valid_name)

if TYPE_CHECKING:
    from piezod.daemon.server import Daemon

__all__ = ["Recorder", "Recording", "Reservation", "check_name", "MAX_SECONDS", "QUEUE_BLOCKS"]

log = logging.getLogger("piezod")

MAX_SECONDS = 86400.0      # s: the longest recording, with `seconds` or without
QUEUE_BLOCKS = 256         # blocks in the writer's queue (12.8 s at 20 Hz of telemetry)
CHUNK_ROWS = 16384         # rows an HDF5 chunk holds (128 KiB a column)
FLUSH_S = 1.0              # s between the writer's flushes of the file
COALESCE_ROWS = 1 << 16    # rows the writer gathers from the queue into one write at most
DIR_MODE = 0o750
FILE_MODE = 0o640
SUFFIXES = 100             # NAME-1 .. NAME-99 tried for a default name that is taken


def _stamp() -> str:
    return time.strftime("%Y%m%d-%H%M%S")


def check_name(name: Any) -> str:
    """A recording's name as given: a file stem of [A-Za-z0-9._-], 1-64 characters, not
    starting with a dot; BAD_PARAMS otherwise."""
    if not valid_name(name):
        shown = repr(name[:70]) if isinstance(name, str) else type(name).__name__
        raise ProtocolError(Code.BAD_PARAMS, f"name must be {NAME_RULE} (got {shown})")
    assert isinstance(name, str)
    return name


def h5py_available() -> bool:
    return importlib.util.find_spec("h5py") is not None


@dataclass
class Reservation:
    """A recording's file, taken (NAME.h5.part made empty, exclusively) before the recording
    starts, so that a refusal comes before anything else changes."""

    name: str
    final: Path            # NAME.h5
    part: Path             # NAME.h5.part

    def discard(self) -> None:
        try:
            self.part.unlink()
        except OSError:
            pass


@dataclass
class Recording:
    """One recording, as the serve loop sees it: the rows it hands over, from `first_seq`
    up to (not including) `stop_seq`."""

    res: Reservation
    first_seq: int
    stop_seq: int
    rate: float                                    # Hz
    traj: int = 0                                  # the trajectory it records (0: none)
    next_seq: int = 0                              # the next row to hand over
    rows: int = 0                                  # rows handed to the writer
    gap_rows: int = 0                              # rows lost (the ring overran)
    gaps: list[tuple[int, int]] = field(default_factory=list)
    reason: str = ""                               # why it ended ("" while it runs)
    writer: _Writer | None = None
    q: queue.Queue | None = None                   # blocks (first seq, rows) to the writer

    @property
    def path(self) -> Path:
        return self.res.final

    @property
    def seconds(self) -> float:
        """The span recorded, s."""
        return (max(self.next_seq, self.first_seq) - self.first_seq) / self.rate

    def gap(self, first: int, n: int) -> None:
        self.gaps.append((first, n))
        self.gap_rows += n

    def summary(self) -> dict[str, Any]:
        w = self.writer
        state = "recording" if not self.reason else (w.state if w is not None else "closed")
        return {"path": str(self.path if state != "failed" else self.res.part),
                "name": self.res.name, "rows": self.rows, "gap_rows": self.gap_rows,
                "seconds": self.seconds, "started_seq": self.first_seq,
                "stop_seq": self.stop_seq, "trajectory": self.traj or None, "state": state,
                "ended": self.reason or None, "error": w.error if w is not None else None}


class _Writer(threading.Thread):
    """Writes the blocks of the queue to NAME.h5.part with h5py, then closes, syncs and
    renames it NAME.h5.  Owns the file: the serve loop only puts blocks and sets `stop_seq`."""

    def __init__(self, res: Reservation, meta: dict[str, Any], first_seq: int,
                 q: queue.Queue, stall: threading.Event | None = None) -> None:
        super().__init__(name="piezod-recorder", daemon=True)
        self.res, self.meta, self.q = res, meta, q
        self.expect = first_seq          # the seq the next row should have
        self.rows = 0
        self.gaps: list[tuple[int, int]] = []
        self.stop_seq: int | None = None   # set once, last, by the serve loop
        self.ended = ""
        self.state = "recording"           # then "closed" or "failed"
        self.error: str | None = None
        self._done = threading.Event()
        self._stall = stall               # tests: the writer waits while it is clear

    def finish(self, stop_seq: int, reason: str) -> None:
        """No more blocks come: rows up to stop_seq (exclusive) were all put or are a gap."""
        self.ended = reason
        self.stop_seq = stop_seq

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def run(self) -> None:
        f = None
        try:
            import h5py

            f = h5py.File(self.res.part, "w")      # the empty file reserved for it
            self._layout(f)
            last_flush = time.monotonic()
            while True:
                if self._stall is not None:
                    self._stall.wait()
                try:
                    first, rows = self.q.get(timeout=0.1)
                except queue.Empty:
                    if self.stop_seq is not None and self.q.empty():
                        break
                    continue
                first, rows = self._gather(first, rows)
                self._write(f, first, rows)
                now = time.monotonic()
                if now - last_flush >= FLUSH_S:
                    f.flush()
                    last_flush = now
            assert self.stop_seq is not None
            if self.stop_seq > self.expect:        # the last rows were lost
                self._gap(f, self.expect, self.stop_seq - self.expect)
            self._close(f)
            f = None
            self._publish()
            self.state = "closed"
        except Exception as exc:       # a full disk, a file gone: the recording fails
            self.error = f"{type(exc).__name__}: {exc}"
            self.state = "failed"
            log.error("recording %s failed: %s (left as %s)", self.res.name, self.error,
                      self.res.part)
            if f is not None:
                try:
                    f.close()
                except Exception:
                    pass
        finally:
            self._done.set()

    def _layout(self, f: Any) -> None:
        for k, v in self.meta.items():
            f.attrs[k] = v
        for name, unit in zip(FIELD_NAMES, FIELD_UNITS):
            ds = f.create_dataset(name, shape=(0,), maxshape=(None,), dtype="f8",
                                  chunks=(CHUNK_ROWS,))
            ds.attrs["units"] = unit
        ds = f.create_dataset("seq", shape=(0,), maxshape=(None,), dtype="i8",
                              chunks=(CHUNK_ROWS,))
        ds.attrs["units"] = "1"
        ds.attrs["description"] = "the loop's row number (its tick): t = seq / rate_hz"
        g = f.create_dataset("gaps", shape=(0, 2), maxshape=(None, 2), dtype="i8",
                             chunks=(256, 2))
        g.attrs["columns"] = "first_missing_seq, count"
        g.attrs["units"] = "1"
        f.attrs["gap_rows"] = 0
        f.attrs["rows"] = 0
        f.attrs["complete"] = False

    def _gather(self, first: int, rows: np.ndarray) -> tuple[int, np.ndarray]:
        """This block and the ones queued right after it (contiguous ones only), as one."""
        parts = [rows]
        n, end = len(rows), first + len(rows)
        while n < COALESCE_ROWS:
            try:
                nxt_first, nxt = self.q.queue[0]      # peek: a gap ends the gathering
            except IndexError:
                break
            if nxt_first != end:
                break
            self.q.get_nowait()
            parts.append(nxt)
            n += len(nxt)
            end += len(nxt)
        return first, (parts[0] if len(parts) == 1 else np.concatenate(parts))

    def _gap(self, f: Any, first: int, n: int) -> None:
        self.gaps.append((first, n))
        g = f["gaps"]
        g.resize((len(g) + 1, 2))
        g[-1] = (first, n)
        f.attrs["gap_rows"] = sum(c for _, c in self.gaps)

    def _write(self, f: Any, first: int, rows: np.ndarray) -> None:
        if first > self.expect:
            self._gap(f, self.expect, first - self.expect)
        n, k = self.rows, len(rows)
        for i, name in enumerate(FIELD_NAMES):
            ds = f[name]
            ds.resize((n + k,))
            ds[n:] = rows[:, i]
        ds = f["seq"]
        ds.resize((n + k,))
        ds[n:] = np.arange(first, first + k, dtype=np.int64)
        self.rows = n + k
        self.expect = first + k
        f.attrs["rows"] = self.rows

    def _close(self, f: Any) -> None:
        f.attrs["stopped_seq"] = self.stop_seq
        f.attrs["ended"] = self.ended
        f.attrs["rows"] = self.rows
        f.attrs["gap_rows"] = sum(c for _, c in self.gaps)
        f.attrs["complete"] = True
        f.close()
        fd = os.open(self.res.part, os.O_RDONLY | os.O_CLOEXEC)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _publish(self) -> None:
        """NAME.h5.part -> NAME.h5, never over a file that is there (a hard link fails on
        one; where links are not supported, a rename once NAME.h5 is seen absent)."""
        part, final = self.res.part, self.res.final
        try:
            os.link(part, final)
            os.unlink(part)
        except FileExistsError:
            raise RuntimeError(f"{final} appeared while recording: the recording is left "
                               f"as {part}") from None
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV):
                raise
            if os.path.lexists(final):
                raise RuntimeError(f"{final} appeared while recording: the recording is "
                                   f"left as {part}") from None
            os.rename(part, final)
        sync_dir(final.parent)


def _model_info(d: Daemon) -> dict[str, Any]:
    """The controller's nominal model: its name, where it came from, a sha256 of its
    parameters (their JSON, keys sorted, floats as repr)."""
    model = d.ctrl.model
    text = json.dumps(dataclasses.asdict(model), sort_keys=True, default=str)
    src = d.cfg.model or f"the plant's preset {d.cfg.plant}"
    return {"name": model.name, "source": src,
            "sha256": hashlib.sha256(text.encode()).hexdigest()}


def _clock(d: Any) -> dict[str, Any]:
    """CLOCK_MONOTONIC and CLOCK_REALTIME (ns) of the loop's tick 0, by the daemon's clock
    mapping (hello's `clock`: the same tick0_realtime)."""
    t0 = d.loop.t0_ns
    rt = t0 + d.clock.offset_ns
    iso = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(rt // 10**9)) + \
        f".{rt % 10**9:09d}Z"
    return {"t0_monotonic_ns": t0, "t0_realtime_ns": rt, "t0_realtime": iso}


class Recorder:
    """The daemon's one recording at a time: start, feed (each serve pass), stop, status."""

    def __init__(self, d: Daemon, queue_blocks: int = QUEUE_BLOCKS) -> None:
        self.d = d
        self.queue_blocks = queue_blocks
        self.active: Recording | None = None     # being fed
        self.closing: Recording | None = None    # fed to its end, its writer still writing
        self.last: Recording | None = None       # the last one ended
        self.every = 1.0 / d.cfg.telemetry_hz    # s between feeds
        self.next_feed = 0.0
        self.stall: threading.Event | None = None  # tests: a writer that waits

    @property
    def directory(self) -> Path:
        return self.d.cfg.recording_dir

    # ------------------------------------------------------------------ starting
    def check_free(self) -> None:
        """BAD_PARAMS without h5py; BUSY while a recording runs or its file is still being
        written."""
        if not h5py_available():
            raise ProtocolError(Code.BAD_PARAMS, NO_H5PY)
        self._reap()
        r = self.active or self.closing
        if r is not None:
            what = "records" if r is self.active else "is still writing"
            raise ProtocolError(Code.BUSY, f"the daemon {what} {r.path} (one recording at a "
                                           f"time: record_stop, or wait for it to end)")

    def reserve(self, name: str | None, default: str) -> Reservation:
        """The recording directory made if missing, and NAME.h5.part created there
        exclusively: `name` as given (BAD_PARAMS if NAME.h5 or its .part is there), or
        `default` with -1, -2, ... added until free.  An OS error (a directory that cannot
        be made or written) is BAD_PARAMS naming the directory and the error."""
        self.check_free()
        directory = self.directory
        if not directory.is_absolute():
            raise ProtocolError(Code.BAD_PARAMS, f"the recording directory {directory} is not "
                                                 f"an absolute path ([recording] directory)")
        try:
            directory.mkdir(mode=DIR_MODE, parents=True, exist_ok=True)
        except OSError as exc:
            raise self._os_error(directory, exc) from None
        stems = [name] if name is not None else \
            [default] + [f"{default}-{k}" for k in range(1, SUFFIXES)]
        for stem in stems:
            final = directory / f"{stem}{H5_SUFFIX}"
            part = final.with_name(final.name + PART_SUFFIX)
            if os.path.lexists(final):
                continue
            try:
                fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW |
                             os.O_CLOEXEC, FILE_MODE)
            except FileExistsError:
                continue
            except OSError as exc:
                raise self._os_error(directory, exc) from None
            os.close(fd)
            if os.path.lexists(final):        # made meanwhile: leave it, try the next
                os.unlink(part)
                continue
            return Reservation(stem, final, part)
        if name is not None:
            raise ProtocolError(Code.BAD_PARAMS, f"{directory / (name + H5_SUFFIX)} (or its "
                                                 f"{PART_SUFFIX}) exists: recordings are "
                                                 f"never overwritten; choose another name")
        raise ProtocolError(Code.BUSY, f"{default}{H5_SUFFIX} and {SUFFIXES - 1} suffixed "
                                       f"names are taken in {directory}: ask again later")

    @staticmethod
    def _os_error(directory: Path, exc: OSError) -> ProtocolError:
        code = errno.errorcode.get(exc.errno or 0, "?")
        return ProtocolError(Code.BAD_PARAMS, f"cannot record in {directory}: "
                                              f"{exc.strerror or exc} ({code}); see "
                                              f"[recording] directory")

    def begin(self, res: Reservation, first_seq: int, stop_seq: int, traj: int = 0,
              approach: int = 0) -> Recording:
        """Record rows first_seq .. stop_seq - 1 into the reserved file."""
        d = self.d
        r = Recording(res, first_seq, stop_seq, d.rate, traj, next_seq=first_seq)
        meta: dict[str, Any] = {
            "format": H5_FORMAT, "format_version": H5_VERSION, "piezod_version": __version__,
            "name": res.name, "rate_hz": float(d.rate), "period_ns": d.loop.period_ns,
            "started_seq": first_seq, "stop_seq_planned": stop_seq,
            "started_time": first_seq / d.rate,
            **_clock(d),
            "config": json.dumps(dataclasses.asdict(d.cfg), default=str),
            "controller": json.dumps(d.cp.to_dict()),
            "model": json.dumps(_model_info(d)),
            "backend": d.backend.name,
            "backend_serials": json.dumps(d.backend.serials()),
            "trajectory": traj, "approach": approach,
        }
        r.q = queue.Queue(maxsize=self.queue_blocks)
        r.writer = _Writer(res, meta, first_seq, r.q, self.stall)
        r.writer.start()
        self.active = r
        self.next_feed = 0.0
        log.info("recording to %s from seq %d", res.part, first_seq)
        return r

    # ------------------------------------------------------------------ feeding
    def feed(self, now: float | None = None, force: bool = False) -> None:
        """Each serve pass: at the telemetry rate (or `force`), the rows new since the cursor
        to the writer; the recording ended once its stop_seq is reached, its trajectory is
        over, or its writer failed.  Never waits."""
        self._reap()
        r = self.active
        if r is None:
            return
        now = time.monotonic() if now is None else now
        if not force and now < self.next_feed:
            return
        self.next_feed = now + self.every
        assert r.writer is not None
        if r.writer.done:                     # it failed: nothing more goes to it
            self._end(r, "the writer failed")
            return
        if r.traj:
            self._follow_trajectory(r)
        self._hand(r, min(self.d.loop.seq, r.stop_seq))
        if r.next_seq >= r.stop_seq:
            self._end(r, r.reason or ("trajectory played" if r.traj else "seconds recorded"))

    def _follow_trajectory(self, r: Recording) -> None:
        """A trajectory cut short (cancelled, superseded, a fault) ends its recording at the
        row the daemon sees it so."""
        from piezod.daemon.registry import TrajState

        self.d.refresh()
        try:
            t = self.d.registry.get(r.traj)
        except ProtocolError:                  # forgotten: long finished
            return
        if t.state is TrajState.CANCELLED and not r.reason:
            r.stop_seq = max(r.first_seq, min(r.stop_seq, self.d.loop.seq))
            r.reason = "trajectory cancelled"

    def _hand(self, r: Recording, end: int) -> None:
        """Rows r.next_seq .. end - 1 to the writer's queue, or a gap for those the ring has
        overwritten; a block that finds the queue full stays in the ring for the next pass."""
        loop = self.d.loop
        assert r.q is not None
        keep = loop.capacity - 1          # rows of the ring safe to read (one is being written)
        while r.next_seq < end:
            oldest = loop.seq - keep
            if r.next_seq < oldest:                      # overwritten before the copy
                n = min(oldest, end) - r.next_seq
                r.gap(r.next_seq, n)
                r.next_seq += n
                continue
            first = r.next_seq
            rows = loop.records(first, end)
            oldest = loop.seq - keep
            if first < oldest:                           # rewritten during the copy
                cut = min(oldest, end) - first
                r.gap(first, cut)
                first += cut
                rows = rows[cut:]
                if not len(rows):
                    r.next_seq = first
                    continue
            try:
                r.q.put_nowait((first, rows))
            except queue.Full:
                r.next_seq = first       # the rows stay in the ring: offered again next pass
                return
            r.rows += len(rows)
            r.next_seq = end

    def _end(self, r: Recording, reason: str) -> None:
        r.reason = r.reason or reason
        assert r.writer is not None
        r.writer.finish(r.next_seq, r.reason)
        self.active = None
        self.closing = r
        log.info("recording %s ended (%s): %d rows, %d gap rows", r.res.name, r.reason,
                 r.rows, r.gap_rows)

    def _reap(self) -> None:
        r = self.closing
        if r is not None and r.writer is not None and r.writer.done:
            self.closing = None
            self.last = r

    # ------------------------------------------------------------------ stopping
    def stop(self, reason: str = "record_stop") -> Recording:
        """End the recording at the loop's row now (BUSY when none runs): the rows still in
        the ring up to there are handed over by the next passes, then the writer closes."""
        r = self.active
        if r is None:
            raise ProtocolError(Code.BUSY, "nothing is being recorded")
        r.stop_seq = max(r.first_seq, min(r.stop_seq, self.d.loop.seq))
        r.reason = reason
        self.feed(force=True)
        return r

    def close(self, timeout: float = 10.0) -> None:
        """At shutdown, once the loop has stopped: every row left to the writer (waiting for
        room in its queue now), and the file closed, within `timeout` s."""
        deadline = time.monotonic() + timeout
        r = self.active
        if r is not None:
            r.stop_seq = max(r.first_seq, min(r.stop_seq, self.d.loop.seq))
            r.reason = r.reason or "the daemon stopped"
            while self.active is not None and time.monotonic() < deadline:
                self.feed(force=True)
                if self.active is not None:
                    time.sleep(0.01)
            if self.active is not None:
                self._end(r, r.reason)
        w = self.closing.writer if self.closing is not None else None
        if w is not None:
            if self.stall is not None:
                self.stall.set()
            w.join(max(0.0, deadline - time.monotonic()))
            if w.is_alive():
                log.error("recording %s: not closed in %g s; left as %s", w.res.name,
                          timeout, w.res.part)
        self._reap()

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any] | None:
        """status.recording: {path, rows, gap_rows, seconds} of the one running, or None."""
        r = self.active
        if r is None:
            return None
        return {"path": str(r.path), "rows": r.rows, "gap_rows": r.gap_rows,
                "seconds": r.seconds}

    def report(self) -> dict[str, Any]:
        """record_status: the recording running (or still being written) and the last one."""
        self._reap()
        now = self.active or self.closing
        return {"recording": now.summary() if now is not None else None,
                "last": self.last.summary() if self.last is not None else None,
                "directory": str(self.directory), "h5py": h5py_available()}
