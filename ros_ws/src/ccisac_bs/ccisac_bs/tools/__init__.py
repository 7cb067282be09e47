"""Command-line tools of the BS package (console scripts ``ccisac-*``)."""
