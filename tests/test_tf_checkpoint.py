"""The TF tensor-bundle reader: TensorFlow's own digest of DeepMimic's checkpoints, synthetic bundles, fuzzing.

Synthetic bundles are written by a small test-only writer (below) so that every check past the block CRCs
can be reached with otherwise valid files.
"""

from __future__ import annotations

import json
import math
import os
import struct
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pybullet_data
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from shared_data import REFERENCE, requires_reference

from mjhumanoid.experts import tf_checkpoint
from mjhumanoid.experts.tf_checkpoint import (
    CheckpointFormatError,
    CheckpointReader,
    crc32c,
    masked_crc32c,
    read_checkpoint,
)

POLICIES = Path(pybullet_data.getDataPath(), "data", "policies", "humanoid3d")
DIGEST = REFERENCE / "deepmimic_checkpoints_digest.json"
CHECKPOINTS = ["backflip", "jump", "spinkick", "walk", "walk_COMenabled"]
MAGIC = struct.pack("<Q", 0xDB4775248B80FB57)
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# ------------------------------------------------------------------ a minimal bundle writer (tests only)


def varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative ints are encoded as 64-bit two's complement, as protobuf does
    out = bytearray()
    while True:
        out.append((value & 0x7F) | (0x80 if value > 0x7F else 0))
        value >>= 7
        if not value:
            return bytes(out)


def pb_int(field: int, value: int) -> bytes:
    return varint(field << 3) + varint(value)


def pb_bytes(field: int, value: bytes) -> bytes:
    return varint(field << 3 | 2) + varint(len(value)) + value


def pb_fixed32(field: int, value: int) -> bytes:
    return varint(field << 3 | 5) + struct.pack("<I", value)


def shape_proto(shape: tuple[int, ...]) -> bytes:
    return b"".join(pb_bytes(2, pb_int(1, dim)) for dim in shape)


def entry_proto(dtype: int, shape: tuple[int, ...], offset: int, size: int, crc: int, shard: int = 0) -> bytes:
    return (
        pb_int(1, dtype)
        + pb_bytes(2, shape_proto(shape))
        + pb_int(3, shard)
        + pb_int(4, offset)
        + pb_int(5, size)
        + pb_fixed32(6, crc)
    )


HEADER = pb_int(1, 1) + pb_bytes(3, pb_int(1, 1))  # one shard, little-endian, producer version 1


def block(entries: list[tuple[bytes, bytes]], restart_interval: int = 2) -> bytes:
    out, restarts, previous = bytearray(), [], b""
    for i, (key, value) in enumerate(entries):
        shared = 0
        if i % restart_interval:
            shared = len(os.path.commonprefix([previous, key]))
        else:
            restarts.append(len(out))
        out += varint(shared) + varint(len(key) - shared) + varint(len(value)) + key[shared:] + value
        previous = key
    restarts = restarts or [0]
    return bytes(out + struct.pack(f"<{len(restarts)}I", *restarts) + struct.pack("<I", len(restarts)))


def table(
    entries: list[tuple[bytes, bytes]],
    *,
    per_block: int = 3,
    compression: int = 0,
    mutate_block: Callable[[bytes], bytes] = lambda b: b,
    handle_suffix: bytes = b"",
) -> bytes:
    out = bytearray()

    def put(contents: bytes) -> bytes:
        handle = varint(len(out)) + varint(len(contents))
        trailer = bytes([compression])
        out.extend(contents + trailer + struct.pack("<I", masked_crc32c(contents + trailer)))
        return handle

    index = []
    for start in range(0, len(entries), per_block):
        chunk = entries[start : start + per_block]
        index.append((chunk[-1][0], put(mutate_block(block(chunk))) + handle_suffix))
    metaindex_handle = put(block([]))
    index_handle = put(block(index))
    return bytes(out) + (metaindex_handle + index_handle).ljust(40, b"\0") + MAGIC


DTYPE_ENUMS = {
    "float32": 1,
    "float64": 2,
    "int32": 3,
    "uint8": 4,
    "int16": 5,
    "int8": 6,
    "complex64": 8,
    "int64": 9,
    "bool": 10,
    "uint16": 17,
    "complex128": 18,
    "float16": 19,
    "uint32": 22,
    "uint64": 23,
}


