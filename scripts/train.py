"""Train the trajectory CVAE with one of the paper's objectives (or ours); every config field is an override.

    python scripts/train.py --objective nonvariational_mi --steps 300 --out_dir runs/nvmi
    python scripts/train.py --out_dir runs/nvmi --steps 600 --resume      # continue exactly where it stopped
    python scripts/train.py --data demos/ --objective variational_mi      # recorded demonstrations (DemoWindows)

Fields, types and defaults: svae_torchrl/config.py (``--help`` lists them). Writes out_dir/checkpoint.pt and
TorchRL CSV logs under out_dir/logs/scalars/ (train/*.csv every log_interval, eval/*.csv every eval_interval).
"""

from __future__ import annotations

import dataclasses
import sys

from svae_torchrl.config import TrainConfig
from svae_torchrl.training import train


def main(argv: list[str]) -> None:
    if {"-h", "--help"} & set(argv):
        print(__doc__)
        for f in dataclasses.fields(TrainConfig):
            print(f"  --{f.name} (default {f.default!r})")
        return
    config = TrainConfig.from_args(argv)
    result = train(config)
    last = max(result.losses) if result.losses else None
    if last is not None:
        print(f"step {last}: loss {result.losses[last]:.6g}")
    for step, metrics in sorted(result.evaluations.items()):
        print(f"eval step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()))
    print(f"checkpoint: {result.checkpoint}")


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except ValueError as err:
        sys.exit(f"train.py: {err}")
