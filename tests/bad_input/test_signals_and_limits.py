"""Bad input and signals against a real server: SIGTERM after a COLMAP download, slow or oversized
requests, too many connections, and `slam-service run` over a folder of symbolic links.

Each row of the tables is one thing a client (or an operator) does, and what it must get. The servers are
real: ``slam-service serve`` in a subprocess for the signal, uvicorn in a thread (``ThreadedServer``, the
documented :class:`ServerLimits` shortened so the rows run quickly) for the connection limits. Waits are
on conditions (a socket closing, a process exiting) with generous deadlines, never on sleeps.
"""

from __future__ import annotations

import asyncio
import io
import json
import signal
import socket
import sqlite3
import subprocess
import sys
import tarfile
import time
import zipfile
from collections.abc import Callable, Iterator
from contextlib import closing
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI

from slam_service.client import SlamClient
from slam_service.service.server import ServerLimits, ThreadedServer, bind_socket, make_server

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "data" / "sample"
DEADLINE_S = 60.0  # for conditions; the limits under test are far shorter


# --------------------------------------------------------------------------------------- raw sockets
def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").rsplit(":", 1)
    s = socket.create_connection((host.strip("[]"), int(port)), timeout=DEADLINE_S)
    return s


def _read_until_closed(s: socket.socket) -> bytes:
    """Everything the server sends until it closes the connection (socket.timeout if it never does)."""
    chunks = []
    while True:
        try:
            b = s.recv(65536)
        except ConnectionResetError:
            break
        if not b:
            break
        chunks.append(b)
    return b"".join(chunks)


def _read_response(s: socket.socket) -> bytes:
    """One whole HTTP response (head + content-length body) off a kept-alive connection."""
    data = b""
    while b"\r\n\r\n" not in data:
        b = s.recv(65536)
        assert b, f"closed before a response: {data!r}"
        data += b
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(
        int(line.split(b":", 1)[1])
        for line in head.split(b"\r\n")
        if line.lower().startswith(b"content-length")
    )
    while len(body) < length:
        body += s.recv(65536)
    return head + b"\r\n\r\n" + body


def _status(response: bytes) -> int:
    return int(response.split(b" ", 2)[1])


# ------------------------------------------------------------------------------------ item 8: limits
FAST = ServerLimits(header_timeout_s=0.5, keep_alive_s=30.0, max_concurrency=3, max_header_bytes=2048)
GET = b"GET /ok HTTP/1.1\r\nhost: test\r\n\r\n"


def _app() -> FastAPI:
    app = FastAPI()

    @app.get("/ok")
    def ok() -> dict[str, bool]:
        return {"ok": True}

    @app.get("/slow")
    async def slow() -> dict[str, bool]:
        await asyncio.sleep(4 * FAST.header_timeout_s)  # longer than the header deadline
        return {"slow": True}

    return app


@pytest.fixture(scope="module")
def server() -> Iterator[ThreadedServer]:
    with ThreadedServer(_app(), limits=FAST) as s:
        yield s


def _partial_headers(s: socket.socket) -> bytes:
    s.sendall(b"GET /ok HTTP/1.1\r\nhost: te")
    return _read_until_closed(s)


def _nothing(s: socket.socket) -> bytes:
    return _read_until_closed(s)


def _partial_after_a_response(s: socket.socket) -> bytes:
    s.sendall(GET)
    first = _read_response(s)
    assert _status(first) == 200, first
    s.sendall(b"GET /ok HTTP/1.1\r\n")
    return _read_until_closed(s)


def _headers_over_the_limit(s: socket.socket) -> bytes:
    s.sendall(b"GET /ok HTTP/1.1\r\nhost: test\r\nx-pad: " + b"a" * 4096)  # still no end of headers
    return _read_until_closed(s)


def _not_http(s: socket.socket) -> bytes:
    s.sendall(b"HELLO THERE\r\n\r\n")
    return _read_until_closed(s)


def _whole_request_in_pieces(s: socket.socket) -> bytes:
    s.sendall(b"GET /ok HTTP/1.1\r\nho")
    s.sendall(b"st: test\r\nconnection: close\r\n\r\n")
    return _read_until_closed(s)


def _slow_handler(s: socket.socket) -> bytes:
    s.sendall(b"GET /slow HTTP/1.1\r\nhost: test\r\nconnection: close\r\n\r\n")
    return _read_until_closed(s)


LIMIT_CASES: list[tuple[str, Callable[[socket.socket], bytes], int | None, bytes]] = [
    # what the client does, the status it gets (None: closed without a response), words in the body
    ("partial headers", _partial_headers, 408, b"did not arrive within 0.5 s"),
    ("connects and sends nothing", _nothing, None, b""),
    ("partial headers after a response", _partial_after_a_response, 408, b"did not arrive within 0.5 s"),
    (
        "headers still incomplete past max_header_bytes",
        _headers_over_the_limit,
        400,
        b"larger than 2048 bytes",
    ),
    ("a request line that is not HTTP", _not_http, 400, b"not valid HTTP/1.1"),
    ("a whole request in two pieces", _whole_request_in_pieces, 200, b'{"ok":true}'),
    ("a handler slower than the header deadline", _slow_handler, 200, b'{"slow":true}'),
]


