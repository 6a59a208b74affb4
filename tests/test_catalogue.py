"""The motion catalogue names real clips and the paper's decompositions."""

from __future__ import annotations

import json

import pytest
import torch

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.motion import Clip
from mjhumanoid.physics import Physics


def test_catalogue_clips_load_and_decompositions_hold(layout):
    skills = load_catalogue()
    assert skills["spinkick"].subskills == ("kick", "spin", "jump")
    assert skills["backflip"].subskills and skills["backflip"].why
    for skill in skills.values():
        assert Clip.load(skill.clip, layout).cycle_time > 0


def test_bad_catalogue_fails_clearly(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"skills": {"a": {"clip": "walk", "subskills": ["b"]}}}))
    with pytest.raises(ValueError, match="unknown subskill 'b'"):
        load_catalogue(path)


def test_a_relative_motion_path_is_the_catalogue_folder_s_and_its_tracker_follows_that_file(tmp_path, monkeypatch):
    from mjhumanoid.experts.acting import batched_expert
    from mjhumanoid.motion import clip_path

    motion = json.loads(clip_path("spin").read_text())
    for frame in motion["Frames"]:
        frame[0] /= 1.25  # spin at 30 frames/s
    (tmp_path / "clips").mkdir()
    (tmp_path / "clips" / "spin_30fps.txt").write_text(json.dumps(motion))
    catalogue = tmp_path / "catalogue.json"
    entries = {"spin30": {"clip": "clips/spin_30fps.txt"}, "walk": {"clip": "walk"}}
    catalogue.write_text(json.dumps({"skills": entries}))
    monkeypatch.chdir(tmp_path / "clips")  # not where the relative path points from
    skills = load_catalogue(catalogue)
    assert skills["spin30"].clip == str(tmp_path / "clips" / "spin_30fps.txt") and skills["walk"].clip == "walk"
    monkeypatch.setattr("mjhumanoid.experts.acting.load_catalogue", lambda: skills)
    t = torch.tensor([[1.0]], dtype=torch.float64)  # clip time 1 s: frame 30 of the retimed file, 24 of spin's
    retimed, original = batched_expert("tracking", "spin30").policy(t), batched_expert("tracking", "spin").policy(t)
    layout = Physics.from_scene().layout
    cycles = [Clip.load(clip, layout).cycle_time for clip in (skills["spin30"].clip, "spin")]
    assert cycles[0] == pytest.approx(cycles[1] / 1.25)
    assert not torch.allclose(retimed, original)
