"""The shipped expert weights: which skills have one, loading them, and installing a new one.

``finetuned/<skill>.pt`` is an actor state dict trained in mjhumanoid (``svae-finetune``), ``finetuned/<skill>.json``
its card (how it was made, its held-out evaluation, ``weights_sha256``). Weights added there are picked up without
code changes. Listing is torch-free (:mod:`mjhumanoid.suite` needs it); :func:`load_finetuned` imports torch.

>>> "walk" in finetuned_skills()
True
>>> load_finetuned("walk").hidden0.in_features
197
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from mjhumanoid.experts.deepmimic_files import SKILLS, skill_checkpoint

if TYPE_CHECKING:
    from mjhumanoid.experts.deepmimic_policy import DeepMimicPolicy

__all__ = ["FINETUNED_DIR", "SKILLS", "finetuned_skills", "install", "load_finetuned", "skill_checkpoint"]

#: The fine-tuned actors shipped with the package (``<skill>.pt`` and its ``<skill>.json`` card).
FINETUNED_DIR = Path(__file__).resolve().parent / "finetuned"


def finetuned_skills() -> tuple[str, ...]:
    """Skills with a policy trained in mjhumanoid shipped in :data:`FINETUNED_DIR` (weights ``.pt`` and card
    ``.json``), read at call time."""
    return tuple(sorted(p.stem for p in FINETUNED_DIR.glob("*.pt") if p.with_suffix(".json").is_file()))


def load_finetuned(skill: str, path: str | os.PathLike[str] | None = None) -> DeepMimicPolicy:
    """A skill's policy trained by PPO in mjhumanoid (fine-tuned from DeepMimic's actor, or a
    :class:`~mjhumanoid.experts.residual_policy.ResidualPolicy` where the state dict holds a feedforward table):
    the state dict at ``path`` (default: the shipped ``FINETUNED_DIR/<skill>.pt``; a run's ``checkpoint.pt``
    gives its last actor, to evaluate a run still training), loaded with ``weights_only``.

    Every file is refused (``ValueError`` naming it) unless it is an actor's state dict with plausible entries
    (:func:`~mjhumanoid.experts.deepmimic_policy.check_plausible`); the shipped file must also hold the weights
    its card's ``weights_sha256`` records, so that weights altered after they were evaluated never act."""
    import torch
    from torch import Tensor

    from mjhumanoid.experts.deepmimic_policy import DeepMimicPolicy, check_plausible
    from mjhumanoid.experts.residual_policy import ResidualPolicy

    shipped = FINETUNED_DIR / f"{skill}.pt"
    path = Path(path) if path is not None else shipped
    if not path.is_file():
        shipped_skills = ", ".join(finetuned_skills()) or "none"
        raise FileNotFoundError(f"no fine-tuned weights at {path}; fine-tuned skills: {shipped_skills} "
                                "(svae-finetune makes them)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as error:
        raise ValueError(f"{path} cannot be read as a torch state dict: {error}") from None
    if isinstance(state, Mapping) and "iteration" in state and "policy" in state:  # a run's checkpoint.pt
        state = state["policy"]
    if not isinstance(state, Mapping) or not all(isinstance(v, Tensor) for v in state.values()):
        raise ValueError(f"{path} is not a state dict of tensors")
    missing = [k for k in ("hidden0.weight", "hidden1.weight", "output.weight") if k not in state]
    if missing:
        raise ValueError(f"{path} is not a DeepMimic actor's state dict: no {', '.join(missing)}")
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"{path}: fine-tuned weights {bad} hold NaN or inf; rerun svae-finetune")
    try:
        check_plausible(state)
        weights = [state[f"{k}.weight"] for k in ("hidden0", "hidden1", "output")]
        if any(w.ndim != 2 for w in weights) or ("feedforward" in state and state["feedforward"].ndim != 2):
            raise ValueError("its layer weights and feedforward table must be matrices")
        (h0, size_in), (h1, _), (size_out, _) = (w.shape for w in weights)
        if "feedforward" in state:
            policy = ResidualPolicy(size_in, size_out, (h0, h1), samples=state["feedforward"].shape[0] - 1)
        else:
            policy = DeepMimicPolicy(size_in, size_out, (h0, h1))
        policy.load_state_dict(state)
    except (ValueError, RuntimeError) as error:  # RuntimeError: load_state_dict's missing, extra or reshaped keys
        reason = " ".join(str(error).split())  # load_state_dict's is several lines
        raise ValueError(f"{path} is not a plausible DeepMimic actor: {reason}") from None
    if path == shipped or path.resolve() == shipped.resolve():
        _check_card_digest(skill, path, policy.weights_sha256())
    return policy


def _check_card_digest(skill: str, path: Path, digest: str) -> None:
    """Refuse the shipped weights at ``path`` unless their digest is the ``weights_sha256`` that
    ``FINETUNED_DIR/<skill>.json`` records (a card without one, as a hand-dropped candidate's, checks nothing)."""
    card_path = FINETUNED_DIR / f"{skill}.json"
    if not card_path.is_file():
        return
    try:
        card = json.loads(card_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{card_path}, the card of {path}, cannot be read: {error}") from None
    recorded = card.get("weights_sha256") if isinstance(card, dict) else None
    if recorded is not None and recorded != digest:
        raise ValueError(f"{path} does not hold the weights its card {card_path} records (weights_sha256 "
                         f"{digest}, the card's {recorded}): altered or replaced since it was shipped; reinstall "
                         "it with svae-finetune --install_from RUN")


def install(run_dir: Path, held_out: Mapping[str, object], weights_sha256: str) -> Path:
    """Ship a finished fine-tuning run: copy ``run_dir/best.pt`` to ``FINETUNED_DIR/<skill>.pt`` and its card, with
    the actor's held-out evaluation and weights digest, to ``<skill>.json``; returns the weights' new path."""
    card = json.loads((run_dir / "card.json").read_text())
    skill = card["skill"]
    card["weights_sha256"] = weights_sha256  # what a dataset card collected with it records
    card["held_out"] = dict(held_out)
    FINETUNED_DIR.mkdir(exist_ok=True)
    target = FINETUNED_DIR / f"{skill}.pt"
    shutil.copyfile(run_dir / "best.pt", target)
    (FINETUNED_DIR / f"{skill}.json").write_text(json.dumps(card, indent=1) + "\n")
    return target