def write_bundle(prefix: Path, tensors: dict[str, np.ndarray], header: bytes = HEADER, **table_options) -> None:
    data = bytearray()
    items = [(b"", header)]
    for name in sorted(tensors, key=str.encode):
        array = tensors[name]
        raw = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<")).tobytes()
        items.append(
            (
                name.encode(),
                entry_proto(DTYPE_ENUMS[array.dtype.name], array.shape, len(data), len(raw), masked_crc32c(raw)),
            )
        )
        data += raw
    write_index(prefix, items, **table_options)
    Path(f"{prefix}.data-00000-of-00001").write_bytes(bytes(data))


def write_index(prefix: Path, items: list[tuple[bytes, bytes]], **table_options) -> None:
    Path(f"{prefix}.index").write_bytes(table(items, **table_options))


@pytest.fixture
def prefix(tmp_path: Path) -> Path:
    return tmp_path / "model.ckpt"


# -------------------------------------------------------------------------------------------- CRC32C


def test_crc32c_known_vectors() -> None:
    assert crc32c(b"") == 0
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(bytes(32)) == 0x8A9136AA  # RFC 3720, B.4
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E
    assert masked_crc32c(b"") == 0xA282EAD8  # what TensorFlow stores for DeepMimic's empty g_norm tensors


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 70_000), st.integers(0, 2**32 - 1))
def test_vectorised_crc_matches_bytewise_loop(length: int, seed: int) -> None:
    data = np.random.default_rng(seed).integers(0, 256, length, dtype=np.uint8)
    assert tf_checkpoint._crc_register_vectorised(data) == tf_checkpoint._crc_update_loop(0, data.tobytes())


@pytest.mark.parametrize("length", [tf_checkpoint._VECTORISE_FROM - 1, tf_checkpoint._VECTORISE_FROM, 100_003])
def test_crc32c_is_the_same_on_both_paths(length: int) -> None:
    data = np.random.default_rng(length).integers(0, 256, length, dtype=np.uint8).tobytes()
    assert crc32c(data) == tf_checkpoint._crc_update_loop(0xFFFFFFFF, data) ^ 0xFFFFFFFF


# ----------------------------------------------------------------------- DeepMimic's real checkpoints


@pytest.fixture(scope="module")
def digest() -> dict:
    assert DIGEST.is_file(), f"TensorFlow's digest of the checkpoints is missing: {DIGEST}"
    return json.loads(DIGEST.read_text())["checkpoints"]


@requires_reference
@pytest.mark.parametrize("skill", CHECKPOINTS)
def test_matches_tensorflow_digest(skill: str, digest: dict) -> None:
    expected = digest[f"humanoid3d_{skill}.ckpt"]
    tensors = read_checkpoint(POLICIES / f"humanoid3d_{skill}.ckpt")
    assert sorted(tensors) == sorted(expected)
    for name, ref in expected.items():
        array = tensors[name]
        assert array.dtype.name == ref["dtype"], name
        assert list(array.shape) == ref["shape"], name
        values = array.astype(np.float64)
        assert math.isclose(values.sum(), ref["sum"], rel_tol=1e-6, abs_tol=0), name
        assert math.isclose(np.abs(values).sum(), ref["abs_sum"], rel_tol=1e-6, abs_tol=0), name
        first = array.reshape(-1)[: len(ref["first"])]
        np.testing.assert_array_equal(first, np.array(ref["first"], dtype=array.dtype), err_msg=name)


def test_reader_lists_tensors_without_reading_them() -> None:
    reader = CheckpointReader(POLICIES / "humanoid3d_walk.ckpt")
    assert len(reader) == 36 and "agent/main/actor/0/dense/kernel" in reader and "nope" not in reader
    info = reader["agent/main/actor/0/dense/kernel"]
    assert (info.dtype, info.shape, info.size, info.shard_id) == (np.float32, (197, 1024), 197 * 1024 * 4, 0)
    assert reader["agent/resource/g_norm/mean"].shape == (0,)
    assert reader.shard_path(0).name == "humanoid3d_walk.ckpt.data-00000-of-00001"
    count = reader.read("agent/resource/s_norm/count")
    assert count.dtype == np.int32 and count.flags.writeable
    with pytest.raises(KeyError):
        reader.read("nope")


