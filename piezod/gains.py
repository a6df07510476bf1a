"""Default controller gains, in piezod's rate-independent units (docs/controller.md).

Tuned on the pk4fyc2 pair with 2 nm RMS sensor noise so that one set serves 1-10 kHz.
Where they depart from the paper's Table 2, docs/controller.md says why.
"""

from __future__ import annotations

from piezod.params import ControllerParams

__all__ = ["DEFAULT_GAINS", "LINK_GAINS", "default_gains"]

DEFAULT_GAINS: dict[str, ControllerParams] = {
    "open": ControllerParams(kind="open", filter_hz=50.0),
    # Table 2's Kp = 1 with 1 V of sensor = 3.85 um and 1 V of command = 15 V of drive;
    # Ki as a corner of 50 1/s (the paper counts Ki per sample at an unstated rate)
    "pi": ControllerParams(kind="pi", kp=3.9e6, ki=1.95e8, filter_hz=50.0),
    # lambda and eta as in Table 2; delta = 1 mm/s keeps sat(s/delta) linear (see docs)
    "smcpe": ControllerParams(kind="smcpe", lambda1=1000.0, eta=25.0, delta=1.0e-3,
                              filter_hz=50.0),
    # lambda1, lambda2 as in Table 2; eta 0.5 -> 5 V and delta 18 -> 60 um/s; reach 150 1/s
    # beyond the boundary layer, so that large errors do not wait on eta (see docs, "Steps")
    "smcpe-pid": ControllerParams(kind="smcpe-pid", lambda1=450.0, lambda2=300.0, eta=5.0,
                                  delta=60e-6, reach=150.0, filter_hz=50.0),
}


# The loop over the APT links (about 3.8 ms of delay in all, measured at 390-663 Hz: 1.0-1.6
# ticks of sample age and 0.5-0.8 of actuator delay; with the predictor): for margin, lambda1
# 300 1/s against 450.  Chosen on a grid (filter 40-70 Hz, lambda1 200-600, lambda2 150-600,
# eta 3-8) at 558 Hz over 1.47 + 0.68 ticks, for the lowest nominal sine and ramp errors among
# the sets whose true sine IAE stays under 4e-7 m s with the plant's k x 2, x 0.5, b x 0.7 or
# gain x 1.3; `piezod robustness` prints their table and margins (docs/controller.md).
LINK_GAINS: dict[str, ControllerParams] = {
    "smcpe-pid": DEFAULT_GAINS["smcpe-pid"].with_(lambda1=300.0, lambda2=600.0, eta=5.0,
                                                  filter_hz=50.0),
}


def default_gains(kind: str, link: bool = False) -> ControllerParams:
    """The default ControllerParams of a controller kind (open, pi, smcpe, smcpe-pid); with
    link, those for a loop closed over the APT links where the kind has its own."""
    if kind not in DEFAULT_GAINS:
        raise ValueError(f"unknown controller {kind!r} (known: {', '.join(DEFAULT_GAINS)})")
    return LINK_GAINS.get(kind, DEFAULT_GAINS[kind]) if link else DEFAULT_GAINS[kind]
