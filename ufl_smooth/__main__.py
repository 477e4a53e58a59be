"""``python -m ufl_smooth``: the ``ufl-smooth`` command."""

import sys

from ufl_smooth.cli import main

if __name__ == "__main__":
    sys.exit(main())
