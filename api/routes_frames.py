"""``PUT /v1/sessions/{id}/frames/{seq}``: a frame, acknowledged (202) once durable (issue 3, "API",
"Security and bad input"; DESIGN.md, "Durability").

The body is ``multipart/form-data`` with the file parts of the session's sensor (``api.schemas.FRAME_PARTS``:
``image``, plus ``right`` for stereo or ``depth`` for RGB-D) and the field ``timestamp`` in decimal seconds.
The answer comes after :meth:`~slam_service.service.files.FrameStore.put_frame` returned (bytes fsynced,
row committed). The same seq with the same bytes and timestamp again is a 202 with ``duplicate: true``
and no effect; other content for a taken seq is a 409 problem saying what differs. Live frames are
processed in seq order, so a new frame whose seq is below the session's latest stored seq is refused with
a 409 ``frame-out-of-order`` problem (``seq``, ``latest_seq``) and nothing is stored: acknowledging it
would promise a frame that can never be processed live. Gaps are fine (seq 0, 1, 5 ...). The order is
checked under the database write lock, so two concurrent PUTs of one session commit in seq order.

The answer carries a ``Server-Timing`` header (W3C) with the handler's phases [ms]: ``session``,
``form`` (receiving and parsing the multipart body), ``check``, ``store`` (with its steps
``store.prepare``, ``store.queue`` (waiting for the session's segment: its puts are serialised),
``store.write`` (the frame's record appended to the segment and flushed: the one disk flush),
``store.lock`` (waiting for the process's database writer gate), ``store.commit`` (the row's insert,
without a WAL fsync of its own: files.py), and the storing thread's ``store.cpu`` time and
``store.runqueue`` wait for a CPU), ``handoff`` (inside ``store``: queueing the frame for its worker,
never a wait on the worker) and ``app``, the whole handler.

Each request crosses to a thread once (storing and the hand-over run in one ``asyncio.to_thread`` call)
and the session's sensor and setup are looked up once per session and caller, not per frame: every
crossing is a wake-up that can wait for a CPU and for the GIL, which is what the slowest
acknowledgements wait for when SLAM workers share the cores (``benchmarks/bench_service.py``). A
session deleted meanwhile is still a 404 (the insert finds no open session) and a closed one a 409.

The API process never decodes an image (DESIGN.md, "Process model"): :func:`image_header` reads width,
height, channels and bit depth from the PNG ``IHDR`` chunk or the JPEG ``SOF`` segment, so the pixel limit
(``settings.max_image_pixels``, 413) is enforced before a worker sees the bytes (the workers also run with
``OPENCV_IO_MAX_IMAGE_PIXELS``). A part must match its camera's size (``depth`` the colour camera's) and a
depth image is a 16-bit single-channel PNG (``api.schemas.Depth``), else 422 naming the part.
"""

from __future__ import annotations

import asyncio
import re
import struct
import time
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Final, Literal

from fastapi import APIRouter, Path, Request, Response
from starlette.datastructures import FormData, UploadFile

from api.dependencies import Caller, State
from api.problems import ApiError, problem_responses
from api.routes_sessions import SessionId
from api.schemas import FRAME_PARTS, FrameAck, SchemaError, SessionCreate, ns_to_seconds, parse_timestamp
from slam_service.service.files import PutResult
from slam_service.service.store import FrameOrderConflict, NotFoundError

MAX_SEQ: Final = 2**63 - 1
PART_NAMES: Final = ("image", "right", "depth")
_FORM_LIMITS: Final = {"max_files": 8, "max_fields": 8, "max_part_size": 1024}
_MULTIPART: Final = "multipart/form-data"


# ------------------------------------------------------------------------------------ image headers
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


# ------------------------------------------------------------------------------------ server timing
class ServerTiming:
    """Wall time of a request's phases for the ``Server-Timing`` response header (W3C Server Timing):
    ``mark(name)`` ends the phase ``name`` begun at the previous mark (or at creation)."""

    def __init__(self) -> None:
        self._t0 = self._last = time.perf_counter()
        self._phases: list[tuple[str, float]] = []

    def mark(self, name: str, details: Mapping[str, float] | None = None) -> None:
        """End phase ``name``; ``details`` are more entries [s] measured inside it (e.g. ``store.commit``)."""
        now = time.perf_counter()
        self._phases.append((name, now - self._last))
        self._phases.extend((details or {}).items())
        self._last = now

    def header(self) -> str:
        """``name;dur=ms, ...`` with a final ``app`` entry for the whole handler [ms]."""
        items = [*self._phases, ("app", self._last - self._t0)]
        return ", ".join(f"{name};dur={1e3 * s:.2f}" for name, s in items)


