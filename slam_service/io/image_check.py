"""What an encoded PNG or JPEG image declares about itself, and whether its container is whole, read
without decoding it (DESIGN.md, "Process model": the API process never decodes an image).

- :func:`image_header` (:func:`png_header`, :func:`jpeg_header`): width, height, channels and bit depth
  from the PNG ``IHDR`` chunk or the JPEG ``SOF`` segment, near the start of the file;
- :func:`check_image` (:func:`check_png`, :func:`check_jpeg`): the header, then a walk of the whole
  container: every PNG chunk with its CRC up to ``IEND`` (PNG specification, 5.3), or every JPEG marker
  segment and entropy-coded scan from ``SOI`` to ``EOI`` (ITU T.81, Annex B). A truncated or corrupted
  file fails here, before it is acknowledged, instead of in a worker's decoder. The pixel data is never
  inflated or decoded: a file that passes can still fail to decode (a corrupt zlib stream with valid
  CRCs), which the worker reports.

Both walks run at C speed where the bytes are many (``zlib.crc32``, a regular expression over the scan
data) and are bounded in the number of chunks or segments they visit.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass
from typing import Final, Literal


class ImageHeaderError(ValueError):
    """Bytes that are not a PNG or JPEG image with a readable header (the message says where it broke)."""


@dataclass(frozen=True)
class ImageHeader:
    """What an encoded image declares about itself, read without decoding it."""

    format: Literal["png", "jpeg"]
    width: int
    height: int
    channels: int  # samples per pixel in the file: PNG channels (a palette index is 1), JPEG components
    bit_depth: int  # bits per sample (a JPEG's precision)

    @property
    def pixels(self) -> int:
        return self.width * self.height


PNG_SIGNATURE: Final = b"\x89PNG\r\n\x1a\n"
# PNG colour type -> (allowed bit depths, channels): PNG specification, 11.2.2 (IHDR).
_PNG_COLOUR: Final = {
    0: ((1, 2, 4, 8, 16), 1),  # greyscale
    2: ((8, 16), 3),  # truecolour
    3: ((1, 2, 4, 8), 1),  # indexed: one palette index per pixel
    4: ((8, 16), 2),  # greyscale with alpha
    6: ((8, 16), 4),  # truecolour with alpha
}
_PNG_MAX_SIDE: Final = 2**31 - 1
# JPEG start-of-frame markers (ITU T.81, Table B.1): every SOFn except DHT (C4), JPG (C8), DAC (CC).
_JPEG_SOF: Final = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
# Markers without a length field: TEM, RST0-7, SOI (T.81, B.1.1.3).
_JPEG_STANDALONE: Final = frozenset({0x01, *range(0xD0, 0xD9)})
# Bounds the walk (this runs on the event loop): real files have a few dozen segments before SOFn.
_JPEG_MAX_SEGMENTS: Final = 4096
_NOT_FILL: Final = re.compile(rb"[^\xff]")


def png_header(data: bytes) -> ImageHeader:
    """The IHDR chunk of a PNG (the first chunk, 13 bytes, CRC checked)."""
    if not data.startswith(PNG_SIGNATURE):
        raise ImageHeaderError("not a PNG (bad signature)")
    if len(data) < 33:
        raise ImageHeaderError(f"PNG truncated in its IHDR chunk ({len(data)} bytes)")
    length, ctype = struct.unpack(">I4s", data[8:16])
    if ctype != b"IHDR" or length != 13:
        raise ImageHeaderError(
            f"PNG does not start with a 13-byte IHDR chunk (found {ctype!r}, {length} bytes)"
        )
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", data[16:29])
    (crc,) = struct.unpack(">I", data[29:33])
    if zlib.crc32(data[12:29]) != crc:
        raise ImageHeaderError("PNG IHDR chunk fails its CRC check")
    if not (1 <= width <= _PNG_MAX_SIDE and 1 <= height <= _PNG_MAX_SIDE):
        raise ImageHeaderError(f"PNG size {width}x{height} is invalid (sides are 1 to 2^31-1)")
    if colour not in _PNG_COLOUR or depth not in _PNG_COLOUR[colour][0]:
        raise ImageHeaderError(f"PNG colour type {colour} with bit depth {depth} is invalid")
    if compression != 0 or filtering != 0 or interlace not in (0, 1):
        raise ImageHeaderError(
            f"PNG compression {compression} / filter {filtering} / interlace {interlace} method is invalid"
        )
    return ImageHeader("png", width, height, _PNG_COLOUR[colour][1], depth)


def jpeg_header(data: bytes) -> ImageHeader:
    """The first SOFn segment of a JPEG, walking the marker segments from SOI (T.81, Annex B)."""
    if not data.startswith(b"\xff\xd8"):
        raise ImageHeaderError("not a JPEG (no SOI marker)")
    n, i, segments = len(data), 2, 0
    while True:
        if i >= n:
            raise ImageHeaderError(f"JPEG ends at byte {n} before a start-of-frame segment")
        if data[i] != 0xFF:
            raise ImageHeaderError(f"JPEG: expected a marker at byte {i}, found 0x{data[i]:02x}")
        segments += 1
        if segments > _JPEG_MAX_SEGMENTS:
            raise ImageHeaderError(
                f"JPEG has more than {_JPEG_MAX_SEGMENTS} segments before its frame header"
            )
        fill_end = _NOT_FILL.search(data, i)  # any number of 0xFF fill bytes (B.1.1.2), skipped at C speed
        if fill_end is None:
            raise ImageHeaderError(f"JPEG ends at byte {n} inside a marker")
        i = fill_end.start()
        marker = data[i]
        i += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker == 0xD9:
            raise ImageHeaderError("JPEG ends (EOI) before a start-of-frame segment")
        if marker == 0xDA:
            raise ImageHeaderError("JPEG: start of scan before any start-of-frame segment")
        if i + 2 > n:
            raise ImageHeaderError(f"JPEG truncated in the length of marker 0x{marker:02x} at byte {i}")
        (length,) = struct.unpack(">H", data[i : i + 2])
        if length < 2:
            raise ImageHeaderError(f"JPEG segment 0x{marker:02x} at byte {i} has an invalid length {length}")
        if marker in _JPEG_SOF:
            if length < 8 or i + 8 > n:
                raise ImageHeaderError(f"JPEG start-of-frame segment at byte {i} is truncated")
            precision, height, width, components = struct.unpack(">BHHB", data[i + 2 : i + 8])
            if height == 0:
                raise ImageHeaderError("JPEG height 0 (defined later by a DNL marker) is not supported")
            if width == 0:
                raise ImageHeaderError("JPEG width is 0")
            if components not in (1, 3, 4):
                raise ImageHeaderError(f"JPEG has {components} components (1, 3 or 4 are decodable)")
            return ImageHeader("jpeg", width, height, components, precision)
        i += length


def image_header(data: bytes) -> ImageHeader:
    """The header of a PNG or JPEG image, by its magic number (anything else: :class:`ImageHeaderError`)."""
    if data.startswith(PNG_SIGNATURE):
        return png_header(data)
    if data.startswith(b"\xff\xd8"):
        return jpeg_header(data)
    raise ImageHeaderError("not a PNG or JPEG image (unknown signature)")


# ------------------------------------------------------------------------------------ whole files
# Every chunk is 12 bytes or more; libpng writes 8 KiB IDAT chunks, so a real image has a few thousand.
_PNG_MAX_CHUNKS: Final = 65_536
_PNG_MAX_CHUNK: Final = 2**31 - 1  # PNG specification, 5.3: a chunk's length is below 2^31
# Critical chunks (upper-case first letter) a decoder must understand; any other critical one fails it.
_PNG_CRITICAL: Final = frozenset({b"IHDR", b"PLTE", b"IDAT", b"IEND"})
_PNG_CHUNK_TYPE: Final = re.compile(rb"[A-Za-z]{4}")
# In a JPEG scan, 0xFF is followed by 0x00 (a stuffed byte) or RST0-7; anything else (fill 0xFF bytes
# aside) is the next marker (T.81, B.1.1.2 and B.1.1.5).
_JPEG_SCAN_END: Final = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def check_png(data: bytes) -> ImageHeader:
    """The header of a PNG whose chunks are whole up to ``IEND``: lengths, CRCs, at least one ``IDAT``, a
    ``PLTE`` before the pixels of a palette image, no unknown critical chunk. Bytes after ``IEND`` are
    ignored, as decoders ignore them."""
    header = png_header(data)
    view = memoryview(data)
    n, i, chunks = len(data), 8, 0
    palette = data[25] == 3  # IHDR's colour type
    seen: set[bytes] = set()
    last = b""
    while True:
        if i + 12 > n:
            raise ImageHeaderError(f"PNG truncated at byte {n}: no IEND chunk (the file is cut short)")
        chunks += 1
        if chunks > _PNG_MAX_CHUNKS:
            raise ImageHeaderError(f"PNG has more than {_PNG_MAX_CHUNKS} chunks")
        length, ctype = struct.unpack(">I4s", view[i : i + 8])
        name = ctype.decode("latin-1")
        if not _PNG_CHUNK_TYPE.fullmatch(ctype):
            raise ImageHeaderError(f"PNG chunk at byte {i} has an invalid type {ctype!r}")
        if length > _PNG_MAX_CHUNK:
            raise ImageHeaderError(f"PNG chunk {name} at byte {i} has an invalid length {length}")
        end = i + 12 + length
        if end > n:
            raise ImageHeaderError(
                f"PNG truncated in its {name} chunk at byte {i} ({length} data bytes declared, "
                f"{max(n - i - 12, 0)} present)"
            )
        (crc,) = struct.unpack(">I", view[end - 4 : end])
        if zlib.crc32(view[i + 4 : end - 4]) != crc:
            raise ImageHeaderError(f"PNG chunk {name} at byte {i} fails its CRC check (corrupted)")
        if ctype[0:1].isupper() and ctype not in _PNG_CRITICAL:
            raise ImageHeaderError(f"PNG has an unknown critical chunk {name} at byte {i}")
        if ctype == b"IHDR" and i != 8:
            raise ImageHeaderError(f"PNG has a second IHDR chunk at byte {i}")
        if ctype == b"IDAT" and b"IDAT" in seen and last != b"IDAT":
            raise ImageHeaderError(f"PNG IDAT chunks are not consecutive (another one at byte {i})")
        if ctype == b"IEND":
            if b"IDAT" not in seen:
                raise ImageHeaderError("PNG has no IDAT chunk (no pixel data)")
            return header
        if ctype == b"IDAT" and palette and b"PLTE" not in seen:
            raise ImageHeaderError("PNG palette image has no PLTE chunk before its pixel data")
        seen.add(ctype)
        last = ctype
        i = end


def check_jpeg(data: bytes) -> ImageHeader:
    """The header of a JPEG whose marker segments and scans are whole from ``SOI`` to ``EOI``: a frame
    header, then at least one scan, each segment within the file. Bytes after ``EOI`` are ignored."""
    header = jpeg_header(data)
    n, i, segments, scans = len(data), 2, 0, 0
    frame = False
    while True:
        if i >= n:
            where = "in a scan's data" if scans else "before its first scan"
            raise ImageHeaderError(
                f"JPEG truncated at byte {n} {where}: no EOI marker (the file is cut short)"
            )
        if data[i] != 0xFF:
            raise ImageHeaderError(f"JPEG: expected a marker at byte {i}, found 0x{data[i]:02x}")
        segments += 1
        if segments > _JPEG_MAX_SEGMENTS:
            raise ImageHeaderError(f"JPEG has more than {_JPEG_MAX_SEGMENTS} marker segments")
        fill_end = _NOT_FILL.search(data, i)
        if fill_end is None:
            raise ImageHeaderError(f"JPEG truncated at byte {n} inside a marker: no EOI marker")
        i = fill_end.start()
        marker = data[i]
        i += 1
        if marker == 0xD9:
            if not scans:
                raise ImageHeaderError("JPEG ends (EOI) before any scan: it has no image data")
            return header
        if marker in _JPEG_STANDALONE:
            continue
        if i + 2 > n:
            raise ImageHeaderError(f"JPEG truncated in the length of marker 0x{marker:02x} at byte {i}")
        (length,) = struct.unpack(">H", data[i : i + 2])
        if length < 2 or i + length > n:
            raise ImageHeaderError(
                f"JPEG segment 0x{marker:02x} at byte {i} is truncated or has an invalid length {length}"
            )
        frame = frame or marker in _JPEG_SOF
        i += length
        if marker == 0xDA:
            if not frame:
                raise ImageHeaderError("JPEG: start of scan before any start-of-frame segment")
            scans += 1
            scan_end = _JPEG_SCAN_END.search(data, i)
            if scan_end is None:
                raise ImageHeaderError(
                    f"JPEG truncated at byte {n} in the data of scan {scans}: no EOI marker (the file is cut "
                    "short)"
                )
            i = scan_end.start()


def check_image(data: bytes) -> ImageHeader:
    """The header of a whole PNG or JPEG image (module docstring); :class:`ImageHeaderError` otherwise."""
    if data.startswith(PNG_SIGNATURE):
        return check_png(data)
    if data.startswith(b"\xff\xd8"):
        return check_jpeg(data)
    raise ImageHeaderError("not a PNG or JPEG image (unknown signature)")
