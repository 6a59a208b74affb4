"""Read TensorFlow tensor-bundle (V2) checkpoints without TensorFlow.

A checkpoint ``PREFIX`` is ``PREFIX.index`` (a LevelDB-format SSTable mapping tensor
names to ``BundleEntryProto`` records, plus a ``BundleHeaderProto`` under the empty
key) and ``PREFIX.data-SSSSS-of-NNNNN`` shards holding the raw little-endian tensor
bytes.  Everything is parsed by hand (SSTable blocks, protobuf wire format, CRC32C),
so DeepMimic's policies load with numpy alone.  Every offset, length and checksum is
verified before it is trusted, so damaged or hostile files fail with
:class:`CheckpointFormatError` instead of reading out of bounds or allocating more
memory than the files themselves hold.
"""

from __future__ import annotations

import itertools
import math
import os
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = [
    "CheckpointFormatError",
    "CheckpointReader",
    "TensorInfo",
    "crc32c",
    "masked_crc32c",
    "read_checkpoint",
]


class CheckpointFormatError(ValueError):
    """A checkpoint file is truncated, corrupt, hostile or uses an unsupported feature."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        super().__init__(os.fspath(path), problem)
        self.path = os.fspath(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


class _Malformed(Exception):
    """Raised by the byte-level parsers; the reader adds the file name."""


# --------------------------------------------------------------------------- CRC32C
# Reflected Castagnoli CRC as used by LevelDB and TensorFlow.  Large buffers are
# hashed as many equal chunks in lock-step with numpy, and the chunk CRCs are then
# merged using the linearity of the raw CRC register over GF(2).

_CRC32C_POLY = 0x82F63B78
_MASK_DELTA = 0xA282EAD8
_VECTORISE_FROM = 16384  # bytes; below this the plain loop is about as fast


def _byte_table() -> np.ndarray:
    table = np.arange(256, dtype=np.uint32)
    for _ in range(8):
        table = np.where(table & 1, (table >> 1) ^ _CRC32C_POLY, table >> 1).astype(np.uint32)
    return table


_TABLE = _byte_table()
_TABLE_LIST: list[int] = _TABLE.tolist()


def _crc_update_loop(register: int, data: bytes | bytearray | memoryview) -> int:
    table = _TABLE_LIST
    for byte in bytes(data):
        register = table[(register ^ byte) & 0xFF] ^ (register >> 8)
    return register


def _apply_operator(columns: np.ndarray, registers: np.ndarray) -> np.ndarray:
    """Multiply 32-bit registers by a GF(2) matrix given as its 32 column images."""
    out = np.zeros_like(registers)
    for bit in range(32):
        out ^= columns[bit] * ((registers >> np.uint32(bit)) & np.uint32(1))
    return out


@lru_cache(maxsize=64)
def _zeros_operator(log2_length: int) -> np.ndarray:
    """Columns of the linear map 'feed 2**log2_length zero bytes' on a raw CRC register."""
    if log2_length == 0:
        basis = np.left_shift(np.uint32(1), np.arange(32, dtype=np.uint32))
        return _TABLE[basis & 0xFF] ^ (basis >> np.uint32(8))
    half = _zeros_operator(log2_length - 1)
    return _apply_operator(half, half)


def _crc_register_vectorised(data: np.ndarray) -> int:
    """Raw CRC register (initial value 0, no final xor) of a uint8 array, vectorised."""
    log2_chunk = max(4, int(data.size).bit_length() // 2 - 1)  # more lanes than steps: faster
    chunk = 1 << log2_chunk
    count = -(-data.size // chunk)
    # Leading zero bytes leave a zero register unchanged, so pad at the front.
    padded = np.zeros(count * chunk, dtype=np.uint8)
    padded[padded.size - data.size :] = data
    lanes = np.ascontiguousarray(padded.reshape(count, chunk).T)
    registers = np.zeros(count, dtype=np.uint32)
    for column in lanes:
        registers = _TABLE[(registers ^ column) & 0xFF] ^ (registers >> np.uint32(8))
    level = log2_chunk
    while registers.size > 1:
        if registers.size % 2:
            registers = np.concatenate([np.zeros(1, dtype=np.uint32), registers])
        registers = _apply_operator(_zeros_operator(level), registers[0::2]) ^ registers[1::2]
        level += 1
    return int(registers[0])


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C (Castagnoli) of ``data``, as LevelDB and TensorFlow compute it."""
    view = memoryview(data).cast("B")
    if view.nbytes < _VECTORISE_FROM:
        return _crc_update_loop(0xFFFFFFFF, view) ^ 0xFFFFFFFF
    array = np.frombuffer(view, dtype=np.uint8).copy()
    # An initial register of all ones equals inverting the first four data bytes.
    array[:4] ^= 0xFF
    return _crc_register_vectorised(array) ^ 0xFFFFFFFF


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """LevelDB's masked CRC-32C, the form stored in table blocks and bundle entries."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + _MASK_DELTA) & 0xFFFFFFFF


# -------------------------------------------------------------------- varints & protobuf


def _read_varint(buf: bytes, pos: int, end: int, bits: int = 64) -> tuple[int, int]:
    """Decode an unsigned LEB128 varint of at most ``bits`` bits from ``buf[pos:end]``."""
    result = 0
    shift = 0
    while True:
        if pos >= end:
            raise _Malformed("truncated varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            break
        shift += 7
        if shift >= bits:
            raise _Malformed(f"varint longer than {bits} bits")
    if result >> bits:
        raise _Malformed(f"varint value {result} does not fit in {bits} bits")
    return result, pos


def _as_signed64(value: int) -> int:
    return value - (1 << 64) if value >> 63 else value


_VARINT, _FIXED64, _BYTES, _FIXED32 = 0, 1, 2, 5


def _proto_fields(buf: bytes) -> Iterator[tuple[int, int, int | bytes]]:
    """Yield ``(field_number, wire_type, value)`` for each field of a protobuf message."""
    pos, end = 0, len(buf)
    while pos < end:
        tag, pos = _read_varint(buf, pos, end, bits=32)
        field, wire = tag >> 3, tag & 7
        if field == 0:
            raise _Malformed("protobuf field number 0")
        if wire == _VARINT:
            value, pos = _read_varint(buf, pos, end)
        elif wire in (_FIXED64, _FIXED32):
            width = 8 if wire == _FIXED64 else 4
            if pos + width > end:
                raise _Malformed(f"truncated fixed-width protobuf field {field}")
            value = int.from_bytes(buf[pos : pos + width], "little")
            pos += width
        elif wire == _BYTES:
            length, pos = _read_varint(buf, pos, end)
            if pos + length > end:
                raise _Malformed(f"protobuf field {field} runs {pos + length - end} bytes past its message")
            value = buf[pos : pos + length]
            pos += length
        else:
            raise _Malformed(f"unsupported protobuf wire type {wire} (field {field})")
        yield field, wire, value


def _expect_wire(field: int, wire: int, expected: int, message: str) -> None:
    if wire != expected:
        raise _Malformed(f"{message} field {field} has wire type {wire}, expected {expected}")


def _int_field(field: int, wire: int, value: int | bytes, message: str) -> int:
    _expect_wire(field, wire, _VARINT, message)
    assert isinstance(value, int)
    return _as_signed64(value)


def _bytes_field(field: int, wire: int, value: int | bytes, message: str) -> bytes:
    _expect_wire(field, wire, _BYTES, message)
    assert isinstance(value, bytes)
    return value


# ----------------------------------------------------------------------------- SSTable

_FOOTER_SIZE = 48
_FOOTER_HANDLES_SIZE = 40
_TABLE_MAGIC = 0xDB4775248B80FB57
_BLOCK_TRAILER_SIZE = 5  # 1-byte compression type + 4-byte masked CRC32C
_NO_COMPRESSION = 0


def _decode_handle(buf: bytes, pos: int, end: int) -> tuple[tuple[int, int], int]:
    offset, pos = _read_varint(buf, pos, end)
    size, pos = _read_varint(buf, pos, end)
    return (offset, size), pos


def _read_block(table: bytes, handle: tuple[int, int], kind: str) -> bytes:
    """Return a block's contents after checking its bounds, checksum and compression."""
    offset, size = handle
    limit = len(table) - _FOOTER_SIZE
    if offset + size + _BLOCK_TRAILER_SIZE > limit:
        raise _Malformed(
            f"{kind} block at offset {offset} with size {size} extends past the table data "
            f"({limit} bytes before the footer)"
        )
    compression = table[offset + size]
    (stored,) = struct.unpack_from("<I", table, offset + size + 1)
    computed = masked_crc32c(memoryview(table)[offset : offset + size + 1])
    if stored != computed:
        raise _Malformed(
            f"{kind} block at offset {offset}: CRC32C mismatch (stored 0x{stored:08x}, computed 0x{computed:08x})"
        )
    if compression != _NO_COMPRESSION:
        raise _Malformed(
            f"{kind} block at offset {offset} uses compression type {compression}; "
            "only uncompressed tables are supported"
        )
    return table[offset : offset + size]