@pytest.mark.parametrize(
    ("client", "status", "words"), [c[1:] for c in LIMIT_CASES], ids=[c[0] for c in LIMIT_CASES]
)
def test_slow_and_oversized_requests(
    server: ThreadedServer, client: Callable[[socket.socket], bytes], status: int | None, words: bytes
) -> None:
    with _connect(server.url) as s:
        got = client(s)
    if status is None:
        assert got == b""
    else:
        assert _status(got) == status, got
        assert words in got, got
    if status in (400, 408):  # what the server answers itself, before the app: problems too
        head, _, body = got.partition(b"\r\n\r\n")
        assert b"content-type: application/problem+json" in head
        assert json.loads(body)["status"] == status


def test_beyond_max_concurrency_new_requests_get_503(server: ThreadedServer) -> None:
    connections = server.server.server_state.connections
    idle = [_connect(server.url) for _ in range(FAST.max_concurrency)]
    try:
        deadline = time.monotonic() + DEADLINE_S
        while len(connections) < FAST.max_concurrency and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(connections) >= FAST.max_concurrency
        r = httpx.get(f"{server.url}/ok", timeout=DEADLINE_S)
        assert r.status_code == 503, r.text
        assert r.headers["content-type"] == "application/problem+json" and r.headers["retry-after"] == "1"
        assert f"at its limit of {FAST.max_concurrency} open connections" in r.json()["detail"]
    finally:
        for s in idle:
            s.close()


def test_the_documented_limits_are_the_defaults(tmp_path: Path) -> None:
    limits = ServerLimits()
    assert (
        limits.header_timeout_s,
        limits.keep_alive_s,
        limits.max_concurrency,
        limits.max_header_bytes,
    ) == (
        10.0,
        5.0,
        200,
        16 * 1024,
    )
    sock = bind_socket("127.0.0.1", 0)
    try:
        config = make_server(_app(), sock).config
        assert (
            config.timeout_keep_alive,
            config.limit_concurrency,
            config.h11_max_incomplete_event_size,
        ) == (
            5.0,
            200,
            16 * 1024,
        )
        assert vars(config)["header_timeout_s"] == 10.0
    finally:
        sock.close()
    with pytest.raises(ValueError, match="timeouts must be positive"):
        ServerLimits(header_timeout_s=0)


# ------------------------------------------------------------------------- item 1: SIGTERM after COLMAP
def _sample_archive(tmp_path: Path) -> Path:
    archive = tmp_path / "sample.tar"
    with tarfile.open(archive, "w") as t:
        t.add(SAMPLE, arcname="sample")
    return archive


def _latest_snapshot(data_dir: Path, sid: str) -> tuple[int, int] | None:
    """(upto_seq, created_ns) of the session's newest snapshot, read-only beside the running server."""
    with closing(sqlite3.connect(f"file:{data_dir / 'slam.db'}?mode=ro", uri=True)) as db:
        row = db.execute(
            "SELECT upto_seq, created_ns FROM snapshots WHERE session_id = ? ORDER BY created_ns DESC LIMIT 1",
            (sid,),
        ).fetchone()
    return None if row is None else (int(row[0]), int(row[1]))


@pytest.mark.slow
def test_sigterm_after_a_colmap_download_shuts_down_cleanly(tmp_path: Path) -> None:
    """`docker stop` / systemd send SIGTERM: after a COLMAP download the server must still shut down
    gracefully (uvicorn's shutdown, the app's lifespan snapshotting and closing the live session), exit 0,
    no stack trace. The
    same real server drops a client that sends partial headers within the documented header timeout."""
    stderr_path = tmp_path / "stderr.log"
    with open(stderr_path, "w") as stderr:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "slam_service.cli",
                "serve",
                "--data-dir",
                str(tmp_path / "data"),
                "--port",
                "0",
            ],
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
            cwd=REPO,
        )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on http://" in line, stderr_path.read_text()
        url = line.strip().rsplit(" ", 1)[-1]
        slow = _connect(url)
        slow.sendall(b"GET /healthz HTTP/1.1\r\nhost: te")  # and never the rest
        with SlamClient(url) as c:
            op = c.wait_operation(c.upload(_sample_archive(tmp_path), "rgbd").id, timeout_s=DEADLINE_S * 5)
            assert op.metadata.state == "succeeded", op
            sid = op.metadata.session_id
            assert sid is not None
            with zipfile.ZipFile(io.BytesIO(c.map_bytes(sid, format="colmap"))) as z:
                assert {"cameras.txt", "images.txt", "points3D.txt"} <= set(z.namelist())
            frames = c.get_session(sid).frames
        dropped = _read_until_closed(slow)  # the documented 10 s, well within DEADLINE_S
        slow.close()
        assert _status(dropped) == 408 and b"within 10 s" in dropped, dropped
        before = _latest_snapshot(tmp_path / "data", sid)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=DEADLINE_S)
    log = stderr_path.read_text()
    assert rc == 0, log
    # the shutdown closed the live session: a snapshot of all its frames, written after the signal
    after = _latest_snapshot(tmp_path / "data", sid)
    assert after is not None and after[0] == frames - 1, (after, frames)
    assert before is None or after[1] > before[1], (before, after)
    for words in ("Shutting down", "Waiting for application shutdown.", "Application shutdown complete."):
        assert words in log, log
    assert "Traceback" not in log and "SIGTERM" not in log and "Aborted" not in log, log


