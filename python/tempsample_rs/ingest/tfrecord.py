"""TFRecord files and ``tf.train.Example`` / ``SequenceExample`` protos, without TensorFlow.

- TFRecord framing: each record is ``uint64 length``, ``uint32 masked_crc32c(length)``,
  ``data``, ``uint32 masked_crc32c(data)`` (little-endian; ``mask(c) = ((c >> 15) | (c << 17))
  + 0xa282ead8``). :func:`read_records` checks both CRCs and reports truncation; GZIP-compressed
  files are detected by their magic bytes.
- CRC32C (Castagnoli): :func:`crc32c` is the Rust core's (the ``crc32c`` crate: the CPU's CRC
  instructions where it has them), with the GIL released on large records.
- A minimal protobuf wire-format decoder for ``Example{features}``, ``Features{map<string,
  Feature>}``, ``Feature{bytes_list | float_list | int64_list}`` (packed and unpacked repeated
  fields) and ``SequenceExample{context, feature_lists}`` / ``FeatureLists{map<string,
  FeatureList>}`` / ``FeatureList{repeated Feature}``. Feature payloads are decoded lazily
  (:class:`RawFeature`), so skipped features (encoded images) cost nothing but a slice.

Errors are :class:`TFRecordError` (a :class:`~tempsample_rs.IngestError`) naming the file,
the record and the byte offset.
"""

from __future__ import annotations

import gzip
import os
import struct
import zlib
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple, Union

import numpy as np

from tempsample_rs._core import crc32c as _core_crc32c
from tempsample_rs.errors import IngestError
from tempsample_rs.jsonfile import open_regular

__all__ = [
    "ProtoError",
    "RawFeature",
    "Record",
    "TFRecordError",
    "crc32c",
    "masked_crc32c",
    "parse_example",
    "parse_record",
    "parse_sequence_example",
    "read_records",
    "DEFAULT_MAX_RECORD_BYTES",
]

#: Largest record :func:`read_records` accepts by default. A length field is checked against
#: it (and, for plain files, against the bytes left in the file) before anything is read, so
#: a corrupt or hostile length claiming terabytes fails fast instead of allocating.
DEFAULT_MAX_RECORD_BYTES = 1 << 30

#: Records are read in pieces of at most this size, so a truncated (gzip) file whose length
#: field claims more than it holds costs memory for what is there, not for the claim.
_READ_PIECE = 16 << 20


class TFRecordError(IngestError):
    """A TFRecord file that is truncated or fails a CRC check."""


class ProtoError(IngestError):
    """Bytes that are not a valid ``tf.train.Example`` / ``SequenceExample``."""


# -- CRC32C -----------------------------------------------------------------------------------


def crc32c(data: Union[bytes, bytearray, memoryview]) -> int:
    """CRC32C (Castagnoli) of ``data``, as TFRecord uses it (the core's hardware CRC)."""
    return int(_core_crc32c(data))


def masked_crc32c(data: Union[bytes, bytearray, memoryview]) -> int:
    """TFRecord's masked CRC: ``((c >> 15) | (c << 17)) + 0xa282ead8`` (mod 2^32)."""
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


# -- TFRecord framing -------------------------------------------------------------------------


def _read_upto(f: Any, n: int) -> bytes:
    """Up to ``n`` bytes, read in bounded pieces (``f.read(n)`` would allocate ``n`` up front)."""
    if n <= _READ_PIECE:
        return bytes(f.read(n))
    parts = []
    left = n
    while left:
        piece = f.read(min(left, _READ_PIECE))
        if not piece:
            break
        parts.append(piece)
        left -= len(piece)
    return b"".join(parts)


