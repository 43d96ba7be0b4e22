"""``python -m emulator CONFIG [--endpoint E] [--clock lockstep|realtime]``: the emulator
process (:mod:`emulator.server`), the same as ``rtloop emulator``."""

import sys

from emulator.server import main

sys.exit(main())
