"""The one base of piezod's own exceptions: `except PiezodError` catches every error piezod
raises on purpose (bad input, a refused request, a device that is missing), and nothing that
is a bug."""

from __future__ import annotations

__all__ = ["PiezodError"]


class PiezodError(Exception):
    """An error piezod raises on purpose, with a message meant for its user."""
