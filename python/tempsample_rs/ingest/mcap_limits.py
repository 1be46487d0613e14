"""Size checks for MCAP files, run before a reader allocates anything a length field claims.

An MCAP file is the 8-byte magic ``\\x89MCAP0\\r\\n``, then records of ``opcode: u8``,
``length: u64`` (little-endian) and ``length`` bytes of content, up to the Footer record and a
closing magic (https://mcap.dev/spec). Readers allocate what length fields say: the record
length itself, and inside records the ``u32``-prefixed strings and byte arrays, the ``u64``
``records`` of a Chunk and ``data`` of an Attachment, and a Chunk's ``uncompressed_size``
(the buffer its decompression fills). A corrupt or hostile file can claim terabytes in any of
them. :func:`check_mcap_record_sizes` walks the framing with seeks and small reads only,
checks every such length against the bytes that are really there (and against
``max_record_bytes``), and raises :class:`McapSizeError` naming the file, the offset, the
record and the claimed length. Records inside chunks are walked too: a compressed chunk
(``lz4``, ``zstd``) is decompressed with a bound, stopping at ``uncompressed_size + 1`` bytes,
so a chunk that inflates past what it declares is refused before the excess is made.

Integrity: with ``validate_crcs`` (the default) every chunk's ``uncompressed_crc`` and the
DataEnd record's ``data_section_crc`` are checked (a zero CRC means "not computed", as the spec
says); a mismatch raises :class:`McapCrcError`.

Call it before handing a file to ``mcap.reader``::

    check_mcap_record_sizes(path, max_record_bytes=1 << 30)
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from pathlib import Path
from typing import Any, Dict, Tuple, Union

from tempsample_rs.errors import IngestError
from tempsample_rs.jsonfile import open_regular

__all__ = [
    "DEFAULT_MAX_RECORD_BYTES",
    "MCAP_MAGIC",
    "McapCrcError",
    "McapSizeError",
    "check_mcap_record_sizes",
]

#: The bytes every MCAP file starts and ends with.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Default largest record (and decompressed chunk) accepted.
DEFAULT_MAX_RECORD_BYTES = 1 << 30

_NAMES = {
    0x01: "Header",
    0x02: "Footer",
    0x03: "Schema",
    0x04: "Channel",
    0x05: "Message",
    0x06: "Chunk",
    0x07: "MessageIndex",
    0x08: "ChunkIndex",
    0x09: "Attachment",
    0x0A: "AttachmentIndex",
    0x0B: "Statistics",
    0x0C: "Metadata",
    0x0D: "MetadataIndex",
    0x0E: "SummaryOffset",
    0x0F: "DataEnd",
}

# Field layouts (after the record header), as the spec and mcap's records.py read them:
# fixed ints, "str" (u32 length + bytes), "b4" / "b8" (u32 / u64 length + bytes), "smap"
# (u32 byte length of string -> string entries), "fixed" (u32 byte length of fixed entries).
# Message: 22 fixed bytes, then data to the end of the record. Chunk is handled apart.
_LAYOUTS: Dict[int, Tuple[Any, ...]] = {
    0x01: ("str", "str"),
    0x02: (8, 8, 4),
    0x03: (2, "str", "str", "b4"),
    0x04: (2, 2, "str", "str", "smap"),
    0x05: (2, 4, 8, 8),
    0x07: (2, "fixed"),
    0x08: (8, 8, 8, 8, "fixed", 8, "str", 8, 8),
    0x09: (8, 8, "str", "str", "b8", 4),
    0x0A: (8, 8, 8, 8, 8, "str", "str"),
    0x0B: (8, 2, 4, 4, 4, 4, 8, 8, "fixed"),
    0x0C: ("str", "smap"),
    0x0D: (8, 8, "str"),
    0x0E: (1, 8, 8),
    0x0F: (4,),
}


class McapSizeError(IngestError):
    """An MCAP length field that claims more bytes than the file holds or the limit allows."""


class McapCrcError(IngestError):
    """An MCAP chunk or data section whose CRC-32 differs from the one the file records."""


def _inflate(compression: bytes, data: bytes, size: int) -> bytes:
    """Decompresses a chunk's records, producing at most ``size + 1`` bytes."""
    if compression == b"lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    if compression == b"zstd":
        import zstandard

        with zstandard.ZstdDecompressor().stream_reader(io.BytesIO(data)) as r:
            out = bytearray()
            while len(out) <= size:
                piece = r.read(size + 1 - len(out))
                if not piece:
                    break
                out += piece
            return bytes(out)
    raise ValueError(f"unsupported chunk compression {compression!r} (supported: lz4, zstd)")


def _crc_of(f: Any, start: int, end: int) -> int:
    crc = 0
    f.seek(start)
    left = end - start
    while left > 0:
        piece = f.read(min(left, 1 << 20))
        if not piece:
            break
        crc = zlib.crc32(piece, crc)
        left -= len(piece)
    return crc


