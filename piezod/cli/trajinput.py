"""What `piezod trajectory` reads from its user: a named reference's parameters with their
units (a position for a field in volts), and positions from an .npy or .csv file, checked and
resampled to the loop's rate."""

from __future__ import annotations

import math
import os
import re
import stat

from piezod.cli._common import CliError, unknown, value_in

__all__ = ["MAX_FILE_BYTES", "reference_params", "read_positions", "resample"]

MAX_FILE_BYTES = 800_000_000      # a trajectory file is refused above this size (800 MB)
# a reference field in volts (V/s) takes a position (velocity) too: volts = position / d
_POSITION_OF = {"V": ("m", "position"), "V/s": ("m/s", "velocity")}


# ------------------------------------------------------------------ named references

def reference_params(name: str, given: dict[str, str]) -> dict[str, object]:
    """The fields of reference `name` from KEY=VALUE texts, in the field's own unit
    (piezod.references.describe): a bare number is in that unit, a quantity is converted
    (piezod.units), and a field in V (V/s) also takes a position (velocity), divided by the
    reference's d (m/V; the `d` given, else its default, D_LINEAR) as the reference
    multiplies volts by d.  A list field takes VALUE,VALUE,...  CliError naming the key."""
    from piezod import references

    fields = {f["name"]: f for f in references.describe(name)}
    for k in given:
        if k not in fields:
            raise unknown(name, k, fields)
    d = references.D_LINEAR
    if "d" in fields:
        fd = fields["d"]
        d = _field("d", fd, given["d"], d) if "d" in given else fd["default"]
        if not fd["min"] < d <= fd["max"]:          # positions are divided by it
            raise CliError(f"d must be in ({fd['min']:g}, {fd['max']:g}] m/V, got {d:g}")
    out: dict[str, object] = {}
    for k, text in given.items():
        f = fields[k]
        parts = text.split(",")
        if f["type"] == "list":
            out[k] = [_field(f"{k}[{i}]", f, p.strip(), d) for i, p in enumerate(parts)]
        elif len(parts) > 1:
            raise CliError(f"{k} takes one value ({f['unit']}), got the list {text!r}")
        else:
            out[k] = _field(k, f, text, d)
    return out


def _field(key: str, f: dict, text: str, d: float) -> float:
    from piezod.units import UNITS

    unit = f["unit"]
    try:
        return value_in(key, text, unit)
    except CliError:
        if unit not in _POSITION_OF:
            raise
    pos, what = _POSITION_OF[unit]
    try:
        return value_in(key, text, pos) / d
    except CliError:
        raise CliError(f"{key}: {text!r} is neither {unit} (a bare number, or "
                       f"{', '.join(map(repr, UNITS[unit]))}) nor a {what} "
                       f"({', '.join(map(repr, UNITS[pos]))})") from None


# ------------------------------------------------------------------ trajectory files

def read_positions(path: str, file_rate: float | None):
    """(t in s or None, x in m) from a .npy (a 1-D float array, --file-rate needed) or a
    .csv (a column x, --file-rate needed; or columns t,x; an optional header line naming
    them), every value checked: CliError naming the file and what is wrong."""
    import numpy as np

    suffix = os.path.splitext(path)[1].lower()
    if suffix not in (".npy", ".csv", ".h5"):
        raise CliError(f"--file {path}: a trajectory file is .npy, .csv or .h5")
    with open(path, "rb") as f:               # OSError: main reports it, status 2
        st = os.fstat(f.fileno())             # of the file read, not of a name
        if not stat.S_ISREG(st.st_mode):
            raise CliError(f"--file {path} is not a regular file")
        if st.st_size > MAX_FILE_BYTES:
            raise CliError(f"--file {path} is {st.st_size / 1e6:.0f} MB: a trajectory file "
                           f"may be at most {MAX_FILE_BYTES / 1e6:.0f} MB")
        if suffix == ".h5":
            t, x, first = (*_h5(path), 0)
        else:
            t, x, first = (None, _npy(path, f), 0) if suffix == ".npy" else _csv(path, f)
    if t is None and file_rate is None:
        raise CliError(f"--file {path} holds no times (t): give its sample rate, --file-rate HZ")
    if t is not None and file_rate is not None:
        raise CliError(f"--file {path} has a t column, which sets its rate: --file-rate is "
                       f"for a file of positions alone")
    if len(x) < 2:
        raise CliError(f"--file {path} holds {len(x)} sample(s): at least 2 are needed")
    where = "sample {}" if suffix == ".npy" else "line {}"
    for name, col, unit in (("t", t, "s"), ("x", x, "m")):
        if col is None:
            continue
        bad = np.flatnonzero(~np.isfinite(col))
        if bad.size:
            at = where.format(int(bad[0]) + first)
            raise CliError(f"--file {path}: {name} at {at} is {float(col[bad[0]])!r}: every "
                           f"{name} must be a finite number ({unit})")
    if t is not None:
        bad = np.flatnonzero(~(np.diff(t) > 0))
        if bad.size:
            i = int(bad[0])
            raise CliError(f"--file {path}: t must increase strictly: t = {float(t[i + 1])!r} s "
                           f"at {where.format(i + 1 + first)} follows t = {float(t[i])!r} s")
    return t, x


