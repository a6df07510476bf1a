"""Work done away from the real-time loop: simulation, experiments, identification, plots,
and the pure-Python reference model (pyref)."""
