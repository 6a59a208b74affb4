"""The motion catalogue names real clips and the paper's decompositions."""

from __future__ import annotations

import json

import pytest

from mjhumanoid.catalogue import load_catalogue
from mjhumanoid.motion import Clip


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
