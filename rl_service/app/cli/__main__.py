"""``python -m rl_service.app.cli ARGS``: the ``navrl`` console script without its entry point."""

import sys

from rl_service.app.cli.main import main

sys.exit(main())
