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


@pytest.fixture
def local_ray(monkeypatch):
    """A short temporary folder a local Ray started in the test writes its session files under (``RAY_TMPDIR``;
    Ray's socket paths must stay < 108 characters). Afterwards: no process of that Ray may be left (waiting a
    bounded time for them to exit), and the folder is removed. (Its token is in the environment,
    :func:`~svae_torchrl.rl.ray_backend.ray_init_config`: nothing is written to ``~/.ray``, which other users of
    the machine's Rays share.)"""
    import shutil
    import tempfile
    import time
    from pathlib import Path

    folder = Path(tempfile.mkdtemp(prefix="ray_", dir="/tmp"))
    monkeypatch.setenv("RAY_TMPDIR", str(folder))
    monkeypatch.setenv("RAY_gcs_server_port_wait_time_s", "120")  # Ray's 30 s runs out on a loaded machine
    try:
        yield folder
        deadline = time.monotonic() + 30.0
        while (left := _processes_mentioning(str(folder))) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not left, f"Ray processes left running: {left}"
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _processes_mentioning(text: str) -> list[str]:
    """Command lines of the running processes that contain ``text`` (from /proc)."""
    from pathlib import Path

    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # exited meanwhile
        if text in args:
            found.append(f"{cmdline.parent.name}: {args[:120]}")
    return found
