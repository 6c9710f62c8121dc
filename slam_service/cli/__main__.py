"""``python -m slam_service.cli``: the same command as the ``slam-service`` script."""

import sys

from slam_service.cli import main

sys.exit(main())