def _h5(path: str):
    """(t s, x m) from an HDF5 file: a piezod recording (records.load) plays its setpoints
    x_d again at its rows' times; another file needs a 1-D dataset `x` (m), with `t` (s)
    or --file-rate."""
    import numpy as np

    from piezod.records import NO_H5PY, BadRecord, load

    try:
        import h5py
    except ImportError:
        raise CliError(f"--file {path}: an .h5 file needs h5py ({NO_H5PY})") from None
    try:
        with h5py.File(path, "r") as f:
            recording = f.attrs.get("format") is not None
            sets = {k: f[k] for k in ("t", "x") if isinstance(f.get(k), h5py.Dataset)}
            if not recording:
                if "x" not in sets:
                    raise CliError(f"--file {path}: neither a piezod recording nor a file "
                                   f"with a dataset x (m)")
                for k, ds in sets.items():
                    if ds.ndim != 1 or ds.dtype.kind not in "fiu":
                        raise CliError(f"--file {path}: dataset {k} is {ds.dtype} of shape "
                                       f"{ds.shape}: it must be 1-D numbers")
                if "t" in sets and sets["t"].shape != sets["x"].shape:
                    raise CliError(f"--file {path}: t and x have different lengths")
                return ((np.asarray(sets["t"][()], float) if "t" in sets else None),
                        np.asarray(sets["x"][()], float))
    except OSError as exc:
        raise CliError(f"--file {path}: not a readable HDF5 file ({exc})") from None
    try:
        r = load(path)
    except BadRecord as exc:
        raise CliError(f"--file {exc}") from None
    return np.asarray(r["t"], float), np.asarray(r["x_d"], float)


def _npy(path: str, f):
    import numpy as np

    try:
        a = np.load(f, allow_pickle=False)
    except (ValueError, EOFError) as exc:
        raise CliError(f"--file {path} is not a .npy array numpy reads ({exc})") from None
    if not isinstance(a, np.ndarray) or a.ndim != 1 or a.dtype.kind != "f":
        what = (f"{a.dtype} of shape {a.shape}" if isinstance(a, np.ndarray)
                else type(a).__name__)
        raise CliError(f"--file {path}: a 1-D array of floats (positions, m) is needed, got "
                       f"{what}")
    return np.array(a, dtype=float)


def _number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _csv(path: str, f):
    """(t or None, x, the line of the first sample) from a .csv of x or t,x (the binary
    file `f`, read as UTF-8 text)."""
    import io
    import itertools
    import warnings

    import numpy as np

    text = io.TextIOWrapper(f, encoding="utf-8-sig", newline=None)
    try:
        head = text.readline()
    except UnicodeDecodeError:
        raise CliError(f"--file {path} is not UTF-8 text") from None
    cells = [c.strip() for c in head.split(",")]
    if not head.strip():
        raise CliError(f"--file {path}: the first line is empty (expected x, t,x or numbers)")
    header = not all(map(_number, cells))
    if header and cells not in (["x"], ["t", "x"]):
        raise CliError(f"--file {path}: header {head.strip()[:60]!r}: the columns are x, or "
                       f"t,x (t in s, x in m)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")          # "input contained no data"
            rows = text if header else itertools.chain([head], text)
            data = np.loadtxt(rows, delimiter=",", ndmin=2, dtype=float, comments=None)
    except ValueError as exc:
        raise CliError(f"--file {path}: {_loadtxt_error(str(exc), int(header))}") from None
    cols = len(cells)
    if not data.size:
        raise CliError(f"--file {path} holds 0 samples: at least 2 are needed")
    if data.shape[1] != cols:
        raise CliError(f"--file {path}: the header names {cols} columns ({head.strip()}), "
                       f"the rows have {data.shape[1]}")
    if cols > 2:
        raise CliError(f"--file {path} has {cols} columns: one (x, m) or two (t in s, x in m)")
    first = 1 + int(header)
    if cols == 1:
        return None, data[:, 0].copy(), first
    return data[:, 0].copy(), data[:, 1].copy(), first


def _loadtxt_error(msg: str, header: int) -> str:
    """numpy.loadtxt's message with the file's line numbers (its rows count from the first
    line it read: from 0 in a conversion error, from 1 in a change of columns)."""
    m = re.match(r"could not convert string (.*) to float64 at row (\d+), column (\d+)", msg)
    if m:
        return (f"line {int(m[2]) + 1 + header}, column {m[3]}: {m[1]} is not a number")
    m = re.match(r"the number of columns changed from (\d+) to (\d+) at row (\d+)", msg)
    if m:
        return f"line {int(m[3]) + header} has {m[2]} columns, the lines before it {m[1]}"
    return msg


def resample(path: str, t, x, file_rate: float | None, rate: float, max_samples: int):
    """x (m) at the loop's `rate` (Hz) by linear interpolation, from the file's first
    sample to its last; its length is found in closed form and refused (CliError) above the
    daemon's `max_samples` (or a frame's size) before anything is computed."""
    import numpy as np

    from piezod.protocol import MAX_MESSAGE

    span = float(t[-1] - t[0]) if t is not None else (len(x) - 1) / file_rate     # s
    ticks = span * rate
    cap = min(max_samples, MAX_MESSAGE // 8)
    if not ticks + 1e-6 < cap:
        many = f"{math.floor(ticks + 1e-6) + 1}" if ticks < 1e15 else f"{ticks:.3g}"
        raise CliError(f"--file {path} lasts {span:.6g} s: {many} samples at the "
                       f"loop's {rate:g} Hz, over the daemon's max_samples ({max_samples})"
                       + (f" and the {MAX_MESSAGE // 8} samples a frame holds"
                          if cap < max_samples else ""))
    n = int(math.floor(ticks + 1e-6)) + 1
    if n < 2:
        raise CliError(f"--file {path} lasts {span:.6g} s: less than one tick at the loop's "
                       f"{rate:g} Hz")
    grid = np.arange(n) / rate
    if t is None:
        return np.interp(grid, np.arange(len(x)) / file_rate, x)
    return np.interp(t[0] + grid, t, x)