# ----------------------------------------------------------------------------------------- the form
def _media_type(request: Request) -> str | None:
    value = request.headers.get("content-type")
    return None if value is None else value.split(";", 1)[0].strip().lower()


@dataclass(frozen=True)
class FrameForm:
    t_ns: int
    parts: dict[str, bytes]


async def read_frame_form(form: FormData, sensor: str) -> FrameForm:
    """The parts and timestamp of a frame form for ``sensor``; every problem at once as one 422."""
    wanted = FRAME_PARTS[sensor]
    errors: list[dict[str, Any]] = []
    parts: dict[str, bytes] = {}
    timestamps: list[str] = []
    seen: set[str] = set()
    for name, value in form.multi_items():
        loc = ["body", name]
        if name in seen:
            errors.append({"loc": loc, "msg": f"part {name!r} is given more than once"})
            continue
        seen.add(name)
        if name == "timestamp":
            if isinstance(value, UploadFile):
                errors.append({"loc": loc, "msg": "'timestamp' must be a plain form field, not a file"})
            else:
                timestamps.append(value)
        elif name in PART_NAMES and name not in wanted:
            errors.append(
                {
                    "loc": loc,
                    "msg": f"part {name!r} is not for a {sensor} session (it takes {', '.join(wanted)})",
                }
            )
        elif name not in PART_NAMES:
            errors.append(
                {
                    "loc": loc,
                    "msg": f"unknown part {name!r}: a {sensor} frame takes {', '.join(wanted)} and timestamp",
                }
            )
        elif not isinstance(value, UploadFile):
            errors.append({"loc": loc, "msg": f"part {name!r} must be a file (an encoded PNG or JPEG image)"})
        else:
            data = await value.read()
            if not data:
                errors.append({"loc": loc, "msg": f"part {name!r} is empty"})
            parts[name] = data
    for name in wanted:
        if name not in seen:
            errors.append({"loc": ["body", name], "msg": f"part {name!r} is required for a {sensor} session"})
    t_ns = 0
    if "timestamp" not in seen:
        errors.append({"loc": ["body", "timestamp"], "msg": "field 'timestamp' (seconds) is required"})
    elif timestamps:
        try:
            t_ns = parse_timestamp(timestamps[0])
        except SchemaError as e:
            errors.append({"loc": ["body", "timestamp"], "msg": str(e)})
    if errors:
        raise ApiError.unprocessable(_summary(errors), errors)
    return FrameForm(t_ns, parts)


def _summary(errors: list[dict[str, Any]]) -> str:
    first = f"{errors[0]['loc'][-1]}: {errors[0]['msg']}"
    return first if len(errors) == 1 else f"{first} (and {len(errors) - 1} more problems)"


def check_images(parts: dict[str, bytes], setup: SessionCreate, max_image_pixels: int) -> None:
    """Headers of the parts against the pixel limit (413) and the session's cameras (422)."""
    errors: list[dict[str, Any]] = []
    for name, data in parts.items():
        loc = ["body", name]
        try:
            header = image_header(data)
        except ImageHeaderError as e:
            errors.append({"loc": loc, "msg": f"part {name!r}: {e}"})
            continue
        if header.pixels > max_image_pixels:
            raise ApiError(
                413,
                f"part {name!r} is a {header.width}x{header.height} image ({header.pixels} pixels), over the "
                f"server's image pixel limit of {max_image_pixels} pixels",
                type_slug="image-too-large",
                extensions={"part": name, "limit_pixels": max_image_pixels, "pixels": header.pixels},
            )
        cam_index = 1 if name == "right" else 0
        cam = setup.cameras[cam_index]
        if (header.width, header.height) != (cam.width, cam.height):
            errors.append(
                {
                    "loc": loc,
                    "msg": f"part {name!r} is {header.width}x{header.height} but cameras[{cam_index}] of the "
                    f"session is {cam.width}x{cam.height}",
                }
            )
        if name == "depth" and (header.format, header.channels, header.bit_depth) != ("png", 1, 16):
            errors.append(
                {
                    "loc": loc,
                    "msg": f"part 'depth' must be a 16-bit single-channel PNG, got a {header.bit_depth}-bit "
                    f"{header.channels}-channel {header.format.upper()}",
                }
            )
    if errors:
        raise ApiError.unprocessable(_summary(errors), errors)


