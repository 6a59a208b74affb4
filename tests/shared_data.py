"""Where the tests find ``../shared`` (DeepMimic's character, controller and motion files, TensorFlow's digest of
the checkpoints), and the marks that skip a test, with the reason, in a clone that has no ``../shared`` beside
it. CI has it and runs them all."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
DEEPMIMIC = SHARED / "deepmimic"
REFERENCE = SHARED / "reference"

requires_deepmimic = pytest.mark.skipif(
    not DEEPMIMIC.is_dir(), reason=f"needs DeepMimic's data files in {DEEPMIMIC} (absent in this clone)")
requires_reference = pytest.mark.skipif(
    not REFERENCE.is_dir(), reason=f"needs the reference digests in {REFERENCE} (absent in this clone)")
