"""``python -m voronav``: the ``voronav`` command (how the orchestrator starts its children)."""

import sys

from voronav.tools.cli import main

sys.exit(main())
