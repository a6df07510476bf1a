"""piezod: real-time control of piezoelectric actuators (SMCPE-PID with Bouc-Wen hysteresis)."""

__version__ = "0.1.0"
