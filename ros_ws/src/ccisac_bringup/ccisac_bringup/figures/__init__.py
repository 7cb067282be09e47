"""Figures of the physics (matplotlib): one dwell (ccisac-echo-plots), coherence time (ccisac-coherence, Fig. 4)."""
