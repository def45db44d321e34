"""``python -m puzzles_warp.server [options]``: see :func:`puzzles_warp.server.run.main`."""

import sys

from .run import main

sys.exit(main())
