"""Poisoned and damaged datasets are refused before anything trains on them, and nothing in them is executed.

Every attack file is built here: a pickle payload that would create a marker file, truncated and bit-flipped
tensor files, huge and non-finite values (with the checksums recomputed, as a careless editor would), wrong card
lengths, a cut card, a path-escaping manifest and a symlink.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from svae_torchrl import safe_files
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


@pytest.fixture
def no_hang():
    """Fail (instead of hanging the suite) if the test body blocks for more than 10 s: SIGALRM interrupts it."""
    def expire(signum, frame):
        raise TimeoutError("blocked for more than 10 s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def _card(root: Path) -> dict:
    return json.loads((root / "card.json").read_text())


def _write_card(root: Path, card: dict) -> None:
    (root / "card.json").write_text(json.dumps(card))


@pytest.mark.parametrize("name", ["kick/state.memmap", "kick/next/done.memmap", "card.json"])
def test_a_file_replaced_by_a_fifo_is_refused_at_once_naming_it(demos, no_hang, name):
    path = demos / name
    path.unlink()
    os.mkfifo(path)
    with pytest.raises(CorruptFileError, match=rf"{re.escape(str(path))} .*it is a FIFO"):
        load_skill(demos, "kick")


def test_a_card_that_is_a_directory_is_refused_saying_so(demos):
    (demos / "card.json").unlink()
    (demos / "card.json").mkdir()
    with pytest.raises(CorruptFileError, match=r"card\.json .*it is a directory"):
        load_skill(demos, "kick")


def test_a_sparse_file_whose_size_disagrees_with_the_card_is_refused_without_reading_it(demos):
    path = demos / "kick" / "state.memmap"
    os.truncate(path, 1_500_000_000)  # 1.5 GB, no block on disk
    assert path.stat().st_blocks * 512 < 1_000_000
    tracemalloc.start()
    try:
        with pytest.raises(CorruptFileError, match=r"state\.memmap is 1500000000 bytes.*truncated or was replaced"):
            load_skill(demos, "kick")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50_000_000


def test_a_sparse_file_matching_its_card_is_hashed_streaming_and_refused_before_it_is_allocated(demos):
    rows = 100_000  # 78.8 MB of holes declared as the state, lengths, ids and every entry made to agree
    card = _card(demos)
    entry = card["skills"]["kick"]
    entry["lengths"], entry["num_steps"], entry["storage"]["num_rows"] = [rows], rows, rows
    for spec in entry["storage"]["fields"].values():
        spec["shape"][0] = rows
        spec["bytes"] = math.prod(spec["shape"]) * np.dtype(spec["dtype"]).itemsize
        os.truncate(demos / "kick" / spec["file"], spec["bytes"])
    _write_card(demos, card)
    tracemalloc.start()
    try:
        with pytest.raises(CorruptFileError, match=r"kick/action\.memmap fails its SHA-256 check .*holes"):
            load_skill(demos, "kick")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 20_000_000  # the 14.4 MB action file was never allocated whole


def test_a_card_declaring_more_than_a_file_may_hold_or_memory_allows_is_refused_before_reading(demos, monkeypatch):
    original = (demos / "card.json").read_text()
    card = _card(demos)
    spec = card["skills"]["kick"]["storage"]["fields"]["state"]
    spec["shape"], spec["bytes"] = [45, 2**35], 45 * 2**35 * 4
    _write_card(demos, card)
    with pytest.raises(CorruptFileError, match=r"'state' declares 6184752906240 bytes, beyond the \d+ a dataset"):
        load_skill(demos, "kick")
    (demos / "card.json").write_text(original)
    monkeypatch.setattr(safe_files, "available_memory", lambda: 10_000)
    with pytest.raises(CorruptFileError, match=r"declares 0\.\d+ GB, more than the 0\.00 GB of memory available"):
        load_skill(demos, "kick")


@pytest.mark.parametrize("field, dtype, value, shown", [
    ("state", np.float32, 9000.0, "9000, beyond the plausible -1000..1000"),
    ("next/state", np.float32, -9000.0, "-9000, beyond the plausible -1000..1000"),
    ("clip_time", np.float32, 1e6, "1e\\+06, beyond the plausible 0..100000"),
    ("root_assist", np.float32, 5e6, "5e\\+06, beyond the plausible -100000..100000"),
    ("seed", np.int64, -999, "-999, beyond the plausible 0..9.22337e\\+18"),
    ("expert_id", np.int64, 77, "77, beyond the plausible 0..\\d"),
    ("step_count", np.int64, 2**62, "4.61169e\\+18, beyond the plausible 0..1e\\+06"),
])
def test_implausible_entries_are_refused_from_the_bounds_table_even_with_a_matching_checksum(demos, field, dtype,
                                                                                            value, shown):
    array = np.fromfile(demos / "kick" / f"{field}.memmap", dtype=dtype).copy()
    array[5] = value
    _rewrite_with_checksum(demos, field, array)
    with pytest.raises(CorruptFileError, match=rf"{field}\.memmap holds {shown}"):
        load_skill(demos, "kick")


def test_a_manifest_entry_beside_a_folder_of_the_same_name_is_refused(demos):
    card = _card(demos)
    fields = card["skills"]["kick"]["storage"]["fields"]
    fields["state/x"] = {**fields["state"], "file": "state/x.memmap"}
    _write_card(demos, card)
    with pytest.raises(CorruptFileError, match="entries 'state' and 'state/x' clash"):
        load_skill(demos, "kick")


@pytest.mark.parametrize("shape, bytes_, message", [
    ([2**64], 0, r"has shape \[1\.8446744073709552e\+19\]; expected a list of at most 8 integers"),
    ([2**32, 2**32, 45], 0, r"claims 0 bytes but shape \[4294967296, 4294967296, 45\] of float32 is 33\d+"),
    ([45, 197], 2**70, r"claims 1\.18\d*e\+21 bytes"),
])
def test_a_shape_that_overflows_is_refused_naming_the_card(demos, shape, bytes_, message):
    card = _card(demos)
    spec = card["skills"]["kick"]["storage"]["fields"]["state"]
    spec["shape"], spec["bytes"] = shape, bytes_
    _write_card(demos, card)
    with pytest.raises(CorruptFileError, match=rf"card\.json \(kick\): 'state' {message}"):
        load_skill(demos, "kick")


def test_a_deeply_nested_card_is_refused_as_too_deep_not_a_recursion_error(demos):
    (demos / "card.json").write_text('{"skills": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(CorruptFileError, match=r"card\.json: JSON nested 100001 deep, beyond the 64"):
        load_skill(demos, "kick")


def test_a_400_digit_number_in_the_card_is_refused_by_the_type_checks(demos):
    text = (demos / "card.json").read_text()
    card = json.loads(text)
    card["skills"]["kick"]["lengths"] = [15, 15, 15]
    (demos / "card.json").write_text(json.dumps(card).replace('"lengths": [15, 15, 15]',
                                                              '"lengths": [15, 15, ' + "9" * 400 + "]"))
    with pytest.raises(CorruptFileError, match="'lengths' must be a list of 1 to 1000000 integers"):
        load_skill(demos, "kick")


def _collect_main(argv: list[str]) -> str:
    """svae-collect's main in process: the one-line message it exits with (status 1)."""
    from svae_torchrl.rl.collect import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert isinstance(exit_.value.code, str), exit_.value.code  # sys.exit(message): status 1, no traceback
    return exit_.value.code


def test_collect_with_settings_that_conflict_with_the_card_exits_with_one_line(demos):
    message = _collect_main(["--out", str(demos), "--skills", "kick", "--episodes", "3", "--time_limit", "0.5",
                             "--seed", "7"])
    assert message.startswith(f"collect: {demos}: 'kick' was collected with") and "'seed': 0" in message
    assert "\n" not in message and "use another --out" in message


def test_collect_into_a_folder_with_a_corrupt_card_exits_with_one_line(demos):
    (demos / "card.json").write_text('{"skills": {"kick": ')
    message = _collect_main(["--out", str(demos), "--skills", "kick", "--episodes", "3"])
    assert message.startswith(f"collect: {demos / 'card.json'} is not valid JSON") and "\n" not in message
