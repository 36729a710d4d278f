"""``python -m voxlung.cli``: the same as the ``voxlung`` command."""

import sys

from voxlung.cli import main

if __name__ == "__main__":
    sys.exit(main())
