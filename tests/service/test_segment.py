"""service.segment: records written by ``append`` read back by an independent parser of the documented
format and by ``scan``; a torn tail at every byte is dropped, a record whose header CRC does not match is
a gap the scan resumes after, a void record stays void, a failed append is taken back.

(files.FrameStore's use of segments, its recovery and crash tests, are tests/service/test_files.py's.)"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

import pytest

from slam_service.service import segment
from tests.support.segment_records import parse_records


def _parts(seq: int) -> dict[str, bytes]:
    """Distinct contents per frame, of sizes that differ between parts (an image and a depth map)."""
    return {"image": bytes([seq % 251]) * (40 + seq), "depth": bytes(range(seq % 7, seq % 7 + 23))}


@pytest.fixture
def seg(tmp_path: Path) -> Iterator[tuple[Path, int]]:
    path = tmp_path / "frames.seg"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # as files.FrameStore opens a segment
    yield path, fd
    os.close(fd)


def _append(fd: int, seq: int) -> segment.Record:
    return segment.append(fd, seq, 1000 * seq, f"{seq:064x}", _parts(seq), written_ns=7 + seq)


def test_records_round_trip_in_the_documented_format(seg: tuple[Path, int]) -> None:
    path, fd = seg
    written = [_append(fd, seq) for seq in (0, 1, 5)]
    parsed = parse_records(path.read_bytes())
    assert [p["seq"] for p in parsed] == [0, 1, 5]
    assert [p["end"] for p in parsed] == [r.end for r in written]
    assert written[0].offset == 0 and [r.offset for r in written[1:]] == [r.end for r in written[:-1]]
    for p, r in zip(parsed, written, strict=True):
        assert p["live"] and r.live
        assert (p["t_ns"], p["sha256"], p["written_ns"]) == (r.t_ns, r.sha256, r.written_ns)
        assert p["parts"] == [["depth", 23], ["image", 40 + r.seq]]  # sorted by name
        assert p["bytes"] == _parts(r.seq)
        for name, (offset, size) in r.parts.items():
            assert segment.read_span(path, offset, size) == _parts(r.seq)[name]
    records, gaps = segment.scan(path)
    assert records == written and gaps == []
    assert segment.scan(path, start=written[1].offset)[0] == written[1:]  # a scan may resume anywhere


def test_a_torn_tail_is_dropped_at_every_byte(seg: tuple[Path, int]) -> None:
    path, fd = seg
    first, second = _append(fd, 0), _append(fd, 1)
    blob = path.read_bytes()
    for cut in range(second.offset + 1, second.end):  # prefix, header, CRC or payload cut short
        path.write_bytes(blob[:cut])
        records, gaps = segment.scan(path)
        assert records == [first] and gaps == [], cut
    path.write_bytes(blob)
    assert segment.scan(path)[0] == [first, second]


@pytest.mark.parametrize("where", ["magic", "length", "header", "crc"])
def test_a_corrupt_record_is_a_gap_and_the_scan_resumes_after_it(seg: tuple[Path, int], where: str) -> None:
    path, fd = seg
    records = [_append(fd, seq) for seq in range(3)]
    bad = records[1]
    n = struct.unpack(">I", path.read_bytes()[bad.offset + 4 : bad.offset + 8])[0]
    at = {"magic": 0, "length": 5, "header": 8 + n // 2, "crc": 8 + n + 1}[where] + bad.offset
    blob = bytearray(path.read_bytes())
    blob[at] ^= 0x20
    path.write_bytes(bytes(blob))
    found, gaps = segment.scan(path)
    assert found == [records[0], records[2]]
    assert gaps == [(bad.offset, bad.end - bad.offset)]


def test_bytes_that_look_like_a_record_do_not_hide_the_next_one(seg: tuple[Path, int]) -> None:
    path, fd = seg
    first = _append(fd, 0)
    junk = segment.MAGIC + struct.pack(">I", 30) + b"{not json}" + b"SSF1" * 5
    os.pwrite(fd, junk, first.end)
    second = _append(fd, 1)
    records, gaps = segment.scan(path)
    assert [r.seq for r in records] == [0, 1] and records[1] == second
    assert gaps == [(first.end, len(junk))]


def test_a_void_record_is_scanned_as_void(seg: tuple[Path, int]) -> None:
    path, fd = seg
    kept, voided = _append(fd, 0), _append(fd, 1)
    segment.void(fd, voided)
    records, _ = segment.scan(path)
    assert [r.live for r in records] == [True, False]
    assert records[1].seq == 1 and records[1].parts == voided.parts  # still whole: the scan skips it
    assert parse_records(path.read_bytes())[1]["live"] is False
    assert records[0] == kept


def test_a_failed_append_is_taken_back(seg: tuple[Path, int], monkeypatch: pytest.MonkeyPatch) -> None:
    path, fd = seg
    first = _append(fd, 0)
    real = os.pwritev

    def disk_full(fd_: int, buffers: list[bytes], offset: int) -> int:
        real(fd_, [b"".join(buffers)[:50]], offset)  # part of the record reached the file
        raise OSError(28, "No space left on device")

    with monkeypatch.context() as m:
        m.setattr(segment.os, "pwritev", disk_full)
        with pytest.raises(OSError, match="No space left"):
            _append(fd, 1)
    assert path.stat().st_size == first.end  # whole records only
    second = _append(fd, 1)
    assert second.offset == first.end and segment.scan(path) == ([first, second], [])


def test_a_short_write_is_completed(seg: tuple[Path, int], monkeypatch: pytest.MonkeyPatch) -> None:
    path, fd = seg
    real = os.pwritev

    def short(fd_: int, buffers: list[bytes], offset: int) -> int:
        return real(fd_, [b"".join(buffers)[:17]], offset)  # as a nearly full disk may

    monkeypatch.setattr(segment.os, "pwritev", short)
    record = _append(fd, 3)
    assert segment.scan(path) == ([record], [])
    assert parse_records(path.read_bytes())[0]["bytes"] == _parts(3)


def test_a_span_shorter_than_the_index_says_is_an_error(seg: tuple[Path, int]) -> None:
    path, fd = seg
    record = _append(fd, 0)
    offset, size = record.parts["image"]
    with pytest.raises(segment.SegmentError, match=rf"frames\.seg: 10 bytes at offset {record.end - 10}"):
        segment.read_span(path, record.end - 10, size)
    assert segment.read_span(path, offset, 0) == b""


def test_writer_locks_are_one_per_path_and_forgotten_only_when_free(tmp_path: Path) -> None:
    a, b = tmp_path / "a.seg", tmp_path / "b.seg"
    lock = segment.writer_lock(a)
    assert segment.writer_lock(a) is lock and segment.writer_lock(b) is not lock
    with lock:
        segment.forget_writer_lock(a)  # held: kept, so its holder and the next writer share it
        assert segment.writer_lock(a) is lock
    segment.forget_writer_lock(a)
    assert segment.writer_lock(a) is not lock
