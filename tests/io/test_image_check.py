"""slam_service.io.image_check: the header reader against Pillow's and OpenCV's readers (hypothesis),
crafted headers and fuzzed bytes; the whole-file walk against OpenCV's decoder (every image OpenCV and
Pillow write passes; every truncation and every flipped byte of a chunk fails, naming where), and bounds."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from slam_service.io.image_check import (
    ImageHeaderError,
    check_image,
    check_jpeg,
    check_png,
    image_header,
    jpeg_header,
    png_header,
)
from tests.support.images import chunk, crafted_jpeg, crafted_png, jpeg, png

FAST = settings(max_examples=200, deadline=None)


def decodes(data: bytes) -> bool:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is not None


# ------------------------------------------------------------------------------------- headers
PIL_CHANNELS = {
    "1": 1,
    "L": 1,
    "P": 1,
    "I": 1,
    "I;16": 1,
    "I;16B": 1,
    "LA": 2,
    "RGB": 3,
    "RGBA": 4,
    "CMYK": 4,
}


@FAST
@given(
    h=st.integers(1, 200),
    w=st.integers(1, 200),
    channels=st.sampled_from([1, 3, 4]),
    deep=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_png_headers_match_pillow_and_opencv(h: int, w: int, channels: int, deep: bool, seed: int) -> None:
    data = png(h, w, channels, np.uint16 if deep else np.uint8, seed)
    header = image_header(data)
    pil = Image.open(io.BytesIO(data))
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded is not None
    assert header.format == "png"
    assert (header.width, header.height) == pil.size == (decoded.shape[1], decoded.shape[0])
    assert header.channels == PIL_CHANNELS[pil.mode] == (1 if decoded.ndim == 2 else decoded.shape[2])
    assert header.bit_depth == decoded.dtype.itemsize * 8


@FAST
@given(
    h=st.integers(1, 200),
    w=st.integers(1, 200),
    grey=st.booleans(),
    progressive=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_jpeg_headers_match_pillow_and_opencv(
    h: int, w: int, grey: bool, progressive: bool, seed: int
) -> None:
    data = jpeg(h, w, 1 if grey else 3, progressive, seed)
    header = image_header(data)
    pil = Image.open(io.BytesIO(data))
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded is not None
    assert header.format == "jpeg" and header.bit_depth == 8
    assert (header.width, header.height) == pil.size == (decoded.shape[1], decoded.shape[0])
    assert header.channels == PIL_CHANNELS[pil.mode]


@pytest.mark.parametrize("mode", ["1", "L", "P", "LA", "RGB", "RGBA", "I;16"])
def test_pillow_pngs_of_every_mode(mode: str) -> None:
    img = Image.new(mode, (37, 21))
    buf = io.BytesIO()
    img.save(buf, "PNG")
    header = png_header(buf.getvalue())
    assert (header.width, header.height) == (37, 21)
    assert header.channels == PIL_CHANNELS[mode]


@pytest.mark.parametrize("mode", ["L", "RGB", "CMYK"])
def test_pillow_jpegs_with_exif_icc_and_comments(mode: str) -> None:
    img = Image.new(mode, (123, 45))
    exif = Image.Exif()
    exif[0x010F] = "slam-service test camera"  # Make
    buf = io.BytesIO()
    img.save(buf, "JPEG", exif=exif, icc_profile=b"\0" * 3000, comment=b"a comment segment", progressive=True)
    data = buf.getvalue()
    header = jpeg_header(data)
    assert (header.width, header.height) == Image.open(io.BytesIO(data)).size == (123, 45)
    assert header.channels == PIL_CHANNELS[mode]


def test_a_jpeg_walk_is_bounded() -> None:
    many = b"\xff\xe1\x00\x02" * 5000  # empty APP1 segments
    with pytest.raises(ImageHeaderError, match="more than 4096 segments"):
        jpeg_header(crafted_jpeg(10, 10, prefix=many))
    long_fill = crafted_jpeg(10, 10).replace(b"\xff\xc0", b"\xff" * 1_000_000 + b"\xc0")
    assert (jpeg_header(long_fill).width, jpeg_header(long_fill).height) == (10, 10)
    with pytest.raises(ImageHeaderError, match="inside a marker"):
        jpeg_header(b"\xff\xd8" + b"\xff" * 1000)


def test_jpeg_fill_bytes_before_a_marker_are_skipped() -> None:
    data = crafted_jpeg(640, 480, prefix=b"\xff\xe0\x00\x04ab")
    filled = data.replace(b"\xff\xc0", b"\xff\xff\xff\xc0")
    assert jpeg_header(filled) == jpeg_header(data)
    assert (jpeg_header(data).width, jpeg_header(data).height) == (640, 480)


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"\x89PNG\r\n\x1a\n" + chunk(b"IEND", b""), "IHDR"),
        (crafted_png(0, 10), "invalid"),
        (crafted_png(10, 10, depth=16, colour=3), "colour type 3 with bit depth 16"),
        (crafted_png(10, 10, depth=3, colour=0), "bit depth 3"),
        (crafted_png(10, 10)[:29] + b"\0\0\0\0", "CRC"),
        (crafted_png(10, 10)[:20], "truncated"),
        (crafted_jpeg(10, 0), "DNL"),
        (crafted_jpeg(0, 10), "width is 0"),
        (crafted_jpeg(10, 10, components=2), "2 components"),
        (b"\xff\xd8\xff\xda\x00\x02", "start of scan"),
        (b"\xff\xd8\xff\xd9", "EOI"),
        (b"\xff\xd8\x00\x00", "expected a marker"),
        (b"\xff\xd8\xff\xe0\x00\x01", "invalid length"),
        (b"\xff\xd8\xff\xe0\x00\x10abc", "ends at byte"),
        (b"BM\x00\x00", "not a PNG or JPEG"),
    ],
)
def test_malformed_headers_name_the_problem(data: bytes, needle: str) -> None:
    with pytest.raises(ImageHeaderError, match=needle.replace("(", r"\(")):
        image_header(data)


@FAST
@given(
    prefix=st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8", b"\xff\xd8\xff"]),
    tail=st.binary(max_size=80),
)
def test_arbitrary_bytes_give_a_header_or_a_header_error(prefix: bytes, tail: bytes) -> None:
    try:
        header = image_header(prefix + tail)
    except ImageHeaderError:
        return
    assert header.width >= 1 and header.height >= 1


@pytest.mark.parametrize(
    "data", [png(h=17, w=29), jpeg(h=17, w=29), crafted_jpeg(29, 17, prefix=b"\xff\xfe\x00\x05abc")]
)
def test_every_truncation_before_the_size_fails_cleanly(data: bytes) -> None:
    full = image_header(data)
    outcomes = []
    for n in range(len(data)):
        try:
            outcomes.append(image_header(data[:n]) == full)
        except ImageHeaderError:
            outcomes.append(False)
    first_ok = outcomes.index(True) if True in outcomes else len(data)
    assert all(outcomes[first_ok:])  # once the header is complete, every longer prefix reads the same
    assert first_ok < 200  # the size is near the start: the sniffer never needs the pixels


# --------------------------------------------------------------------------------- whole files
@FAST
@given(
    h=st.integers(1, 120),
    w=st.integers(1, 120),
    channels=st.sampled_from([1, 3, 4]),
    deep=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_every_png_opencv_writes_is_whole(h: int, w: int, channels: int, deep: bool, seed: int) -> None:
    data = png(h, w, channels, np.uint16 if deep else np.uint8, seed)
    assert check_image(data) == check_png(data) == image_header(data)


@FAST
@given(
    h=st.integers(1, 120),
    w=st.integers(1, 120),
    grey=st.booleans(),
    progressive=st.booleans(),
    restart=st.sampled_from([0, 1, 4]),
    seed=st.integers(0, 2**16),
)
def test_every_jpeg_opencv_writes_is_whole(
    h: int, w: int, grey: bool, progressive: bool, restart: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, size=(h, w) if grey else (h, w, 3), dtype=np.uint8)
    params = [cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive), cv2.IMWRITE_JPEG_RST_INTERVAL, restart]
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    data = buf.tobytes()
    assert check_image(data) == check_jpeg(data) == image_header(data)


@pytest.mark.parametrize("mode", ["1", "L", "P", "LA", "RGB", "RGBA", "I;16"])
def test_pillow_pngs_of_every_mode_are_whole(mode: str) -> None:
    buf = io.BytesIO()
    Image.new(mode, (37, 21)).save(buf, "PNG")
    assert check_png(buf.getvalue()) == png_header(buf.getvalue())


@pytest.mark.parametrize("mode", ["L", "RGB", "CMYK"])
def test_pillow_jpegs_with_metadata_are_whole(mode: str) -> None:
    buf = io.BytesIO()
    Image.new(mode, (123, 45)).save(buf, "JPEG", icc_profile=b"\0" * 3000, comment=b"c", progressive=True)
    assert check_jpeg(buf.getvalue()) == jpeg_header(buf.getvalue())


@pytest.mark.parametrize("data", [png(), png(dtype=np.uint16), jpeg(), jpeg(progressive=True)])
def test_every_truncation_is_refused_and_named(data: bytes) -> None:
    """The oracle: the full file decodes; each of its prefixes is refused (most by OpenCV too, but a JPEG
    decoder fills a cut-short image with grey: the walk must not depend on the decoder)."""
    assert decodes(data)
    for n in range(1, len(data)):
        with pytest.raises(ImageHeaderError, match=r"truncated|ends|not a PNG or JPEG|IHDR"):
            check_image(data[:n])


def test_a_flipped_byte_in_any_png_chunk_fails_its_crc() -> None:
    data = png(h=9, w=11)
    assert decodes(data)
    for i in range(8, len(data)):
        bad = bytearray(data)
        bad[i] ^= 0x5A
        with pytest.raises(ImageHeaderError):
            check_png(bytes(bad))


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (crafted_png(10, 10), "no IDAT"),
        (
            crafted_png(10, 10)[:-12]
            + chunk(b"IDAT", b"x")
            + chunk(b"abCD", b"")
            + chunk(b"IDAT", b"y")
            + chunk(b"IEND", b""),
            "not consecutive",
        ),
        (
            crafted_png(10, 10)[:-12] + chunk(b"QRST", b"") + chunk(b"IEND", b""),
            "unknown critical chunk QRST",
        ),
        (crafted_png(10, 10)[:-12] + chunk(b"a1cd", b"") + chunk(b"IEND", b""), "invalid type"),
        (crafted_png(10, 10, colour=3)[:-12] + chunk(b"IDAT", b"x") + chunk(b"IEND", b""), "no PLTE"),
        (crafted_png(10, 10)[:-12] + b"\xff\xff\xff\xffIDAT" + b"\0" * 8, "invalid length"),
        (
            crafted_png(10, 10)[:-12] + chunk(b"IDAT", b"x")[:-1] + b"!" + chunk(b"IEND", b""),
            "IDAT at byte 33 fails",
        ),
        (crafted_png(10, 10)[:-12] + chunk(b"IHDR", b"x" * 13) + chunk(b"IEND", b""), "second IHDR"),
        (crafted_jpeg(10, 10), "before any scan"),
        (
            crafted_jpeg(10, 10)[:-2] + b"\xff\xda\x00\x08" + b"\x01\x01\x00\x00\x3f\x00" + b"ab",
            "in the data of scan 1",
        ),
        (crafted_jpeg(10, 10)[:-2] + b"\xff\xe1\x00\x40abc", "truncated or has an invalid length"),
    ],
)
def test_malformed_files_name_the_problem(data: bytes, needle: str) -> None:
    with pytest.raises(ImageHeaderError, match=needle):
        check_image(data)


def test_bytes_after_the_end_are_ignored_as_decoders_ignore_them() -> None:
    for data in (png(), jpeg()):
        assert decodes(data + b"trailing") and check_image(data + b"trailing") == image_header(data)


def test_the_walks_are_bounded() -> None:
    many = crafted_png(10, 10)[:-12] + chunk(b"tEXt", b"") * 70_000 + chunk(b"IEND", b"")
    with pytest.raises(ImageHeaderError, match="more than 65536 chunks"):
        check_png(many)
    scans = b"\xff\xda\x00\x08\x01\x01\x00\x00\x3f\x00" * 5000
    with pytest.raises(ImageHeaderError, match="more than 4096 marker segments"):
        check_jpeg(crafted_jpeg(10, 10)[:-2] + scans + b"\xff\xd9")


@FAST
@given(
    data=st.sampled_from([png(h=7, w=5), jpeg(h=7, w=5)]), at=st.integers(0, 10**6), value=st.integers(0, 255)
)
def test_a_changed_byte_gives_a_header_or_a_clear_error(data: bytes, at: int, value: int) -> None:
    bad = bytearray(data)
    bad[at % len(bad)] = value
    try:
        header = check_image(bytes(bad))
    except ImageHeaderError:
        return
    assert header.width >= 1 and header.height >= 1
