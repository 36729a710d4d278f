"""``python -m voxlung.cli``: the ``voxlung`` command without the console script."""

import sys

from voxlung.cli import main

sys.exit(main())
