"""A plain (non-editable) install works outside the checkout: package data, ``python -m`` stages, no repo paths."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_NOT_SOURCES = shutil.ignore_patterns(".git", ".venv", "build", "runs", "out", "*.egg-info", "__pycache__",
                                      ".pytest_cache", ".hypothesis", ".ruff_cache")

CHECK = """
import json, sys
from pathlib import Path
import numpy as np
import mjhumanoid, svae_torchrl
from mjhumanoid.catalogue import load_catalogue
from svae_torchrl.reproduce.presets import PRESETS
from svae_torchrl.reproduce.demos import collect
from svae_torchrl.reproduce.pipeline import child_env
site = Path(sys.argv[1])
env = mjhumanoid.load("jump", task_kwargs={"random": 0}, environment_kwargs={"time_limit": 0.2})
step = env.reset()
while not step.last():
    step = env.step(np.zeros(36))
collected = collect(Path("demos"), PRESETS["smoke"], child_env())
print(json.dumps({"mjhumanoid": mjhumanoid.__file__, "svae_torchrl": svae_torchrl.__file__,
                  "site": str(site), "skills": sorted(load_catalogue()), "collected": collected,
                  "steps": int(env._step_count)}))
"""


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The package installed with pip, not editable, from a copy of the checkout's sources."""
    work = tmp_path_factory.mktemp("install")
    shutil.copytree(ROOT, work / "src", ignore=_NOT_SOURCES, symlinks=True)
    target = work / "site"
    run = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                          "--target", str(target), str(work / "src")], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    shutil.rmtree(work / "src")  # nothing of the checkout is left to lean on
    return target


def test_installed_package_carries_its_data_files(site):
    for data in ("mjhumanoid/motions/catalogue.json", "mjhumanoid/assets/humanoid3d.xml",
                 "mjhumanoid/assets/scene.xml", "mjhumanoid/experts/finetuned/walk.pt"):
        path = site / data
        assert path.is_file() and not path.is_symlink(), data


@pytest.mark.slow
def test_installed_package_loads_a_task_and_collects_the_smoke_demos_outside_the_checkout(site, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), MUJOCO_GL="osmesa")
    run = subprocess.run([sys.executable, "-c", CHECK, str(site)], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert Path(report["mjhumanoid"]).is_relative_to(site) and Path(report["svae_torchrl"]).is_relative_to(site)
    assert {"spinkick", "backflip", "kick", "jump"} <= set(report["skills"])
    assert report["steps"] == 6  # 0.2 s at 30 Hz
    card = json.loads((tmp_path / "demos" / "card.json").read_text())
    assert set(report["collected"]) == set(card["skills"]) and "backflip" in card["skills"]


CONSOLE_SCRIPTS = ("mjhumanoid-render", "mjhumanoid-viewer", "mjhumanoid-evaluate", "svae-collect", "svae-finetune",
                   "svae-train", "svae-closed-loop", "svae-reproduce")


@pytest.mark.parametrize("name", CONSOLE_SCRIPTS)
@pytest.mark.slow
def test_installed_console_scripts_answer_help_outside_the_checkout(site, tmp_path, name):
    script = site / "bin" / name
    assert script.is_file(), f"{name} was not installed"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), MUJOCO_GL="osmesa")
    run = subprocess.run([sys.executable, str(script), "--help"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0 and "usage:" in run.stdout, run.stderr[-2000:]