def _block_entries(block: bytes, kind: str) -> list[tuple[bytes, bytes]]:
    """Decode a block's prefix-compressed ``(key, value)`` entries and check its restarts."""
    if len(block) < 4:
        raise _Malformed(f"{kind} block of {len(block)} bytes is too short for its restart count")
    (num_restarts,) = struct.unpack_from("<I", block, len(block) - 4)
    entries_end = len(block) - 4 - 4 * num_restarts
    if num_restarts == 0 or entries_end < 0:
        raise _Malformed(f"{kind} block of {len(block)} bytes claims {num_restarts} restart points")
    restarts = struct.unpack_from(f"<{num_restarts}I", block, entries_end)
    entries: list[tuple[bytes, bytes]] = []
    unshared_starts = set()
    key = b""
    pos = 0
    while pos < entries_end:
        start = pos
        shared, pos = _read_varint(block, pos, entries_end, bits=32)
        non_shared, pos = _read_varint(block, pos, entries_end, bits=32)
        value_length, pos = _read_varint(block, pos, entries_end, bits=32)
        if shared > len(key):
            raise _Malformed(f"{kind} block entry at {start} shares {shared} bytes of a {len(key)}-byte key")
        if pos + non_shared + value_length > entries_end:
            raise _Malformed(f"{kind} block entry at {start} runs past the block's entries")
        if shared == 0:
            unshared_starts.add(start)
        key = key[:shared] + block[pos : pos + non_shared]
        pos += non_shared
        entries.append((key, block[pos : pos + value_length]))
        pos += value_length
    if entries and (restarts[0] != 0 or any(r not in unshared_starts for r in restarts)):
        raise _Malformed(f"{kind} block has restart points {list(restarts)} that are not entry starts")
    if not entries and restarts != (0,):
        raise _Malformed(f"empty {kind} block has restart points {list(restarts)}")
    return entries


