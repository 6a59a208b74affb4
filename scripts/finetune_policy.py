"""Train an imitation policy in mjhumanoid with TorchRL's PPO (svae_torchrl/finetune.py).

Every FinetuneConfig field is an option (or a key of ``--config FILE``, JSON or TOML).

    python scripts/finetune_policy.py --skill walk --iterations 40 --out_dir runs/finetune_walk
    python scripts/finetune_policy.py --skill kick --init_from residual:spinkick --exploration_rate 1 \
        --actor_lr 5e-5 --iterations 1500 --out_dir runs/kick      # a clip DeepMimic ships no policy for
    python scripts/finetune_policy.py ... --root_assist 1 --root_assist_iterations 400   # an assist curriculum
    python scripts/finetune_policy.py --skill roll ... --min_reward 0.1   # episodes end where tracking is lost
    python scripts/finetune_policy.py --skill backflip ... --start_band 0.33,0.39,0.9 --select_from 150
                                               # train on a hard band; select only from iteration 150 on
    python scripts/finetune_policy.py ... --resume true            # continue from out_dir/checkpoint.pt
    python scripts/finetune_policy.py ... --backend ray [--ray_address HEAD:6379]   # the workers as Ray actors
    python scripts/finetune_policy.py --skill walk --out_dir runs/finetune_walk --install   # ship the best actor
    python scripts/finetune_policy.py --install-from runs/finetune_walk                     # ship a finished run's

Writes out_dir/best.pt (the best actor's state dict), log.csv (per iteration: batch reward, falls, losses,
evaluations) and card.json. ``--install`` copies best.pt and card.json to mjhumanoid/experts/finetuned/<skill>.*,
where ``DeepMimicPolicy.from_finetuned(skill)`` loads them; it refuses when the run kept the actor it started
from (nothing beat it; with ``--select_from`` the run's own best from that iteration on is kept instead).
``--install-from DIR`` does the same for a run already finished in DIR, without training.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from mjhumanoid.experts import FINETUNED_DIR
from mjhumanoid.experts.evaluate import evaluate_expert, fall_lines, markdown_table
from svae_torchrl.config_cli import ConfigParser
from svae_torchrl.finetune import FinetuneConfig, finetune


def parse_args(argv: list[str]) -> tuple[FinetuneConfig, bool, Path | None]:
    parser = ConfigParser(FinetuneConfig, description=__doc__.splitlines()[0])
    parser.add_argument("--install", action="store_true", help="ship the best actor in mjhumanoid/experts/finetuned")
    parser.add_argument("--install-from", type=Path, default=None, help="ship the best actor of a finished run")
    config, extra = parser.parse_or_exit(argv)
    return config, extra.install, extra.install_from


def install_run(run_dir: Path) -> None:
    """Copy a finished run's best actor to mjhumanoid/experts/finetuned/<skill>.pt and its card, with the actor's
    held-out evaluation (:mod:`mjhumanoid.experts.evaluate`: 20 starts never used for selection), to <skill>.json."""
    card = json.loads((run_dir / "card.json").read_text())
    if card["best_iteration"] == 0:
        sys.exit(f"finetune_policy.py: no iteration of {run_dir} beat the pre-trained actor; nothing installed")
    skill = card["skill"]
    held_out = evaluate_expert(skill, "deepmimic_finetuned", weights=run_dir / "best.pt", progress=True)
    card["weights_sha256"] = held_out.weights_sha256  # what a dataset card collected with it records
    card["held_out"] = {"command": f"python -m mjhumanoid.experts.evaluate --skill {skill} --expert "
                                   "deepmimic_finetuned", **held_out.summary()}
    print(markdown_table([held_out]))
    for line in fall_lines([held_out]):
        print(line)
    FINETUNED_DIR.mkdir(exist_ok=True)
    shutil.copyfile(run_dir / "best.pt", FINETUNED_DIR / f"{skill}.pt")
    (FINETUNED_DIR / f"{skill}.json").write_text(json.dumps(card, indent=1) + "\n")
    print(f"installed {FINETUNED_DIR / skill}.pt (iteration {card['best_iteration']} of {run_dir})")


def main(argv: list[str]) -> None:
    config, install, install_from = parse_args(argv)
    if install_from is not None:
        install_run(install_from)
        return
    result = finetune(config)
    for iteration, e in sorted(result.evaluations.items()):
        print(f"iteration {iteration:4d}: score {e['score']:.4f}  phase-0 reward {e['phase0_reward']:.4f} "
              f"(up {e['phase0_up']:.2f} s)  shortest run {e['min_up']:.2f} s")
    print(f"best: iteration {result.best_iteration} -> {result.best_weights}")
    if install:
        install_run(Path(config.out_dir))


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except ValueError as err:
        sys.exit(f"finetune_policy.py: {err}")