# ----------------------------------------------------------------------------------- synthetic bundles


def test_round_trip_of_every_supported_dtype(prefix: Path) -> None:
    rng = np.random.default_rng(1)
    tensors = {f"t/{name}": (rng.standard_normal((2, 3)) * 100).astype(name) for name in DTYPE_ENUMS}
    tensors |= {
        "scalar": np.array(3.5, np.float32),
        "empty": np.zeros((0, 4), np.int64),
        "big": rng.standard_normal(40_000).astype(np.float32),
        "é/unicode": np.arange(3, dtype=np.int8),
    }
    write_bundle(prefix, tensors)
    read = read_checkpoint(prefix)
    assert read.keys() == tensors.keys()
    for name, array in tensors.items():
        assert read[name].dtype == array.dtype and read[name].shape == array.shape
        np.testing.assert_array_equal(read[name], array)


def corrupt_entry(**changes) -> list[tuple[bytes, bytes]]:
    fields = {"dtype": 1, "shape": (2,), "offset": 0, "size": 8, "crc": masked_crc32c(bytes(8))} | changes
    return [(b"", HEADER), (b"x", entry_proto(**fields))]


BAD_INDEXES = {
    "unknown dtype": (corrupt_entry(dtype=99), "unsupported dtype enum 99"),
    "string dtype": (corrupt_entry(dtype=7), r"DT_STRING"),
    "shape/size mismatch": (corrupt_entry(size=12), r"shape \[2\] of float32 needs 8 bytes but the entry records 12"),
    "negative dimension": (corrupt_entry(shape=(-1,)), "dimension of size -1"),
    "negative offset": (corrupt_entry(offset=-5), "negative offset"),
    "shard out of range": (corrupt_entry(shard=1), "shard 1 of a 1-shard bundle"),
    "rank too high": (corrupt_entry(shape=(1,) * 65, size=4), "rank 65"),
    "huge shape": (corrupt_entry(shape=(2**20, 2**20)), "needs 4398046511104 bytes but the entry records 8"),
    "shape too large": (corrupt_entry(shape=(0, 2**62), size=0), "too large for an array"),
    "unknown rank": ([(b"", HEADER), (b"x", pb_bytes(2, pb_int(3, 1)))], "unknown rank"),
    "slices": ([(b"", HEADER), (b"x", pb_int(1, 1) + pb_bytes(7, b""))], "partitioned into slices"),
    "overlong varint": ([(b"", HEADER), (b"x", b"\x08" + b"\xff" * 10 + b"\x01")], "varint longer than 64 bits"),
    "truncated varint": ([(b"", HEADER), (b"x", b"\x08\xff")], "truncated varint"),
    "field past message": ([(b"", HEADER), (b"x", b"\x12\x05ab")], "runs 3 bytes past"),
    "tag overflow": ([(b"", HEADER), (b"x", b"\xff\xff\xff\xff\x7f")], "does not fit in 32 bits"),
    "truncated fixed32": ([(b"", HEADER), (b"x", b"\x35\x01\x02")], "truncated fixed-width protobuf field 6"),
    "group wire type": ([(b"", HEADER), (b"x", b"\x0b")], "wire type 3"),
    "wrong wire type": ([(b"", HEADER), (b"x", pb_bytes(1, b"ab"))], "field 1 has wire type 2, expected 0"),
    "field number 0": ([(b"", HEADER), (b"x", b"\x00\x01")], "field number 0"),
    "no header": ([(b"x", entry_proto(1, (2,), 0, 8, 0))], "no bundle header"),
    "big-endian": ([(b"", HEADER + pb_int(2, 1))], "big-endian"),
    "newer format": ([(b"", HEADER + pb_bytes(3, pb_int(2, 2)))], "format version >= 2"),
    "zero shards": ([(b"", pb_int(1, 0))], "0 data shards"),
    "non-UTF-8 name": ([(b"", HEADER), (b"\xff", entry_proto(1, (2,), 0, 8, 0))], "not UTF-8"),
    "keys out of order": ([(b"", HEADER), (b"b", HEADER), (b"a", HEADER)], "out of order or duplicated"),
    "duplicate keys": ([(b"", HEADER), (b"a", HEADER), (b"a", HEADER)], "out of order or duplicated"),
}


