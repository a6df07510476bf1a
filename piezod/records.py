"""The loop's per-tick record, as clients and files see it: its columns with their units, and
how the `flags` column packs the controller's flags, the loop's state and its fault; and
`load`, the one reader of every record file the project writes.

The C core writes these (csrc/piezod_core.h, PZ_REC_*); this module is what a client reads
without loading the core, and piezod.core.rtloop checks it against the header at import.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piezod.errors import PiezodError

__all__ = ["RECORD_FIELDS", "FIELD_NAMES", "FIELD_UNITS", "FLAG_MASK", "STATE_SHIFT",
           "STATE_MASK", "FAULT_SHIFT", "FAULT_MASK", "STATE_NAMES", "FLAG_ON_TARGET",
           "unpack_flags", "on_target",
           "Record", "BadRecord", "load", "H5_FORMAT", "H5_VERSION", "H5_JSON_ATTRS",
           "H5_SUFFIX", "PART_SUFFIX", "NO_H5PY", "NAME_RE", "NAME_RULE", "valid_name"]

# (name, unit) of each column, in order; the C names are PZ_REC_<NAME upper> (x_d: XD)
RECORD_FIELDS = (("t", "s"), ("x", "m"), ("x_d", "m"), ("e", "m"), ("s", "m/s"), ("u", "V"),
                 ("h", "m"), ("p_est", "N"), ("late", "s"), ("compute", "s"), ("flags", "1"),
                 ("traj", "1"), ("age", "s"))
FIELD_NAMES = tuple(n for n, _ in RECORD_FIELDS)
FIELD_UNITS = tuple(u for _, u in RECORD_FIELDS)

FLAG_MASK = 255          # controller flags: saturated high 1, low 2, slew-limited 4; the
                         # loop's: envelope cut 8, on target 16
FLAG_ON_TARGET = 16      # closed loop holding, |e| within the tolerance for the settle time
STATE_SHIFT, STATE_MASK = 8, 15
FAULT_SHIFT, FAULT_MASK = 12, 15
# the loop's states by their code (PZ_STATE_*)
STATE_NAMES = ("idle", "running", "fault", "shutdown", "done")


def unpack_flags(flags: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `flags` column as (controller flags, state code, fault code), integer arrays."""
    f = np.asarray(flags).astype(np.int64)
    return f & FLAG_MASK, (f >> STATE_SHIFT) & STATE_MASK, (f >> FAULT_SHIFT) & FAULT_MASK


def on_target(flags: np.ndarray | float) -> np.ndarray:
    """Whether each row of the `flags` column says the axis is on target (FLAG_ON_TARGET)."""
    return (np.asarray(flags).astype(np.int64) & FLAG_ON_TARGET) != 0


# ---------------------------------------------------------------- record files

# the daemon's HDF5 recording (piezod.daemon.recorder writes it; docs/protocol.md, Recording)
H5_FORMAT = "piezod-recording"       # the file's `format` attribute
H5_VERSION = 1                       # its `format_version`
H5_SUFFIX = ".h5"
PART_SUFFIX = ".part"                # NAME.h5.part while it is written; NAME.h5 once closed
# attributes held as JSON text (HDF5 attributes have no null and no nested maps)
H5_JSON_ATTRS = ("config", "controller", "model", "backend_serials")
NO_H5PY = "h5py is not installed: pip install 'piezod[record]'"
# a recording's name: the file stem of NAME.h5 in the recording directory
NAME_RE = re.compile(r"[A-Za-z0-9._-]{1,64}")
NAME_RULE = "a file stem of 1-64 characters from A-Z a-z 0-9 . _ -, not starting with a dot"


def valid_name(name: object) -> bool:
    """Whether `name` may name a recording (NAME_RULE): no path separator, nothing hidden."""
    return isinstance(name, str) and bool(NAME_RE.fullmatch(name)) and not name.startswith(".")

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_ZIP_MAGIC = b"PK\x03\x04"
# the units of the columns the offline tools write (`piezod simulate --out`, `excite`)
_KNOWN_UNITS = {**dict(RECORD_FIELDS), "x_true": "m", "seq": "1"}