def read_records(
    path: Union[str, Path],
    *,
    verify_crc: bool = True,
    max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
) -> Iterator[bytes]:
    """Yields the records of a TFRecord file (plain or GZIP) in order.

    Args:
        path: The file.
        verify_crc: Check the length and data CRCs.
        max_record_bytes: Largest record accepted (default 1 GiB). For plain files a record
            must also fit in what is left of the file; both are checked before reading it.

    Raises:
        TFRecordError: a truncated header or record, a length/data CRC mismatch, or a length
            over the limit (the message names the file, the record number, its byte offset
            and the claimed length).
    """
    if isinstance(max_record_bytes, bool) or not isinstance(max_record_bytes, int):
        raise TypeError(f"max_record_bytes must be an int, got {max_record_bytes!r}")
    path = Path(path)
    try:
        raw = open_regular(path, TFRecordError)
    except OSError as exc:
        raise TFRecordError(f"{path}: cannot open: {exc}") from None
    with raw:
        magic = raw.read(2)
        raw.seek(0)
        compressed = magic == b"\x1f\x8b"
        f: Any = gzip.GzipFile(fileobj=raw) if compressed else raw
        file_size = None if compressed else os.fstat(raw.fileno()).st_size
        offset = 0
        index = 0
        while True:
            try:
                header = f.read(12)
            except (OSError, EOFError, zlib.error) as exc:  # zlib.error: corrupt gzip
                raise TFRecordError(f"{path}: record {index} at byte {offset}: {exc}") from None
            if not header:
                return
            if len(header) < 12:
                raise TFRecordError(
                    f"{path}: record {index} at byte {offset}: truncated header "
                    f"({len(header)} of 12 bytes)"
                )
            (length,) = struct.unpack("<Q", header[:8])
            (len_crc,) = struct.unpack("<I", header[8:])
            if verify_crc and masked_crc32c(header[:8]) != len_crc:
                raise TFRecordError(
                    f"{path}: record {index} at byte {offset}: length CRC mismatch (corrupt "
                    "file or not a TFRecord file)"
                )
            if length > max_record_bytes:
                raise TFRecordError(
                    f"{path}: record {index} at byte {offset}: length field claims {length} "
                    f"bytes, more than max_record_bytes={max_record_bytes} (corrupt file? "
                    "pass a larger max_record_bytes for genuinely huge records)"
                )
            if file_size is not None and offset + 12 + length + 4 > file_size:
                raise TFRecordError(
                    f"{path}: record {index} at byte {offset}: truncated record (the length "
                    f"field claims {length} bytes, only {max(file_size - offset - 16, 0)} "
                    f"remain in the {file_size}-byte file)"
                )
            try:
                body = _read_upto(f, length + 4)
            except (OSError, EOFError, zlib.error) as exc:  # zlib.error: corrupt gzip
                raise TFRecordError(f"{path}: record {index} at byte {offset}: {exc}") from None
            if len(body) < length + 4:
                raise TFRecordError(
                    f"{path}: record {index} at byte {offset}: truncated record "
                    f"({len(body)} of {length + 4} bytes after the header)"
                )
            data = body[:length]
            if verify_crc:
                (data_crc,) = struct.unpack("<I", body[length:])
                if masked_crc32c(data) != data_crc:
                    raise TFRecordError(
                        f"{path}: record {index} at byte {offset}: data CRC mismatch"
                    )
            yield data
            offset += 12 + length + 4
            index += 1


# -- protobuf wire format ----------------------------------------------------------------------


def _varint(buf: memoryview, pos: int, end: int) -> Tuple[int, int]:
    result = 0
    shift = 0
    while True:
        if pos >= end:
            raise ProtoError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise ProtoError("varint longer than 10 bytes")


