"""dm_control's ``visualize_reward`` for the humanoid: its geoms blend from their colour to a highlight as the
reward rises from 0 to 1 (the suite's own tasks tint named materials; this character colours its geoms)."""

from __future__ import annotations

import numpy as np

__all__ = ["HIGHLIGHT", "colour_by_reward"]

HIGHLIGHT = np.array([0.95, 0.55, 0.15, 1.0])  # RGBA at reward 1


def colour_by_reward(physics, reward: float) -> None:
    """Tint every geom of the character (not the floor) by ``reward`` in [0, 1] (clipped), in place in the
    physics' model; the first call remembers the model's own colours as those of reward 0."""
    model = physics.model
    default = getattr(physics, "_reward_colour_default", None)
    if default is None:
        body = np.asarray(model.geom_bodyid)
        default = physics._reward_colour_default = (np.flatnonzero(body != 0), np.array(model.geom_rgba))
    geoms, rgba = default
    weight = float(np.clip(reward, 0.0, 1.0))
    model.geom_rgba[geoms] = (1.0 - weight) * rgba[geoms] + weight * HIGHLIGHT