class _Walker:
    def __init__(
        self,
        path: Path,
        f: Any,
        size: int,
        limit: int,
        allow_truncated: bool,
        validate_crcs: bool = True,
        base: int = 0,
    ) -> None:
        self.path, self.f, self.size, self.limit = path, f, size, limit
        self.allow_truncated = allow_truncated
        self.validate_crcs = validate_crcs
        self.base = base  # where a decompressed chunk's records sit in the file (messages)
        self.records = 0
        self.chunks = 0
        self.crcs_checked = 0

    def fail(self, offset: int, what: str) -> McapSizeError:
        where = f"byte {offset}" if not self.base else f"chunk at byte {self.base}, offset {offset}"
        return McapSizeError(f"{self.path}: {where}: {what}")

    def read(self, at: int, n: int, end: int, what: str) -> bytes:
        if at + n > end:
            raise self.fail(at, f"{what}: needs {n} bytes, the enclosing record ends at {end}")
        self.f.seek(at)
        data = self.f.read(n)
        if len(data) != n:
            raise self.fail(at, f"{what}: file ends after {len(data)} of {n} bytes")
        return bytes(data)

    def claim(self, at: int, length: int, end: int, what: str) -> None:
        """A length field at ``at`` claiming ``length`` bytes that must end by ``end``."""
        if length > self.limit:
            raise self.fail(
                at,
                f"{what} claims {length} bytes, more than max_record_bytes={self.limit}",
            )
        if length > end - at:
            raise self.fail(
                at,
                f"{what} claims {length} bytes, but only {max(end - at, 0)} remain in its "
                f"{'record' if end < self.size else 'file'} (truncated or corrupt)",
            )

    def fields(self, opcode: int, start: int, end: int, name: str) -> None:
        layout = _LAYOUTS.get(opcode)
        if layout is None:
            return  # unknown records are skipped by length, which is already checked
        at = start
        for i, field in enumerate(layout):
            what = f"{name} field {i}"
            if isinstance(field, int):
                if at + field > end:
                    raise self.fail(at, f"{what}: record too short ({end - start} bytes)")
                at += field
                continue
            width = 8 if field == "b8" else 4
            (n,) = struct.unpack("<Q" if width == 8 else "<I", self.read(at, width, end, what))
            at += width
            self.claim(at, n, end, f"{what} (length-prefixed, at byte {at - width})")
            if field == "smap":
                self.string_map(at, at + n, what)
            at += n

    def string_map(self, start: int, end: int, what: str) -> None:
        at = start
        while at < end:
            (n,) = struct.unpack("<I", self.read(at, 4, end, f"{what} entry"))
            self.claim(at + 4, n, end, f"{what} string (at byte {at})")
            at += 4 + n

    def chunk(self, start: int, end: int) -> None:
        self.chunks += 1
        head = self.read(start, 28, end, "Chunk header")
        uncompressed, crc = struct.unpack_from("<QI", head, 16)
        if uncompressed > self.limit:
            raise self.fail(
                start + 16,
                f"Chunk uncompressed_size claims {uncompressed} bytes, more than "
                f"max_record_bytes={self.limit}",
            )
        at = start + 28
        (n,) = struct.unpack("<I", self.read(at, 4, end, "Chunk compression"))
        self.claim(at + 4, n, end, f"Chunk compression name (at byte {at})")
        compression = self.read(at + 4, n, end, "Chunk compression")
        at += 4 + n
        (m,) = struct.unpack("<Q", self.read(at, 8, end, "Chunk records length"))
        self.claim(at + 8, m, end, f"Chunk records (length at byte {at})")
        at += 8
        if compression == b"":
            if m > uncompressed and uncompressed:
                raise self.fail(
                    at,
                    f"uncompressed Chunk holds {m} bytes of records but uncompressed_size "
                    f"says {uncompressed}",
                )
            if self.validate_crcs and crc:
                self.check_crc(crc, _crc_of(self.f, at, at + m), f"Chunk at byte {start - 9}")
            self.walk(at, at + m, inside_chunk=True)
            return
        try:
            records = _inflate(compression, self.read(at, m, end, "Chunk records"), uncompressed)
        except ValueError as exc:
            raise self.fail(at, f"Chunk: {exc}") from None
        except Exception as exc:  # lz4 / zstandard raise their own error types
            raise self.fail(at, f"Chunk: cannot decompress ({type(exc).__name__}: {exc})") from None
        if len(records) != uncompressed:
            more = "more than" if len(records) > uncompressed else "only"
            raise self.fail(
                at,
                f"{compression.decode(errors='replace')} Chunk decompresses to {more} "
                f"{len(records)} bytes, but uncompressed_size says {uncompressed}",
            )
        if self.validate_crcs and crc:
            self.check_crc(crc, zlib.crc32(records), f"Chunk at byte {start - 9}")
        inner = _Walker(
            self.path, io.BytesIO(records), len(records), self.limit, False, False, base=start - 9
        )
        inner.walk(0, len(records), inside_chunk=True)
        self.records += inner.records

    def check_crc(self, want: int, got: int, what: str) -> None:
        self.crcs_checked += 1
        if want != got:
            raise McapCrcError(
                f"{self.path}: {what}: CRC-32 is {got:08x}, the file records {want:08x} "
                "(corrupt data; --no-crc-check skips this check, unsafe)"
            )

    def walk(self, start: int, end: int, inside_chunk: bool) -> Tuple[int, bool, bool]:
        """Walks records in ``[start, end)``; returns (position, saw footer, truncated)."""
        at = start
        while at < end:
            if end - at < 9:
                return at, False, True
            opcode, length = struct.unpack("<BQ", self.read(at, 9, end, "record header"))
            name = _NAMES.get(opcode, f"opcode 0x{opcode:02x}")
            body = at + 9
            if length > self.limit:
                raise self.fail(
                    at,
                    f"{name} record claims {length} bytes, more than max_record_bytes={self.limit}",
                )
            if length > end - body:
                if not inside_chunk and self.allow_truncated:
                    return at, False, True
                where = "chunk" if inside_chunk else f"{self.size}-byte file"
                raise self.fail(
                    at,
                    f"{name} record claims {length} bytes, but only {end - body} remain in "
                    f"the {where} (truncated or corrupt)",
                )
            self.records += 1
            if opcode == 0x06 and not inside_chunk:
                self.chunk(body, body + length)
            elif opcode == 0x05:
                if length < 22:
                    raise self.fail(at, f"Message record of {length} bytes (needs >= 22)")
            else:
                self.fields(opcode, body, body + length, f"{name} record at byte {at}")
            at = body + length
            if opcode == 0x0F and not inside_chunk and self.validate_crcs and length >= 4:
                (want,) = struct.unpack("<I", self.read(body, 4, body + length, "DataEnd"))
                if want:
                    self.check_crc(want, _crc_of(self.f, 0, body - 9), "data section")
            if opcode == 0x02 and not inside_chunk:
                return at, True, False
        return at, False, False


