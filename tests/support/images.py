"""Encoded test images: random PNG / JPEG frames and hand-made PNG chunks and headers (for the image
checks of the API and of ``io.image_check``)."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

W, H = 64, 48


def png(h: int = H, w: int = W, channels: int = 1, dtype: type = np.uint8, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    shape = (h, w) if channels == 1 else (h, w, channels)
    img = rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def jpeg(h: int = H, w: int = W, channels: int = 3, progressive: bool = False, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, size=(h, w) if channels == 1 else (h, w, channels), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)])
    assert ok
    return buf.tobytes()


def chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def crafted_png(w: int, h: int, depth: int = 8, colour: int = 0) -> bytes:
    """A PNG header declaring w x h (no pixel data: the sniffer must not need any)."""
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def crafted_jpeg(w: int, h: int, components: int = 3, prefix: bytes = b"") -> bytes:
    sof = struct.pack(">HBHHB", 8 + 3 * components, 8, h, w, components)
    sof += b"".join(bytes([i + 1, 0x11, 0]) for i in range(components))
    return b"\xff\xd8" + prefix + b"\xff\xc0" + sof + b"\xff\xd9"