def _fields(buf: memoryview, start: int, end: int) -> Iterator[Tuple[int, int, int, int]]:
    """Yields ``(field number, wire type, a, b)``: for wire type 0, ``a`` is the value; for
    1, 2 and 5, ``buf[a:b]`` is the payload."""
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos, end)
        field, wire = key >> 3, key & 7
        if field == 0:
            raise ProtoError("field number 0")
        if wire == 0:
            value, pos = _varint(buf, pos, end)
            yield field, 0, value, pos
        elif wire == 1:
            if pos + 8 > end:
                raise ProtoError(f"truncated fixed64 (field {field})")
            yield field, 1, pos, pos + 8
            pos += 8
        elif wire == 2:
            n, pos = _varint(buf, pos, end)
            if pos + n > end:
                raise ProtoError(f"truncated length-delimited field {field} ({n} bytes)")
            yield field, 2, pos, pos + n
            pos += n
        elif wire == 5:
            if pos + 4 > end:
                raise ProtoError(f"truncated fixed32 (field {field})")
            yield field, 5, pos, pos + 4
            pos += 4
        else:
            raise ProtoError(f"unsupported wire type {wire} (field {field})")


def _packed_varints(data: memoryview) -> np.ndarray:
    b = np.frombuffer(data, dtype=np.uint8)
    if b.size == 0:
        return np.zeros(0, dtype=np.int64)
    if b[-1] & 0x80:
        raise ProtoError("truncated packed varint")
    cont = b >= 0x80
    if not cont.any():
        return b.astype(np.int64)
    end_idx = np.flatnonzero(~cont)
    starts = np.concatenate(([0], end_idx[:-1] + 1))
    lengths = end_idx - starts + 1
    if lengths.max() > 10:
        raise ProtoError("varint longer than 10 bytes")
    pos = np.arange(b.size) - np.repeat(starts, lengths)
    vals = (b & 0x7F).astype(np.uint64) << (7 * pos).astype(np.uint64)
    return np.bitwise_or.reduceat(vals, starts).view(np.int64)


class RawFeature:
    """One undecoded ``tf.train.Feature``: ``kind`` is ``"bytes_list"``, ``"float_list"``,
    ``"int64_list"`` or ``"empty"``; :meth:`values` decodes it."""

    __slots__ = ("kind", "_buf", "_start", "_end")
    _KINDS = {1: "bytes_list", 2: "float_list", 3: "int64_list"}

    def __init__(self, buf: memoryview, start: int, end: int) -> None:
        self.kind = "empty"
        self._buf, self._start, self._end = buf, start, end
        for field, wire, a, b in _fields(buf, start, end):
            if field in self._KINDS and wire == 2:
                self.kind = self._KINDS[field]  # oneof: the last one wins
                self._start, self._end = a, b

    def values(self) -> Union[np.ndarray, List[bytes]]:
        """float32 array, int64 array, or list of bytes (empty feature: empty float array)."""
        buf, start, end = self._buf, self._start, self._end
        if self.kind == "empty":
            return np.zeros(0, dtype=np.float32)
        if self.kind == "bytes_list":
            return [bytes(buf[a:b]) for f, w, a, b in _fields(buf, start, end) if f == 1 and w == 2]
        parts: List[np.ndarray] = []
        for field, wire, a, b in _fields(buf, start, end):
            if field != 1:
                continue
            if self.kind == "float_list":
                if wire == 2:
                    if (b - a) % 4:
                        raise ProtoError(f"packed float_list of {b - a} bytes")
                    parts.append(np.frombuffer(buf[a:b], dtype="<f4"))
                elif wire == 5:
                    parts.append(np.frombuffer(buf[a:b], dtype="<f4"))
                else:
                    raise ProtoError(f"float_list value with wire type {wire}")
            else:
                if wire == 2:
                    parts.append(_packed_varints(buf[a:b]))
                elif wire == 0:
                    parts.append(np.array([a], dtype=np.uint64).view(np.int64))
                else:
                    raise ProtoError(f"int64_list value with wire type {wire}")
        if not parts:
            return np.zeros(0, dtype=np.float32 if self.kind == "float_list" else np.int64)
        out = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return out.astype(np.float32 if self.kind == "float_list" else np.int64, copy=False)

    def __len__(self) -> int:
        v = self.values()
        return len(v)

    def __repr__(self) -> str:
        return f"RawFeature({self.kind}, {self._end - self._start} bytes)"


