"""Fixtures for tests and benchmarks: a daemon and an APT emulator in subprocesses."""
