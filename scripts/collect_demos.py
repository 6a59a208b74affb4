"""Collect expert demonstrations per skill (``svae_torchrl.collect``; ``--help`` lists the options).

    python scripts/collect_demos.py --out demos --skills walk jump --episodes 10 --expert tracking --root-assist
"""

from svae_torchrl.collect import main

if __name__ == "__main__":
    main()
