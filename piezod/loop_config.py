"""The real-time loop's settings as plain data: what piezod.core.rtloop.RtLoop runs with and
where the configuration schema takes its defaults from (no core needed to read them)."""

from __future__ import annotations

from dataclasses import dataclass, field

from piezod.trajectory import Limits

__all__ = ["LoopConfig", "Envelope"]


@dataclass(frozen=True)
class Envelope:
    """The actuator's hard bounds, which the C loop applies to every setpoint and every
    output whatever their source (pz_envelope): setpoint range (m) and speed (m/s), output
    range (V) and slew (V/s).  A value outside a range only moves back towards it, at the
    rate limit; a client may tighten the controller's limits inside these, never widen them.
    The defaults are the configuration's [limits] defaults (its schema takes the voltage
    ones from here, the position ones from trajectory.Limits, as this does)."""

    x_min: float = Limits.x_min     # m
    x_max: float = Limits.x_max     # m
    v_max: float = Limits.v_max     # m/s
    u_min: float = 0.0              # V
    u_max: float = 150.0            # V
    slew: float = 1e4               # V/s

    def widened(self, u_min: float, u_max: float, slew: float) -> str | None:
        """What in output limits (V, V, V/s) asked of a controller would widen these (a
        message naming it), or None."""
        # .10g: a value just beyond a limit does not print as the limit itself
        if u_min < self.u_min:
            return f"u_min {u_min:.10g} V is below the configured limit of {self.u_min:.10g} V"
        if u_max > self.u_max:
            return f"u_max {u_max:.10g} V is above the configured limit of {self.u_max:.10g} V"
        if slew > self.slew:
            return f"slew {slew:.10g} V/s is above the configured limit of {self.slew:.10g} V/s"
        return None


@dataclass(frozen=True)
class LoopConfig:
    """The loop's settings.  These defaults are the configuration's too (its schema takes them
    from here), so they are written once."""

    rate: float = 1000.0            # Hz
    overrun_limit: int = 50         # consecutive late ticks that fault
    sensor_min: float = -5e-6       # plausible sensor range, m (readings outside it fault)
    sensor_max: float = 45e-6       # m
    safe_u: float = 0.0             # V
    ramp_rate: float = 300.0        # V/s towards the safe voltage
    ring_seconds: float = 10.0      # telemetry ring length, s
    rt_priority: int = 0            # SCHED_FIFO priority, 0 = do not ask
    rt_mlock: bool = False
    rt_cpu: int = -1
    spin: float = 0.0               # busy-wait before each deadline, s (0 = sleep to it)
    keep_awake: bool = False        # keep rt_cpu from going idle (piezod.core.awake)
    measured_age: bool = False      # each sample's age (backend sample times) is the
                                    # controller's sensor delay for its tick
    # the oscillation guard (pz_osc_step, csrc/piezod_core.h): the output and the error above
    # 5 Hz, as RMS over 0.2 s, both over their limits (the error also over twice the
    # setpoint's own) for osc_time; or osc_swings rail-to-rail swings, each within 0.5 s.
    # 0 turns a test off
    osc_u_rms: float = 10.0         # V
    osc_e_rms: float = 0.1e-6       # m
    osc_time: float = 0.2           # s
    osc_swings: int = 4
    # on target (status, telemetry flag 16): holding, |e| within the tolerance for the
    # settle time; a move or trajectory may bring its own
    on_target_tolerance: float = 20e-9   # m
    on_target_settle: float = 0.01       # s
    envelope: Envelope = field(default_factory=Envelope)   # hard bounds (m, m/s, V, V/s)
