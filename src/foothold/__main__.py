"""``python -m foothold ...``: the same command line as the ``foothold`` script."""

import sys

from foothold.cli import main

sys.exit(main())