_BODY_DOC: Final = {
    "requestBody": {
        "required": True,
        "description": "the encoded images of the sensor's cameras and the frame's timestamp",
        "content": {
            _MULTIPART: {
                "schema": {
                    "type": "object",
                    "required": ["image", "timestamp"],
                    "properties": {
                        "image": {
                            "type": "string",
                            "format": "binary",
                            "description": "left / only camera: PNG or JPEG of the camera's size",
                        },
                        "right": {
                            "type": "string",
                            "format": "binary",
                            "description": "right camera (stereo sensors only; required there)",
                        },
                        "depth": {
                            "type": "string",
                            "format": "binary",
                            "description": "16-bit single-channel PNG registered to image (rgbd only; required there)",
                        },
                        "timestamp": {
                            "type": "string",
                            "pattern": r"^[+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$",
                            "description": "timestamp [s], decimal seconds (kept exactly to the nanosecond)",
                        },
                    },
                },
                "encoding": {
                    "image": {"contentType": "image/png, image/jpeg"},
                    "right": {"contentType": "image/png, image/jpeg"},
                    "depth": {"contentType": "image/png"},
                },
            }
        },
    }
}


Seq = Annotated[int, Path(ge=0, le=MAX_SEQ, description="frame sequence number (0, 1, 2, ...)")]

frames_router = APIRouter(tags=["frames"], responses=problem_responses(503))
"""The frame route (mounted under /v1)."""


@frames_router.put(
    "/sessions/{session_id}/frames/{seq}",
    status_code=202,
    response_model=FrameAck,
    summary="Store a frame; 202 once its bytes are fsynced and its row committed",
    description=(
        "Idempotent: the same seq with the same bytes and timestamp again is a 202 with "
        "`duplicate: true` and no effect; other content for a stored seq is a 409. Live frames are "
        "processed in seq order: a new frame whose seq is below the session's latest stored seq is "
        "refused with a 409 `frame-out-of-order` problem naming both (`seq`, `latest_seq`), and "
        "nothing is stored; gaps in seq are allowed. The `Server-Timing` header of a 202 gives the "
        "time [ms] of the request's phases (`store.*`: wait for the session's segment, append + "
        "flush, database lock wait, commit)."
    ),
    openapi_extra=_BODY_DOC,
    responses=problem_responses(404, 409, 415),
)
async def put_frame(
    request: Request, response: Response, session_id: SessionId, seq: Seq, state: State, caller: Caller
) -> FrameAck:
    timing = ServerTiming()
    media = _media_type(request)
    if media != _MULTIPART:
        raise ApiError.unsupported_media_type(media, [_MULTIPART])
    session = state.setups.get(session_id, caller.owner_key_id)
    if session is None:  # a session's sensor and setup never change: looked up once per caller
        record = await asyncio.to_thread(state.store.get_session, session_id, owner=caller.owner_key_id)
        session = (record.sensor, SessionCreate.model_validate(record.setup))
        state.setups.put(session_id, caller.owner_key_id, *session)
    sensor, setup = session
    timing.mark("session")
    form = await request.form(**_FORM_LIMITS)
    try:
        frame = await read_frame_form(form, sensor)
    finally:
        await form.close()
    timing.mark("form")
    check_images(frame.parts, setup, state.settings.max_image_pixels)
    timing.mark("check")

    def store_and_hand_over() -> tuple[PutResult, float | None]:
        """One thread hop: store the frame durably, then queue it for its worker (never waits on it)."""
        result = state.frames.put_frame(session_id, seq, frame.t_ns, frame.parts, in_order=True)
        if result.status != "created":
            return result, None
        t0 = time.perf_counter()
        state.frame_committed(session_id, seq)
        return result, time.perf_counter() - t0

    try:
        result, handoff_s = await asyncio.to_thread(store_and_hand_over)
    except NotFoundError:
        state.setups.drop(session_id, caller.owner_key_id)  # deleted meanwhile
        raise
    except FrameOrderConflict as e:
        raise ApiError(
            409,
            str(e),
            type_slug="frame-out-of-order",
            extensions={"seq": e.seq, "latest_seq": e.latest_seq},
        ) from None
    steps = {f"store.{k}": v for k, v in result.timings_s.items()}
    if handoff_s is not None:
        steps["handoff"] = handoff_s
    timing.mark("store", steps)
    state.counters.frame(result)
    response.headers["Server-Timing"] = timing.header()
    stored = result.record
    return FrameAck(
        session_id=session_id,
        seq=seq,
        t=ns_to_seconds(stored.t_ns),
        t_ns=stored.t_ns,
        sha256=stored.sha256,
        parts={name: part.size for name, part in stored.parts.items()},
        duplicate=result.status == "duplicate",
    )
