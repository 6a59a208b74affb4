"""Cached (incremental) vs naive WaveNet generation, same process: a 40-step rollout of the default model
(the training defaults of svae_torchrl/cvae/config.py: latent size and WaveNet sizes; 197-D states are projected onto
valid DeepMimic states at every step, as in training and evaluation).

The naive rollout re-runs the whole stack over the growing prefix at every step (O(T^2) work); the cached
one feeds one state per step through the per-layer queues (O(T)). Both start from the same first state and
latent, in inference mode; the script checks that they generate the same trajectory, then times them in
alternation (so a load change on a shared machine hits both alike) and prints the median wall time of each
over the repeats and the speed-up, per batch size.

    python benchmarks/wavenet_generation.py --steps 40 --batch 1 32 64 --repeats 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import torch

from mjhumanoid.physics import STATE_SIZE
from svae_torchrl.arg_types import non_negative_int, positive_int
from svae_torchrl.cvae.config import TrainConfig
from svae_torchrl.cvae.modules import ConditionalWaveNet, StateLayout


def median_seconds(fns: tuple[Callable[[], torch.Tensor], ...], repeats: int) -> list[float]:
    """Median wall time of each function, timed in turn ``repeats`` times after one warm-up call each."""
    times: list[list[float]] = [[] for _ in fns]
    for fn in fns:
        fn()
    for _ in range(repeats):
        for fn, record in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [statistics.median(record) for record in times]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=positive_int, default=40, help="generated states per rollout")
    parser.add_argument("--batch", type=positive_int, nargs="+", default=[1, 32, 64], help="rollouts run together")
    parser.add_argument("--repeats", type=positive_int, default=10,
                        help="timed runs per measurement (median reported)")
    parser.add_argument("--state_dim", type=positive_int, default=STATE_SIZE, help="DeepMimic's state width")
    parser.add_argument("--latent_dim", type=positive_int, default=TrainConfig().latent_dim, help="width of z")
    parser.add_argument("--threads", type=non_negative_int, default=0,
                        help="torch intra-op threads (0: torch's default)")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    torch.manual_seed(args.seed)
    config = TrainConfig().wavenet_config()
    layout = StateLayout.deepmimic() if args.state_dim == STATE_SIZE else None  # valid states, as trained
    net = ConditionalWaveNet(args.state_dim, args.latent_dim, config, layout=layout).eval()
    print(f"WaveNet {config}, receptive field {net.receptive_field}, {sum(p.numel() for p in net.parameters())} "
          f"parameters; {args.steps}-step rollouts; torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"load average (1, 5, 15 min): {os.getloadavg()}")
    print(f"{'batch':>6} {'cached ms':>10} {'naive ms':>10} {'speed-up':>9} {'max |diff|':>11}")
    with torch.inference_mode():
        for batch in args.batch:
            first, z = torch.randn(batch, args.state_dim), torch.randn(batch, args.latent_dim)
            difference = (net.rollout(first, z, args.steps) - net.rollout_naive(first, z, args.steps)).abs().max()
            cached, naive = median_seconds((lambda first=first, z=z: net.rollout(first, z, args.steps),
                                            lambda first=first, z=z: net.rollout_naive(first, z, args.steps)),
                                           args.repeats)
            print(f"{batch:>6} {1e3 * cached:>10.2f} {1e3 * naive:>10.2f} {naive / cached:>8.1f}x "
                  f"{float(difference):>11.2e}")


if __name__ == "__main__":
    main()
