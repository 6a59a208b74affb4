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


@pytest.fixture(scope="session")
def ray_auth_token():
    """One token for every local Ray of the session (``RAY_AUTH_TOKEN``), so that none writes ``~/.ray/auth_token``:
    Ray's driver caches the first token it loads, and a later Ray of the same process whose file was removed
    could not start."""
    import secrets

    before = os.environ.get("RAY_AUTH_TOKEN")
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)
    yield
    if before is None:
        del os.environ["RAY_AUTH_TOKEN"]
    else:
        os.environ["RAY_AUTH_TOKEN"] = before


@pytest.fixture
def local_ray(monkeypatch, ray_auth_token):
    """A short temporary folder a local Ray started in the test writes its session files under (``RAY_TMPDIR``;
    Ray's socket paths must stay < 108 characters). Afterwards: no process of that Ray may be left (waiting a
    bounded time for them to exit), and its files, and ``~/.ray`` if the test made it, are removed."""
    import shutil
    import tempfile
    import time
    from pathlib import Path

    home_ray = Path.home() / ".ray"
    had_home_ray = home_ray.exists()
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
        if not had_home_ray:
            shutil.rmtree(home_ray, ignore_errors=True)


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
