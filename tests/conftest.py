"""Shared fixtures: the compiled humanoid3d and its layout."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import pytest  # noqa: E402

from mjhumanoid.physics import Physics  # noqa: E402


@pytest.fixture(scope="session")
def physics() -> Physics:
    return Physics.from_scene()


@pytest.fixture(scope="session")
def layout(physics):
    return physics.layout
