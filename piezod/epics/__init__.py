"""`piezod epics-ioc`: a Channel Access IOC (caproto) bridging EPICS clients to piezod daemons.

One motor record per axis, one daemon per axis; PVs for the controller's state, fault and loop
jitter; a waveform trajectory interface after the motor module's trajectoryScan.  See
docs/epics.md.  The daemon never imports this package; caproto is the optional extra
`piezod[epics]`, imported only by `piezod.epics.ioc` (and the bench).

- `piezod.epics.config`: the axes (prefix, name, runtime directory) from the command line or
  a TOML file, checked; no caproto.
- `piezod.epics.link`: one axis's daemon link (requests, telemetry, status, events); no caproto.
- `piezod.epics.ioc`: the PV groups and the server.
- `piezod.epics.bench`: the move-to-done latency through the IOC.
"""
