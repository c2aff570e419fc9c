"""``python -m timelapse_velocity ...``: the same as the ``timelapse-velocity`` command."""

import sys

from .cli import main

sys.exit(main())
