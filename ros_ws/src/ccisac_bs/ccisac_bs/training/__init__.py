"""Training of the learning modules: data sets from MCAP logs or the simulator, ``ccisac-train``."""