@pytest.mark.parametrize("case", BAD_INDEXES)
def test_bad_index_is_rejected_clearly(case: str, prefix: Path) -> None:
    items, message = BAD_INDEXES[case]
    write_index(prefix, items)
    with pytest.raises(CheckpointFormatError, match=message) as raised:
        CheckpointReader(prefix)
    assert raised.value.path == f"{prefix}.index" and str(raised.value).startswith(f"{prefix}.index: ")


def test_bad_tables_are_rejected_clearly(prefix: Path) -> None:
    items = [(b"", HEADER)]
    index = Path(f"{prefix}.index")
    cases = {
        b"tiny": "shorter than the 48-byte table footer",
        table(items)[:-1] + b"\x00": "bad table magic number",
        table(items, compression=1): "uses compression type 1",
        table(items, mutate_block=lambda b: b[:-4] + struct.pack("<I", 7)): "restart points",
        table(items, mutate_block=lambda b: b"\x01" + b[1:]): "shares 1 bytes of a 0-byte key",
        table(items, mutate_block=lambda b: b"\x00\x00\x50" + b[3:]): "runs past the block's entries",
        table(items, mutate_block=lambda b: b"\x00"): "too short for its restart count",
        table(items, mutate_block=lambda b: b[:-8] + struct.pack("<2I", 1, 1)): "not entry starts",
        table(items, mutate_block=lambda b: struct.pack("<2I", 5, 1)): r"empty data block has restart points \[5\]",
        table(items, handle_suffix=b"\x00"): "trailing bytes after its block handle",
        bytes(40) + MAGIC: "metaindex block at offset 0 with size 0 extends past the table data",
        b"\xff" * 40 + MAGIC: "varint longer than 64 bits",
    }
    for contents, message in cases.items():
        index.write_bytes(contents)
        with pytest.raises(CheckpointFormatError, match=message):
            CheckpointReader(prefix)
    good = bytearray(table(items))
    good[1] ^= 0x40
    index.write_bytes(good)
    with pytest.raises(CheckpointFormatError, match=r"data block at offset 0: CRC32C mismatch"):
        CheckpointReader(prefix)


def test_bad_data_is_rejected_and_names_the_shard(prefix: Path) -> None:
    write_bundle(prefix, {"a": np.arange(10, dtype=np.float32), "b": np.ones(3)})
    shard = Path(f"{prefix}.data-00000-of-00001")
    data = bytearray(shard.read_bytes())
    data[5] ^= 1
    shard.write_bytes(data)
    reader = CheckpointReader(prefix)
    np.testing.assert_array_equal(reader.read("b"), np.ones(3))
    with pytest.raises(CheckpointFormatError, match=r"tensor 'a': CRC32C mismatch") as raised:
        reader.read("a")
    assert raised.value.path == str(shard)
    shard.write_bytes(data[:50])
    message = r"tensor 'b' occupies bytes \[40, 64\) but the shard has only 50"
    with pytest.raises(CheckpointFormatError, match=message):
        reader.read("b")


