"""``python -m rtloop``: the ``rtloop`` command."""

import sys

from rtloop.tools.cli import main

sys.exit(main())
