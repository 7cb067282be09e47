"""The closed loop offline: the cores of the graph driven frame by frame without DDS (docs/graph.md)."""
