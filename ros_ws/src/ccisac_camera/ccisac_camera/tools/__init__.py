"""Command-line tools of ccisac_camera (contact sheet)."""
