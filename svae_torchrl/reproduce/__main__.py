"""``python -m svae_torchrl.reproduce``: the same as ``svae-reproduce``."""

import sys

from svae_torchrl.reproduce.cli import main

sys.exit(main())
