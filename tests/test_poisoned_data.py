"""Poisoned and damaged datasets are refused before anything trains on them, and nothing in them is executed.

Every attack file is built here: a pickle payload that would create a marker file, truncated and bit-flipped
tensor files, huge and non-finite values (with the checksums recomputed, as a careless editor would), wrong card
lengths, a cut card, a path-escaping manifest and a symlink.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from svae_torchrl.rl.collect import collect_skill
from svae_torchrl.rl.data import CorruptFileError, DemosExperienceReplay, DemoWindows, load_skill, read_card
from svae_torchrl.safe_files import sha256_of

ROOT = Path(__file__).resolve().parents[1]
CONFIG = {"expert": "tracking", "root_assist": False, "noise_std": 0.0, "rsi": True, "time_limit": 0.5,
          "seed": 0, "episodes": 3}


class _Payload:
    """Unpickling this creates the marker file (proof that code ran)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("clean")
    collect_skill(root, "kick", CONFIG)
    return root


@pytest.fixture
def demos(clean, tmp_path) -> Path:
    copy = tmp_path / "demos"
    shutil.copytree(clean, copy)
    return copy


def _rewrite_with_checksum(root: Path, field: str, array: np.ndarray) -> None:
    """Replace a field's file and fix its card checksum (a damaged file the checksum cannot catch)."""
    path = root / "kick" / f"{field}.memmap"
    path.write_bytes(array.tobytes())
    card = read_card(root)
    card["skills"]["kick"]["storage"]["fields"][field]["sha256"] = sha256_of(array.tobytes())
    (root / "card.json").write_text(json.dumps(card))


def _state(root: Path) -> np.ndarray:
    return np.fromfile(root / "kick" / "state.memmap", dtype=np.float32).reshape(-1, 197)


def test_a_clean_dataset_loads_as_a_torchrl_offline_dataset(demos):
    data = DemosExperienceReplay(demos, "kick", batch_size=7)
    batch = data.sample()
    assert batch.batch_size == (7,) and data.metadata["lengths"] == [15, 15, 15] and len(data) == 45
    for key in ("episode", "done", "terminated", "truncated", ("next", "state"), ("next", "done"), "state"):
        assert key in batch.keys(True), key
    assert torch.equal(batch["episode"], batch["episode_id"]) and not batch["done"].any()
    with pytest.raises(RuntimeError, match="doesn't allow writing"):
        data.extend(batch)


def test_a_pickle_payload_in_the_dataset_is_never_executed(demos, tmp_path):
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Payload(marker))
    (demos / "kick" / "prefetch.pkl").write_bytes(payload)  # where torchrl's ReplayBuffer.loads looked
    DemoWindows(demos, "kick", 4).sample(2)
    assert not marker.exists()
    (demos / "kick" / "state.memmap").write_bytes(payload)  # the payload in place of a tensor file
    with pytest.raises(CorruptFileError, match=r"state\.memmap is \d+ bytes"):
        DemoWindows(demos, "kick", 4)
    assert not marker.exists()


@pytest.mark.slow
def test_a_legacy_pickled_dataset_is_refused_without_unpickling(tmp_path):
    marker = tmp_path / "pwned"
    legacy = tmp_path / "legacy"
    (legacy / "kick").mkdir(parents=True)
    (legacy / "kick" / "prefetch.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    (legacy / "card.json").write_text(json.dumps({"skills": {"kick": {"lengths": [15], "num_steps": 15}}}))
    with pytest.raises(CorruptFileError, match="read through pickle.*Recollect"):
        DemoWindows(legacy, "kick", 4)
    out = subprocess.run([sys.executable, "-m", "svae_torchrl.cvae.training", "--data", str(legacy),
                          "--complex_skill", "kick", "--subskills", "kick", "--steps", "1",
                          "--out_dir", str(tmp_path / "run")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and "read through pickle" in out.stderr and "Traceback" not in out.stderr
    assert not marker.exists()


@pytest.mark.parametrize("keep", [0.5, 0.0])
@pytest.mark.parametrize("field", ["state", "action"])
def test_a_truncated_file_is_refused_and_not_grown_back(demos, keep, field):
    path = demos / "kick" / f"{field}.memmap"
    size = path.stat().st_size
    os.truncate(path, int(size * keep))
    with pytest.raises(CorruptFileError, match=rf"{field}\.memmap is {int(size * keep)} bytes.*truncated"):
        DemoWindows(demos, "kick", 4)
    assert path.stat().st_size == int(size * keep)


def test_a_flipped_bit_is_refused_naming_the_file(demos):
    path = demos / "kick" / "state.memmap"
    raw = bytearray(path.read_bytes())
    raw[1234] ^= 0x10
    path.write_bytes(bytes(raw))
    with pytest.raises(CorruptFileError, match=r"state\.memmap fails its SHA-256 check"):
        DemoWindows(demos, "kick", 4)


@pytest.mark.parametrize("value, message", [(3e38, "beyond the plausible"), (np.nan, "non-finite"),
                                            (np.inf, "non-finite")])
def test_absurd_values_are_refused_even_with_a_matching_checksum(demos, value, message):
    state = _state(demos).copy()
    state[7, 30] = value
    _rewrite_with_checksum(demos, "state", state)
    with pytest.raises(CorruptFileError, match=rf"state\.memmap holds .*{message}|{message}"):
        load_skill(demos, "kick")


def test_wrong_lengths_and_ids_are_refused(demos):
    card = read_card(demos)
    card["skills"]["kick"]["lengths"] = [10, 20, 15]
    (demos / "card.json").write_text(json.dumps(card))
    with pytest.raises(CorruptFileError, match="episode_id.memmap does not match the card's lengths"):
        DemoWindows(demos, "kick", 4)
    card["skills"]["kick"]["lengths"] = [15, 15, 16]
    (demos / "card.json").write_text(json.dumps(card))
    with pytest.raises(CorruptFileError, match="lengths sum to 46 steps"):
        DemoWindows(demos, "kick", 4)


def test_a_cut_card_is_a_clear_error(demos):
    path = demos / "card.json"
    path.write_text(path.read_text()[:100])
    with pytest.raises(CorruptFileError, match=r"card\.json is not valid JSON"):
        DemoWindows(demos, "kick", 4)


def test_manifests_cannot_point_outside_the_dataset(demos, tmp_path):
    outside = tmp_path / "outside.memmap"
    shutil.copy(demos / "kick" / "state.memmap", outside)
    card = read_card(demos)
    card["skills"]["kick"]["storage"]["fields"]["state"]["file"] = "../../outside.memmap"
    (demos / "card.json").write_text(json.dumps(card))
    with pytest.raises(CorruptFileError, match="only its own relative name state.memmap"):
        DemoWindows(demos, "kick", 4)
    card["skills"]["kick"]["storage"]["fields"]["state"]["file"] = "state.memmap"
    (demos / "card.json").write_text(json.dumps(card))
    (demos / "kick" / "state.memmap").unlink()
    (demos / "kick" / "state.memmap").symlink_to(outside)
    with pytest.raises(CorruptFileError, match="cannot be opened read-only as a regular file"):
        DemoWindows(demos, "kick", 4)