def _table_entries(table: bytes) -> list[tuple[bytes, bytes]]:
    """All ``(key, value)`` pairs of an uncompressed LevelDB table, in key order."""
    if len(table) < _FOOTER_SIZE:
        raise _Malformed(f"file is {len(table)} bytes, shorter than the {_FOOTER_SIZE}-byte table footer")
    footer = table[-_FOOTER_SIZE:]
    (magic,) = struct.unpack_from("<Q", footer, _FOOTER_HANDLES_SIZE)
    if magic != _TABLE_MAGIC:
        raise _Malformed(
            f"bad table magic number 0x{magic:016x} (expected 0x{_TABLE_MAGIC:016x}); "
            "not a TensorFlow checkpoint index, or truncated"
        )
    metaindex_handle, pos = _decode_handle(footer, 0, _FOOTER_HANDLES_SIZE)
    index_handle, _ = _decode_handle(footer, pos, _FOOTER_HANDLES_SIZE)
    _read_block(table, metaindex_handle, "metaindex")  # checked only: bundles carry no filters
    entries: list[tuple[bytes, bytes]] = []
    for _, handle_bytes in _block_entries(_read_block(table, index_handle, "index"), "index"):
        handle, end = _decode_handle(handle_bytes, 0, len(handle_bytes))
        if end != len(handle_bytes):
            raise _Malformed("index block entry has trailing bytes after its block handle")
        entries.extend(_block_entries(_read_block(table, handle, "data"), "data"))
    for (previous, _), (key, _) in itertools.pairwise(entries):
        if key <= previous:
            raise _Malformed(f"table keys out of order or duplicated: {previous!r} then {key!r}")
    return entries


# ---------------------------------------------------------------------- bundle protos

