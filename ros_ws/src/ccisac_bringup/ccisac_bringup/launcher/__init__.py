"""ccisac-launch: the graph spec, the --fault flags, process supervision and the progress view."""
