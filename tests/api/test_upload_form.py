"""api.upload_form: the streaming multipart reader (archive spooled and hashed, small fields kept, every
form problem collected), the route's own body limit, and archive kinds by their first bytes (against
zipfile and tarfile)."""

from __future__ import annotations

import asyncio
import gzip
import hashlib
import io
import tarfile
import zipfile
from collections.abc import AsyncIterator

import pytest

from api.problems import ApiError
from api.upload_form import UploadForm, archive_kind, check_archive_head, limited, too_large

BOUNDARY = "xYz"


def multipart(parts: list[tuple[str, str | None, bytes]]) -> bytes:
    out = b""
    for name, filename, data in parts:
        disposition = f'form-data; name="{name}"' + ("" if filename is None else f'; filename="{filename}"')
        out += f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + data + b"\r\n"
    return out + f"--{BOUNDARY}--\r\n".encode()


async def chunks(data: bytes, size: int = 7) -> AsyncIterator[bytes]:
    for i in range(0, len(data), size):
        yield data[i : i + size]


def read(body: bytes) -> tuple[UploadForm, bytes]:
    spool = io.BytesIO()
    form = UploadForm(BOUNDARY.encode(), spool)
    asyncio.run(form.read(chunks(body)))
    return form, spool.getvalue()


def test_the_archive_is_spooled_and_hashed_and_fields_kept() -> None:
    archive = bytes(range(256)) * 50
    form, spooled = read(multipart([("sensor", None, b"rgbd"), ("archive", "seq.zip", archive)]))
    assert spooled == archive and form.archive_bytes == len(archive) and form.has_archive
    assert form.archive_sha256 == hashlib.sha256(archive).hexdigest()
    assert form.archive_filename == "seq.zip" and bytes(form.archive_head) == archive[:512]
    assert form.fields == {"sensor": b"rgbd"} and form.errors == []


def test_form_problems_are_collected() -> None:
    body = multipart(
        [("sensor", None, b"a"), ("sensor", None, b"b"), ("colour", None, b"x"), ("format", None, b"y" * 65)]
    )
    form, _ = read(body)
    msgs = [e["msg"] for e in form.errors]
    assert any("given more than once" in m for m in msgs)
    assert any("unknown part 'colour'" in m for m in msgs)
    assert any("larger than 64 bytes" in m for m in msgs)
    with pytest.raises(ApiError) as info:
        read(multipart([("sensor", None, b"a")])[:-10])  # no closing boundary
    assert info.value.status == 400


def test_the_limit_is_a_413_once_the_chunks_add_up_past_it() -> None:
    async def take(limit: int) -> bytes:
        return b"".join([c async for c in limited(chunks(b"x" * 20, 7), limit)])

    assert asyncio.run(take(20)) == b"x" * 20
    with pytest.raises(ApiError) as info:
        asyncio.run(take(19))
    assert info.value.status == 413 and info.value.extensions == {"limit_bytes": 19}
    assert info.value.headers == {"Connection": "close"} and too_large(5).detail.endswith("5 bytes")


def test_archive_kinds_by_their_first_bytes() -> None:
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w") as f:
        f.writestr("a.txt", "a")
    t = io.BytesIO()
    with tarfile.open(fileobj=t, mode="w") as f:
        info = tarfile.TarInfo("a.txt")
        info.size = 1
        f.addfile(info, io.BytesIO(b"a"))
    assert archive_kind(z.getvalue()[:512]) == "zip"
    assert archive_kind(t.getvalue()[:512]) == "tar"
    assert archive_kind(gzip.compress(t.getvalue())[:512]) == "tar.gz"
    assert archive_kind(b"BZh91AY&SY") is None
    check_archive_head(z.getvalue()[:512], 10)
    for head, size, needle in [(b"", 0, "empty"), (b"BZh91AY", 7, "bzip2"), (b"hello", 5, "starts with")]:
        with pytest.raises(ApiError, match=needle):
            check_archive_head(head, size)