class BadRecord(PiezodError, ValueError):
    """A file `load` cannot read as a record; the message names the file and what is wrong
    (`reason` alone, without the path)."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


@dataclass
class Record:
    """One record, whatever file it came from: equal-length 1-D arrays by name (SI, each
    unit in `units`), the rate (Hz), the file's other attributes, and the rows missing from
    it (`gaps`: 0 for a complete record)."""

    fields: dict[str, np.ndarray]
    units: dict[str, str]
    rate: float                          # Hz
    attrs: dict[str, Any] = field(default_factory=dict)
    gaps: int = 0                        # rows missing (sequence gaps)
    path: str = ""
    layout: str = ""                     # "h5", "record-npz" or "columns-npz"

    def __len__(self) -> int:
        return len(next(iter(self.fields.values()))) if self.fields else 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.need(name)[0]

    def need(self, *names: str) -> list[np.ndarray]:
        """The arrays `names`, or BadRecord naming those the record lacks."""
        missing = [n for n in names if n not in self.fields]
        if missing:
            raise BadRecord(self.path, f"missing field(s) {', '.join(missing)} (it has "
                                       f"{', '.join(self.fields) or 'none'})")
        return [self.fields[n] for n in names]


def load(path: str | os.PathLike) -> Record:
    """The record in `path`: the daemon's HDF5 recording (record_start, start_trajectory
    record=true), `piezod record`'s npz (data, fields, units, rate, gaps), or the npz of
    named columns that `piezod excite` (t, u, x, meta) and `piezod simulate --out` (t, x,
    x_d, u, ..., rate, units) write.  Checked before it is trusted: every field a finite-size
    1-D array of one length, a positive finite rate, units known; BadRecord says what is
    wrong otherwise."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise BadRecord(p, exc.strerror or str(exc)) from None
    if head == _HDF5_MAGIC:
        return _load_h5(p)
    if head[:4] == _ZIP_MAGIC:
        return _load_npz(p)
    raise BadRecord(p, "not a record (not an npz file, nor an HDF5 file)")


def _rate(p: Path, v: Any, where: str) -> float:
    try:
        r = float(np.asarray(v).reshape(()))
    except (TypeError, ValueError):
        raise BadRecord(p, f"{where} is not a number (got {v!r:.60})") from None
    if not (math.isfinite(r) and r > 0):
        raise BadRecord(p, f"{where} must be a positive finite rate in Hz (got {r!r})")
    return r


def _same_length(p: Path, fields: dict[str, np.ndarray]) -> None:
    if not fields:
        raise BadRecord(p, "holds no fields")
    for k, a in fields.items():
        if a.ndim != 1:
            raise BadRecord(p, f"field {k} has shape {a.shape}, not one value a row")
        if a.dtype.kind not in "fiub":
            raise BadRecord(p, f"field {k} is not numeric (dtype {a.dtype})")
    lengths = {k: len(a) for k, a in fields.items()}
    if len(set(lengths.values())) > 1:
        shown = ", ".join(f"{k} {n}" for k, n in lengths.items())
        raise BadRecord(p, f"fields of different lengths ({shown})")


def _units(p: Path, names: Any, given: dict[str, Any]) -> dict[str, str]:
    out = {}
    for k in names:
        u = given.get(k, _KNOWN_UNITS.get(k))
        if not isinstance(u, str):
            raise BadRecord(p, f"field {k} has no unit")
        out[k] = u
    return out


