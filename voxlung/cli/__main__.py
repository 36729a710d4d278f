"""``python -m voxlung.cli``: the same as the ``voxlung`` command."""

import sys

from voxlung.cli import main

sys.exit(main())