def test_hostile_sizes_fail_without_allocating(prefix: Path) -> None:
    size = 2**61
    write_index(prefix, [(b"", HEADER), (b"huge", entry_proto(1, (size // 4,), 0, size, 0))])
    Path(f"{prefix}.data-00000-of-00001").write_bytes(bytes(16))
    tracemalloc.start()
    try:
        with pytest.raises(CheckpointFormatError, match="but the shard has only 16"):
            CheckpointReader(prefix).read("huge")
        assert tracemalloc.get_traced_memory()[1] < 1 << 20
    finally:
        tracemalloc.stop()


# --------------------------------------------------------------------------------------------- fuzzing


@pytest.fixture(scope="module")
def walk_index() -> bytes:
    return (POLICIES / "humanoid3d_walk.ckpt.index").read_bytes()


@pytest.fixture(scope="module")
def walk_infos() -> dict:
    return dict(CheckpointReader(POLICIES / "humanoid3d_walk.ckpt"))


def reader_or_error(prefix: Path) -> CheckpointReader | None:
    """Open ``prefix``; only a CheckpointFormatError may come out of a damaged file."""
    try:
        return CheckpointReader(prefix)
    except CheckpointFormatError as error:
        assert str(error).startswith(f"{prefix}.index: ")
        return None


@FUZZ
@given(data=st.data())
def test_fuzz_byte_flips_of_a_real_index(
    data: st.DataObject, walk_index: bytes, walk_infos: dict, prefix: Path
) -> None:
    damaged = bytearray(walk_index)
    for _ in range(data.draw(st.integers(1, 3))):
        damaged[data.draw(st.integers(0, len(damaged) - 1))] ^= data.draw(st.integers(1, 255))
    Path(f"{prefix}.index").write_bytes(damaged)
    reader = reader_or_error(prefix)
    # Only the footer's zero padding is unprotected; every other change must be detected.
    assert reader is None or dict(reader) == walk_infos


@FUZZ
@given(length=st.integers(0, 1287), tail=st.binary(max_size=8))
def test_fuzz_truncated_or_extended_real_index(length: int, tail: bytes, walk_index: bytes, prefix: Path) -> None:
    assume(walk_index[:length] + tail != walk_index)
    Path(f"{prefix}.index").write_bytes(walk_index[:length] + tail)
    assert reader_or_error(prefix) is None


@FUZZ
@given(garbage=st.binary(max_size=300), magic=st.booleans())
def test_fuzz_random_index_files(garbage: bytes, magic: bool, prefix: Path) -> None:
    Path(f"{prefix}.index").write_bytes(garbage + (MAGIC if magic else b""))
    reader_or_error(prefix)


@FUZZ
@given(contents=st.binary(max_size=200))
def test_fuzz_garbage_blocks_with_valid_checksums(contents: bytes, prefix: Path) -> None:
    write_index(prefix, [(b"", HEADER)], mutate_block=lambda _: contents)
    reader_or_error(prefix)


dims = st.lists(st.one_of(st.integers(-3, 5), st.integers(-(2**63), 2**63 - 1)), max_size=4)
entries = st.one_of(
    st.binary(max_size=60),
    st.builds(
        entry_proto,
        st.integers(-2, 25),
        dims.map(tuple),
        st.integers(-5, 80),
        st.integers(-5, 80),
        st.integers(0, 2**32 - 1),
        st.integers(-1, 2),
    ),
    st.builds(
        entry_proto,
        st.integers(-2, 25),
        dims.map(tuple),
        st.integers(-(2**63), 2**63 - 1),
        st.integers(-(2**63), 2**63 - 1),
        st.integers(0, 2**32 - 1),
    ),
)


@FUZZ
@given(values=st.lists(entries, min_size=1, max_size=4), header=st.sampled_from([HEADER, pb_int(1, 2), b""]))
def test_fuzz_hostile_entries(values: list[bytes], header: bytes, prefix: Path) -> None:
    write_index(prefix, [(b"", header)] + [(f"t{i}".encode(), value) for i, value in enumerate(values)])
    data = np.random.default_rng(len(values)).integers(0, 256, 64, dtype=np.uint8).tobytes()
    Path(f"{prefix}.data-00000-of-00001").write_bytes(data)
    Path(f"{prefix}.data-00000-of-00002").write_bytes(data)
    Path(f"{prefix}.data-00001-of-00002").write_bytes(data)
    reader = reader_or_error(prefix)
    for name, info in (reader or {}).items():
        try:
            array = reader.read(name)
        except CheckpointFormatError as error:
            assert "CRC32C mismatch" in str(error) or "but the shard has only 64" in str(error)
        else:
            assert array.shape == info.shape and array.nbytes == info.size <= 64


@FUZZ
@given(position=st.integers(0, 4 * 25 - 1), flip=st.integers(1, 255))
def test_fuzz_data_byte_flips_are_always_caught(position: int, flip: int, prefix: Path) -> None:
    write_bundle(prefix, {"w": np.linspace(-1, 1, 25, dtype=np.float32)})
    shard = Path(f"{prefix}.data-00000-of-00001")
    data = bytearray(shard.read_bytes())
    data[position] ^= flip
    shard.write_bytes(data)
    with pytest.raises(CheckpointFormatError, match="CRC32C mismatch"):
        read_checkpoint(prefix)
