"""``python -m granjax ...``: the same as the ``granjax`` console script."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
