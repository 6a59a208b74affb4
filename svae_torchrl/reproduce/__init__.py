"""The whole reproduction as stages (demonstrations, training runs, figure, videos, report) under one folder.

``reproduce(preset, out)`` runs them; ``svae-reproduce`` (:mod:`svae_torchrl.reproduce.cli`) is its command line.
"""

from svae_torchrl.reproduce.pipeline import reproduce

__all__ = ["reproduce"]
