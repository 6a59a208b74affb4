"""How a trained state decoder generates on demonstrations it did not train on: teacher-forced vs free-running.

For each checkpoint, on non-overlapping ``--window``-step windows of the complex skill's episodes in ``--data``
(collect them with another seed than the training data, so no window was trained on), prints the normalised
MSE (each state entry's squared error over its variance across those windows' states; phase difference
wrapped) of

- ``teacher-forced``: the one-step predicted means given the demonstration's own prefix;
- ``free own z``: the decoder's mean rollout from the window's first state under that window's posterior
  mean, at steps 1, 4, 8 (those inside the window) and over the whole window; ``free zero z`` (z = 0) and
  ``free other z`` (another window's posterior mean) beside it: how much z matters;
- the trivial baselines over the same windows: holding the first state, predicting the states' mean;
- the largest deviation of a generated link quaternion's norm from 1 (0 when rollouts keep states valid).

    python tools/decoder_z_probe.py --data demos_heldout runs/a/checkpoint.pt runs/b/checkpoint.pt
"""

from __future__ import annotations

import argparse

import torch

from svae_torchrl import keys
from svae_torchrl.arg_types import positive_int
from svae_torchrl.cvae.modules import DiagGaussianMixture, StateLayout
from svae_torchrl.cvae.training import load_trained
from svae_torchrl.rl.data import DemoWindows

HORIZONS = (1, 4, 8)


def heldout_windows(root: str, skill: str, window: int) -> dict[str, torch.Tensor]:
    """States [N, window + 1, D] and actions of every non-overlapping window of every episode of ``skill``."""
    episodes = DemoWindows(root, skill, window).episodes()
    states, actions = [], []
    for episode in episodes:
        s = torch.cat([episode[keys.STATE], episode[keys.NEXT_STATE][-1:]])
        for start in range(0, episode.batch_size[0] - window + 1, window):
            states.append(s[start: start + window + 1])
            actions.append(episode[keys.ACTION][start: start + window])
    if not states:
        raise ValueError(f"{root}: no {skill} episode has {window} steps")
    return {"states": torch.stack(states), "actions": torch.stack(actions)}


@torch.no_grad()
def probe(checkpoint: str, windows: dict[str, torch.Tensor], layout: StateLayout) -> dict[str, float]:
    """Every measure of the module docstring for one checkpoint on the held-out windows."""
    states = windows["states"]
    loss, _ = load_trained(checkpoint, states.shape[-1], windows["actions"].shape[-1])
    decoder, encoder = loss.state_decoder_network.module, loss.encoder_network.module
    steps = states.shape[1] - 1
    variance = states.reshape(-1, states.shape[-1]).var(0, correction=0).clamp_min(0.05 ** 2)

    def nmse(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return layout.difference(prediction, target).pow(2) / variance  # [..., D]

    own = encoder.encode(states[:, :steps])[0]
    target = states[:, 1:]
    loc, scale, logits = decoder(states[:, :steps], own)
    out = {"teacher-forced": float(nmse(DiagGaussianMixture(loc, scale, logits).mean, target).mean())}
    for name, z in (("own z", own), ("zero z", torch.zeros_like(own)), ("other z", own.roll(1, 0))):
        generated = decoder.rollout(states[:, 0], z, steps)[:, 1:]
        errors = nmse(generated, target).mean(-1)  # [N, T]
        for h in (h for h in HORIZONS if h < steps):
            out[f"free {name} @{h}"] = float(errors[:, h - 1].mean())
        out[f"free {name} @{steps}"] = float(errors.mean())
        if name == "own z":
            norms = generated[..., layout.quaternion_index].norm(dim=-1)
            out["max |quat norm - 1|"] = float((norms - 1).abs().max())
    out["hold first state"] = float(nmse(states[:, :1].expand_as(target), target).mean())
    out["dataset mean"] = float(nmse(states.reshape(-1, states.shape[-1]).mean(0).expand_as(target), target).mean())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--data", required=True, help="held-out demonstrations (svae-collect)")
    parser.add_argument("--skill", default="spinkick")
    parser.add_argument("--window", type=positive_int, default=16,
                        help="generated steps per window (the encoded window)")
    args = parser.parse_args()
    windows = heldout_windows(args.data, args.skill, args.window)
    print(f"{args.skill}: {len(windows['states'])} held-out windows of {args.window} steps from {args.data}")
    results = {c: probe(c, windows, StateLayout.deepmimic()) for c in args.checkpoints}
    names = list(next(iter(results.values())))
    print(f"{'normalised MSE':>22} " + " ".join(f"{c[-40:]:>40}" for c in args.checkpoints))
    for name in names:
        print(f"{name:>22} " + " ".join(f"{results[c][name]:>40.4f}" for c in args.checkpoints))


if __name__ == "__main__":
    main()