# TensorFlow DataType enum values (tensorflow/core/framework/types.proto) numpy can hold.
_DTYPES: dict[int, np.dtype] = {
    1: np.dtype("<f4"),
    2: np.dtype("<f8"),
    3: np.dtype("<i4"),
    4: np.dtype("u1"),
    5: np.dtype("<i2"),
    6: np.dtype("i1"),
    8: np.dtype("<c8"),
    9: np.dtype("<i8"),
    10: np.dtype("?"),
    17: np.dtype("<u2"),
    18: np.dtype("<c16"),
    19: np.dtype("<f2"),
    22: np.dtype("<u4"),
    23: np.dtype("<u8"),
}
_UNSUPPORTED_DTYPE_NAMES = {
    0: "DT_INVALID",
    7: "DT_STRING",
    11: "DT_QINT8",
    12: "DT_QUINT8",
    13: "DT_QINT32",
    14: "DT_BFLOAT16",
    15: "DT_QINT16",
    16: "DT_QUINT16",
    20: "DT_RESOURCE",
    21: "DT_VARIANT",
}
_MAX_RANK = 64  # numpy's limits on array dimensions and size
_MAX_ARRAY_BYTES = np.iinfo(np.intp).max
_BUNDLE_VERSION = 1  # kTensorBundleVersion: the format version this reader implements


@dataclass(frozen=True)
class TensorInfo:
    """Where and how one tensor is stored (a decoded ``BundleEntryProto``)."""

    name: str
    dtype: np.dtype
    shape: tuple[int, ...]
    shard_id: int
    offset: int
    size: int
    masked_crc32c: int


@dataclass(frozen=True)
class _Header:
    num_shards: int


def _decode_header(value: bytes) -> _Header:
    num_shards, endianness, min_consumer = 1, 0, 0
    for field, wire, data in _proto_fields(value):
        if field == 1:
            num_shards = _int_field(field, wire, data, "BundleHeaderProto")
        elif field == 2:
            endianness = _int_field(field, wire, data, "BundleHeaderProto")
        elif field == 3:
            version = _bytes_field(field, wire, data, "BundleHeaderProto")
            for vfield, vwire, vdata in _proto_fields(version):
                if vfield == 2:
                    min_consumer = _int_field(vfield, vwire, vdata, "VersionDef")
    if num_shards < 1:
        raise _Malformed(f"bundle header declares {num_shards} data shards")
    if endianness != 0:
        raise _Malformed("bundle is big-endian; only little-endian bundles are supported")
    if min_consumer > _BUNDLE_VERSION:
        raise _Malformed(
            f"bundle needs a reader of format version >= {min_consumer}; "
            f"this one implements version {_BUNDLE_VERSION}"
        )
    return _Header(num_shards)


def _decode_shape(value: bytes) -> tuple[int, ...]:
    dims = []
    for field, wire, data in _proto_fields(value):
        if field == 2:
            size = 0
            for dfield, dwire, ddata in _proto_fields(_bytes_field(field, wire, data, "TensorShapeProto")):
                if dfield == 1:
                    size = _int_field(dfield, dwire, ddata, "TensorShapeProto.Dim")
            if size < 0:
                raise _Malformed(f"dimension of size {size}")
            dims.append(size)
        elif field == 3 and _int_field(field, wire, data, "TensorShapeProto"):
            raise _Malformed("shape of unknown rank")
    return tuple(dims)


