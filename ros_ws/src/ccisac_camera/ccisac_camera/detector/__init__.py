"""The UAV detector of Task A (paper eq. (9)): a compact two-stage single-class CNN trained from scratch."""
