"""Train the trajectory CVAE (``svae_torchrl.training``; ``--help`` lists every config field).

    python scripts/train.py --objective nonvariational_mi --steps 300 --out_dir runs/nvmi [--resume]
"""

import sys

from svae_torchrl.training import main

if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except ValueError as err:
        sys.exit(f"train.py: {err}")