def check_mcap_record_sizes(
    path: Union[str, os.PathLike[str]],
    max_record_bytes: int = DEFAULT_MAX_RECORD_BYTES,
    *,
    allow_truncated: bool = False,
    validate_crcs: bool = True,
) -> Dict[str, Any]:
    """Checks every length field of the MCAP file at ``path`` before anything reads it.

    Args:
        path: The ``.mcap`` file.
        max_record_bytes: Largest record, length-prefixed field, or decompressed chunk
            accepted (default 1 GiB).
        allow_truncated: Accept a file that ends inside its last top-level record (a
            recording cut off by a crash) as long as that record's claimed length is within
            ``max_record_bytes``; the result then says ``truncated``.

    Returns:
        ``{"records": int, "chunks": int, "bytes_checked": int, "footer": bool,
        "truncated": bool, "truncated_inside_record": bool, "crcs_checked": int}``
        (``truncated`` without ``truncated_inside_record``: the file ends at a record boundary
        without a Footer, as a recorder killed between writes leaves it).

    Raises:
        McapSizeError (an :class:`~tempsample_rs.IngestError`): a length that exceeds the
            limit or the bytes left in the file / record, or a file that is not MCAP; the
            message names the file, the byte offset, the record and the claimed length.
    """
    if isinstance(max_record_bytes, bool) or not isinstance(max_record_bytes, int):
        raise TypeError(f"max_record_bytes must be an int, got {max_record_bytes!r}")
    path = Path(path)
    try:
        f = open_regular(path, McapSizeError)
    except OSError as exc:
        raise McapSizeError(f"{path}: cannot open: {exc}") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            raise McapSizeError(f"{path}: byte 0: not an MCAP file (magic is {magic!r})")
        w = _Walker(path, f, size, max_record_bytes, bool(allow_truncated), bool(validate_crcs))
        at, footer, truncated = w.walk(len(MCAP_MAGIC), size, inside_chunk=False)
        cut = truncated
        if footer:
            f.seek(at)
            tail = f.read(len(MCAP_MAGIC))
            if tail != MCAP_MAGIC:
                if not allow_truncated:
                    raise McapSizeError(
                        f"{path}: byte {at}: expected the closing magic after the Footer, "
                        f"found {tail!r}"
                    )
                truncated = True
            at += len(tail)
        elif truncated and not allow_truncated:
            raise McapSizeError(
                f"{path}: byte {at}: file ends inside a record header "
                f"({size - at} of 9 bytes) before the Footer"
            )
        elif not truncated:
            truncated = True  # no Footer: a recording that was never closed
            if not allow_truncated:
                raise McapSizeError(
                    f"{path}: byte {at}: file ends after {w.records} records without a Footer "
                    "(truncated recording; pass allow_truncated=True to accept it)"
                )
    return {
        "records": w.records,
        "chunks": w.chunks,
        "bytes_checked": at,
        "footer": footer,
        "truncated": truncated,
        "truncated_inside_record": cut,
        "crcs_checked": w.crcs_checked,
    }
