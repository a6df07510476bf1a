"""Thorlabs APT: codec, device drivers, the apt backend and a device emulator (docs/apt.md)."""