def _decode_entry(name: str, value: bytes, header: _Header) -> TensorInfo:
    dtype_enum, shape, shard_id, offset, size, crc = 0, (), 0, 0, 0, 0
    for field, wire, data in _proto_fields(value):
        if field == 1:
            dtype_enum = _int_field(field, wire, data, "BundleEntryProto")
        elif field == 2:
            shape += _decode_shape(_bytes_field(field, wire, data, "BundleEntryProto"))  # protobuf merges repeats
        elif field == 3:
            shard_id = _int_field(field, wire, data, "BundleEntryProto")
        elif field == 4:
            offset = _int_field(field, wire, data, "BundleEntryProto")
        elif field == 5:
            size = _int_field(field, wire, data, "BundleEntryProto")
        elif field == 6:
            _expect_wire(field, wire, _FIXED32, "BundleEntryProto")
            assert isinstance(data, int)
            crc = data
        elif field == 7:
            raise _Malformed(f"tensor {name!r} is partitioned into slices, which is not supported")
    if dtype_enum not in _DTYPES:
        label = _UNSUPPORTED_DTYPE_NAMES.get(dtype_enum, "unknown")
        raise _Malformed(f"tensor {name!r} has unsupported dtype enum {dtype_enum} ({label})")
    dtype = _DTYPES[dtype_enum]
    if len(shape) > _MAX_RANK:
        raise _Malformed(f"tensor {name!r} has rank {len(shape)}; at most {_MAX_RANK} is supported")
    if not 0 <= shard_id < header.num_shards:
        raise _Malformed(f"tensor {name!r} is in shard {shard_id} of a {header.num_shards}-shard bundle")
    if offset < 0 or size < 0:
        raise _Malformed(f"tensor {name!r} has negative offset {offset} or size {size}")
    if math.prod(dim for dim in shape if dim) * dtype.itemsize > _MAX_ARRAY_BYTES:
        raise _Malformed(f"tensor {name!r}: shape {list(shape)} is too large for an array")
    needed = math.prod(shape) * dtype.itemsize
    if needed != size:
        raise _Malformed(
            f"tensor {name!r}: shape {list(shape)} of {dtype.name} needs {needed} bytes but the entry records {size}"
        )
    return TensorInfo(name, dtype, shape, shard_id, offset, size, crc)


# ------------------------------------------------------------------------------ reader


class CheckpointReader(Mapping[str, TensorInfo]):
    """A tensor-bundle checkpoint: maps tensor names to :class:`TensorInfo`, reads arrays.

    ``prefix`` is the path without the ``.index`` suffix, as TensorFlow names it
    (e.g. ``.../humanoid3d_walk.ckpt``).  The index is parsed and checked eagerly;
    tensor data is read, bounds-checked and CRC-verified by :meth:`read`.
    """

    def __init__(self, prefix: str | os.PathLike[str]) -> None:
        self.prefix = os.fspath(prefix)
        self.index_path = Path(self.prefix + ".index")
        table = self.index_path.read_bytes()
        try:
            entries = _table_entries(table)
            if not entries or entries[0][0] != b"":
                raise _Malformed("no bundle header (empty key) in the index")
            self._header = _decode_header(entries[0][1])
            self._tensors: dict[str, TensorInfo] = {}
            for key, value in entries[1:]:
                try:
                    name = key.decode("utf-8")
                except UnicodeDecodeError:
                    raise _Malformed(f"tensor name {key!r} is not UTF-8") from None
                self._tensors[name] = _decode_entry(name, value, self._header)
        except _Malformed as error:
            raise CheckpointFormatError(self.index_path, str(error)) from None

    def __getitem__(self, name: str) -> TensorInfo:
        return self._tensors[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._tensors)

    def __len__(self) -> int:
        return len(self._tensors)

    def shard_path(self, shard_id: int) -> Path:
        """Path of data shard ``shard_id`` (``PREFIX.data-SSSSS-of-NNNNN``)."""
        return Path(f"{self.prefix}.data-{shard_id:05d}-of-{self._header.num_shards:05d}")

    def read(self, name: str) -> np.ndarray:
        """Read tensor ``name`` as a new writable array with its stored dtype and shape."""
        info = self._tensors[name]
        path = self.shard_path(info.shard_id)
        with open(path, "rb") as file:
            file_size = os.fstat(file.fileno()).st_size
            if info.offset + info.size > file_size:
                raise CheckpointFormatError(
                    path,
                    f"tensor {name!r} occupies bytes [{info.offset}, {info.offset + info.size}) "
                    f"but the shard has only {file_size}",
                )
            file.seek(info.offset)
            buffer = bytearray(info.size)
            if file.readinto(buffer) != info.size:
                raise CheckpointFormatError(path, f"tensor {name!r}: shard shrank while being read")
        computed = masked_crc32c(buffer)
        if computed != info.masked_crc32c:
            raise CheckpointFormatError(
                path,
                f"tensor {name!r}: CRC32C mismatch (index records 0x{info.masked_crc32c:08x}, "
                f"data gives 0x{computed:08x})",
            )
        return np.frombuffer(buffer, dtype=info.dtype).reshape(info.shape)

    def read_all(self) -> dict[str, np.ndarray]:
        """Read every tensor, in name order."""
        return {name: self.read(name) for name in self._tensors}


def read_checkpoint(prefix: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read every tensor of the checkpoint at ``prefix`` (path without ``.index``)."""
    return CheckpointReader(prefix).read_all()