def _text(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _json(p: Path, text: Any, what: str) -> Any:
    try:
        return json.loads(_text(np.asarray(text).reshape(()).item()))
    except (ValueError, TypeError):
        raise BadRecord(p, f"{what} is not JSON text") from None


def _load_npz(p: Path) -> Record:
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise BadRecord(p, f"not a readable npz file ({exc})") from None
    if "data" in arrays and "fields" in arrays:
        return _record_npz(p, arrays)
    return _columns_npz(p, arrays)


def _record_npz(p: Path, z: dict[str, np.ndarray]) -> Record:
    """`piezod record` / Client.record: data (rows x fields), fields, units, rate, gaps."""
    data, names = z["data"], z["fields"]
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise BadRecord(p, "fields must be a list of names")
    names = [_text(n) for n in names]
    if len(set(names)) != len(names):
        raise BadRecord(p, "fields names a column twice")
    if data.ndim != 2 or data.shape[1] != len(names) or data.dtype.kind not in "fiu":
        raise BadRecord(p, f"data has shape {data.shape} ({data.dtype}): expected rows x "
                           f"{len(names)} numbers (one column per field)")
    given: dict[str, Any] = {}
    if "units" in z:
        u = z["units"]
        if u.ndim != 1 or len(u) != len(names):
            raise BadRecord(p, f"units has {u.size} entries for {len(names)} fields")
        given = {n: _text(v) for n, v in zip(names, u)}
    fields = {n: data[:, i] for i, n in enumerate(names)}
    if "rate" in z:
        rate = _rate(p, z["rate"], "rate")
    else:
        rate = _rate_from_t(p, fields)
    gaps = 0
    if "gaps" in z:
        g = z["gaps"]
        if g.shape != () or g.dtype.kind not in "iu" or int(g) < 0:
            raise BadRecord(p, f"gaps must be a count of rows >= 0 (got {g!r:.60})")
        gaps = int(g)
    return Record(fields, _units(p, names, given), rate, {}, gaps, str(p), "record-npz")


def _rate_from_t(p: Path, fields: dict[str, np.ndarray]) -> float:
    t = fields.get("t")
    if t is None or len(t) < 2:
        raise BadRecord(p, "has no rate, and no t (s) of two or more samples to take it from")
    dt = float(np.median(np.diff(t)))
    if not (math.isfinite(dt) and dt > 0):
        raise BadRecord(p, "has no rate, and its t (s) does not increase")
    return 1.0 / dt


def _columns_npz(p: Path, z: dict[str, np.ndarray]) -> Record:
    """Named 1-D columns: `piezod excite` (t, u, x, meta JSON with rate_hz and units) and
    `piezod simulate --out` (t, x, x_true, x_d, e, s, u, h, p_est, rate, units JSON)."""
    meta: dict[str, Any] = {}
    if "meta" in z:
        meta = _json(p, z.pop("meta"), "meta")
        if not isinstance(meta, dict):
            raise BadRecord(p, "meta is not a JSON map")
    given = meta.get("units", {})
    if "units" in z:
        given = _json(p, z.pop("units"), "units")
    if not isinstance(given, dict):
        raise BadRecord(p, "units is not a map of field to unit")
    rate_v = z.pop("rate", None)
    fields = {k: a for k, a in z.items()}
    _same_length(p, fields)
    given = {k: v for k, v in given.items() if k != "rate"}
    if rate_v is not None:
        rate = _rate(p, rate_v, "rate")
    elif "rate_hz" in meta:
        rate = _rate(p, meta["rate_hz"], "meta.rate_hz")
    else:
        rate = _rate_from_t(p, fields)
    return Record(fields, _units(p, fields, given), rate, meta, 0, str(p), "columns-npz")


def _attr(v: Any) -> Any:
    """An HDF5 attribute as plain Python (bytes as text, numpy scalars as numbers)."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray):
        return [_attr(x) for x in v.tolist()]
    if isinstance(v, np.generic):
        return v.item()
    return v


def _load_h5(p: Path) -> Record:
    """The daemon's recording: one dataset per column of RECORD_FIELDS (float64, its
    `units` attribute), `seq` (int64), `gaps` ((first missing seq, count) rows), and the
    file's attributes (docs/protocol.md, "Recording")."""
    try:
        import h5py
    except ImportError:
        raise BadRecord(p, f"an HDF5 file; reading it needs h5py ({NO_H5PY})") from None
    try:
        with h5py.File(p, "r") as f:
            attrs = {k: _attr(v) for k, v in f.attrs.items()}
            if attrs.get("format") != H5_FORMAT:
                raise BadRecord(p, f"an HDF5 file, but not a piezod recording (format "
                                   f"attribute {attrs.get('format')!r}, not {H5_FORMAT!r})")
            for k in H5_JSON_ATTRS:
                if k in attrs:
                    attrs[k] = _json(p, attrs[k], f"attribute {k}")
            rate = _rate(p, attrs.get("rate_hz"), "attribute rate_hz")
            fields: dict[str, np.ndarray] = {}
            units: dict[str, str] = {}
            for name in (*FIELD_NAMES, "seq"):
                ds = f.get(name)
                if not isinstance(ds, h5py.Dataset):
                    raise BadRecord(p, f"missing dataset {name!r} (a recording has "
                                       f"{', '.join(FIELD_NAMES)} and seq)")
                fields[name] = ds[()]
                u = ds.attrs.get("units")
                if u is None:
                    raise BadRecord(p, f"dataset {name!r} has no units attribute")
                units[name] = _attr(u)
            g = f.get("gaps")
            gaps = np.zeros((0, 2), np.int64) if g is None else np.asarray(g[()])
    except BadRecord:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise BadRecord(p, f"not a readable HDF5 recording ({exc})") from None
    _same_length(p, fields)
    seq = fields["seq"]
    if seq.dtype.kind not in "iu" or (len(seq) > 1 and not np.all(np.diff(seq) > 0)):
        raise BadRecord(p, "seq must be integers that increase row by row")
    if gaps.ndim != 2 or gaps.shape[1] != 2 or gaps.dtype.kind not in "iu" or \
            (gaps.size and gaps[:, 1].min() <= 0):
        raise BadRecord(p, f"gaps has shape {gaps.shape} ({gaps.dtype}): expected rows of "
                           f"(first missing seq, count > 0)")
    total = int(gaps[:, 1].sum())
    if attrs.get("gap_rows", total) != total:
        raise BadRecord(p, f"attribute gap_rows {attrs.get('gap_rows')!r} is not the sum of "
                           f"the gaps dataset ({total})")
    attrs["gaps"] = [(int(a), int(b)) for a, b in gaps]
    return Record(fields, units, rate, attrs, total, str(p), "h5")
