"""An independent reader of the segment record format (``service/segment.py``'s docstring), the oracle of
tests/service/test_segment.py and test_files.py."""

from __future__ import annotations

import json
import struct
import zlib


def parse_records(blob: bytes) -> list[dict[str, object]]:
    """The documented record format: magic, u32-be header length, JSON header, u32-be CRC-32 of the header,
    the parts' bytes in the header's order. Each record is its header's fields, ``live`` (magic SSF1, not
    the void SSFX), ``bytes`` (the parts) and ``end`` (the offset after it)."""
    out, at = [], 0
    while at < len(blob):
        magic, n = struct.unpack(">4sI", blob[at : at + 8])
        header = blob[at + 8 : at + 8 + n]
        (crc,) = struct.unpack(">I", blob[at + 8 + n : at + 12 + n])
        assert magic in (b"SSF1", b"SSFX") and crc == zlib.crc32(header)
        h = json.loads(header)
        at += 12 + n
        parts = {}
        for name, size in h["parts"]:
            parts[name] = blob[at : at + size]
            at += size
        out.append({"live": magic == b"SSF1", **h, "bytes": parts, "end": at})
    return out
