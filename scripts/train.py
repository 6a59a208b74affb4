"""Train the trajectory CVAE (``python -m svae_torchrl.training``; ``--help`` lists every config field).

    python scripts/train.py --objective nonvariational_mi --steps 300 --out_dir runs/nvmi [--resume]
    python scripts/train.py --config runs/nvmi/config.json --steps 600 --resume
"""

import sys

from svae_torchrl.training import main

if __name__ == "__main__":
    main(sys.argv[1:])
