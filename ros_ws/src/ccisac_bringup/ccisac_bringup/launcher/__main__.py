"""``python -m ccisac_bringup.launcher``: the same as ``ccisac-launch``."""

from .cli import main

raise SystemExit(main())