def _features_map(buf: memoryview, start: int, end: int) -> Dict[str, RawFeature]:
    """Decodes a ``Features`` message (map<string, Feature>, field 1)."""
    out: Dict[str, RawFeature] = {}
    for field, wire, a, b in _fields(buf, start, end):
        if field != 1 or wire != 2:
            continue
        key: Optional[str] = None
        value = (a, a)
        for f2, w2, a2, b2 in _fields(buf, a, b):
            if f2 == 1 and w2 == 2:
                try:
                    key = bytes(buf[a2:b2]).decode("utf-8")
                except UnicodeDecodeError:
                    raise ProtoError("feature name is not UTF-8") from None
            elif f2 == 2 and w2 == 2:
                value = (a2, b2)
        if key is None:
            raise ProtoError("map entry without a key")
        out[key] = RawFeature(buf, *value)
    return out


def parse_example(data: Union[bytes, memoryview]) -> Dict[str, RawFeature]:
    """The feature map of a serialized ``tf.train.Example``."""
    buf = memoryview(data)
    out: Dict[str, RawFeature] = {}
    for field, wire, a, b in _fields(buf, 0, len(buf)):
        if field == 1 and wire == 2:
            out.update(_features_map(buf, a, b))
    return out


def parse_sequence_example(
    data: Union[bytes, memoryview],
) -> Tuple[Dict[str, RawFeature], Dict[str, List[RawFeature]]]:
    """``(context, feature_lists)`` of a serialized ``tf.train.SequenceExample``."""
    buf = memoryview(data)
    context: Dict[str, RawFeature] = {}
    lists: Dict[str, List[RawFeature]] = {}
    for field, wire, a, b in _fields(buf, 0, len(buf)):
        if wire != 2:
            continue
        if field == 1:
            context.update(_features_map(buf, a, b))
        elif field == 2:
            for f2, w2, a2, b2 in _fields(buf, a, b):  # FeatureLists: map entries, field 1
                if f2 != 1 or w2 != 2:
                    continue
                key: Optional[str] = None
                items: List[RawFeature] = []
                for f3, w3, a3, b3 in _fields(buf, a2, b2):
                    if f3 == 1 and w3 == 2:
                        key = bytes(buf[a3:b3]).decode("utf-8", errors="replace")
                    elif f3 == 2 and w3 == 2:  # FeatureList: repeated Feature, field 1
                        items = [
                            RawFeature(buf, a4, b4)
                            for f4, w4, a4, b4 in _fields(buf, a3, b3)
                            if f4 == 1 and w4 == 2
                        ]
                if key is None:
                    raise ProtoError("feature_lists entry without a key")
                lists[key] = items
    return context, lists


class Record:
    """A parsed record: ``features`` (Example features or SequenceExample context) and
    ``feature_lists`` (empty for an Example)."""

    __slots__ = ("features", "feature_lists", "kind")

    def __init__(
        self,
        kind: str,
        features: Dict[str, RawFeature],
        feature_lists: Dict[str, List[RawFeature]],
    ) -> None:
        self.kind = kind
        self.features = features
        self.feature_lists = feature_lists


def parse_record(data: Union[bytes, memoryview]) -> Record:
    """Parses an ``Example`` or a ``SequenceExample`` (told apart by field 2,
    ``feature_lists``; a SequenceExample with only a context reads as an Example, which it
    then equals)."""
    buf = memoryview(data)
    has_lists = any(f == 2 and w == 2 for f, w, _, _ in _fields(buf, 0, len(buf)))
    if has_lists:
        ctx, lists = parse_sequence_example(buf)
        return Record("sequence_example", ctx, lists)
    return Record("example", parse_example(buf), {})
