"""piezod: real-time control of piezoelectric actuators (SMCPE-PID with Bouc-Wen hysteresis)."""

from importlib import metadata as _metadata

try:
    # the one source of the version is pyproject.toml's, read from the installed metadata
    __version__ = _metadata.version("piezod")
except _metadata.PackageNotFoundError:      # a source tree put on sys.path by hand
    __version__ = "0+unknown"