# ------------------------------------------------------------------ item 13: links in a local folder
def _linked_copy(src: Path, dest: Path) -> Path:
    """``src`` as a folder of symbolic links: top-level files linked one by one, sub-folders linked whole
    (``rgb/``) or rebuilt as folders of links (``depth/``)."""
    dest.mkdir()
    for p in sorted(src.iterdir()):
        if p.is_dir() and p.name == "depth":
            (dest / p.name).mkdir()
            for f in sorted(p.iterdir()):
                (dest / p.name / f.name).symlink_to(f)
        else:
            (dest / p.name).symlink_to(p)
    return dest


def test_run_follows_symbolic_links_in_the_folder_it_is_given(tmp_path: Path) -> None:
    """The same outputs, byte for byte, from the folder and from a folder of links to it."""
    from slam_service.cli import main

    linked = _linked_copy(SAMPLE, tmp_path / "linked")
    assert (linked / "rgb").is_symlink() and (
        linked / "depth" / sorted(p.name for p in (SAMPLE / "depth").iterdir())[0]
    ).is_symlink()
    outs = {}
    for name, folder in (("real", SAMPLE), ("linked", linked)):
        out = tmp_path / f"out-{name}"
        assert main(["run", str(folder), "--sensor", "rgbd", "--max-frames", "8", "--out", str(out)]) == 0
        outs[name] = {
            p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted(out.rglob("*"))
            if p.is_file() and (p.name == "trajectory.tum" or p.parent.name == "colmap")
        }
    assert "trajectory.tum" in outs["real"] and "colmap/images.bin" in outs["real"]
    assert outs["linked"] == outs["real"]


def _tar_with_link(path: Path) -> Path:
    with tarfile.open(path, "w") as t:
        t.add(SAMPLE, arcname="sample", filter=lambda ti: None if ti.name.endswith("rgb.txt") else ti)
        ti = tarfile.TarInfo("sample/rgb.txt")
        ti.type, ti.linkname = tarfile.SYMTYPE, "/etc/passwd"
        t.addfile(ti)
    return path


def _zip_with_link(path: Path) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        for p in sorted(SAMPLE.rglob("*")):
            if p.is_file() and p.name != "rgb.txt":
                z.write(p, f"sample/{p.relative_to(SAMPLE).as_posix()}")
        info = zipfile.ZipInfo("sample/rgb.txt")
        info.external_attr = (0o120777) << 16  # S_IFLNK
        z.writestr(info, "/etc/passwd")
    return path


LINK_CASES: list[tuple[str, Callable[[Path], Path], str | None]] = [
    # where the link is, what opening the sequence gives (None: it opens; else words of the error)
    ("a local folder of links", lambda tmp: _linked_copy(SAMPLE, tmp / "linked"), None),
    (
        "a tar member that is a link",
        lambda tmp: _tar_with_link(tmp / "up.tar"),
        "'sample/rgb.txt' is a symbolic link",
    ),
    (
        "a zip member that is a link",
        lambda tmp: _zip_with_link(tmp / "up.zip"),
        "'sample/rgb.txt' is a symbolic link",
    ),
]


@pytest.mark.parametrize(("make", "error"), [c[1:] for c in LINK_CASES], ids=[c[0] for c in LINK_CASES])
def test_links_are_followed_in_folders_and_refused_in_archives(
    tmp_path: Path, make: Callable[[Path], Path], error: str | None
) -> None:
    from slam_service.io.sequence import open_sequence
    from slam_service.io.sequence_source import ArchiveError

    path = make(tmp_path)
    if error is None:
        with open_sequence(path) as seq:
            assert len(seq.frame_list) == len(list((SAMPLE / "rgb").iterdir()))
    else:
        with pytest.raises(ArchiveError, match=error):
            open_sequence(path)


def test_run_help_says_links_are_followed(capsys: pytest.CaptureFixture[str]) -> None:
    from slam_service.cli import main

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "symbolic links inside it are followed" in out and "inside an archive they are refused" in out
