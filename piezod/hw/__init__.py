"""The hardware a loop runs against, behind one interface (piezod.hw.base): the simulated
plant (piezod.hw.sim) and the Thorlabs KPZ101 + KSG101 over APT (piezod.hw.apt)."""
