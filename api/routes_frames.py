"""``PUT /v1/sessions/{id}/frames/{seq}``: a frame, acknowledged (202) once durable (DESIGN.md,
"Durability").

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

Each request crosses to a thread once (storing and the hand-over run in one ``asyncio.to_thread`` call;
a frame over 1 MiB crosses first for its image check, whose walk would stall the event loop)
and the session's sensor and setup are looked up once per session and caller, not per frame: every
crossing is a wake-up that can wait for a CPU and for the GIL, which is what the slowest
acknowledgements wait for when SLAM workers share the cores (``benchmarks/bench_service.py``). A
session deleted meanwhile is still a 404 (the insert finds no open session) and a closed one a 409.

The API process never decodes an image (DESIGN.md, "Process model"): ``slam_service.io.image_check``
reads width, height, channels and bit depth from the PNG ``IHDR`` chunk or the JPEG ``SOF`` segment, so the
pixel limit (``settings.max_image_pixels``, 413) is enforced before a worker sees the bytes (the workers
also run with ``OPENCV_IO_MAX_IMAGE_PIXELS``), then walks the whole container (PNG chunks and their CRCs
to ``IEND``, JPEG segments and scans to ``EOI``), so a truncated or corrupted file is a 422 naming the part
and where it broke, not an acknowledged frame that no worker can decode. A part must match its camera's
size (``depth`` the colour camera's) and a depth image is a 16-bit single-channel PNG
(``api.schemas.Depth``), else 422 naming the part. A frame that passes and still fails in its worker is
reported there: a ``frame_error`` event and the session's ``rejected_frames``.

Live frames' timestamps increase with seq: a new seq whose timestamp is not after that of the latest
stored seq is a 409 ``frame-timestamp-not-increasing`` problem naming both frames and stamps (``seq``,
``t``, ``t_ns``, ``previous_seq``, ``previous_t``, ``previous_t_ns``); nothing is stored. As frames are
stored in increasing seq, the latest stored frame is the one before it in seq and in time.

``{seq}`` is canonical decimal digits (no sign, space, leading zero or fraction), 0 to 2^53 - 1
(``api.schemas.MAX_SEQ``: exact in every JSON parser); anything else is a 422 naming ``seq``.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Final

from fastapi import APIRouter, Path, Request, Response
from pydantic import BeforeValidator
from starlette.datastructures import FormData, UploadFile

from api.dependencies import Caller, State
from api.problems import ApiError, problem_responses
from api.routes_sessions import SessionId
from api.schemas import (
    FRAME_PARTS,
    MAX_SEQ,
    FrameAck,
    SchemaError,
    SessionCreate,
    ns_to_seconds,
    parse_timestamp,
)
from slam_service.io.image_check import ImageHeaderError, check_image, image_header
from slam_service.service.files import PutResult
from slam_service.service.store import FrameOrderConflict, FrameTimeConflict, NotFoundError

PART_NAMES: Final = ("image", "right", "depth")
_FORM_LIMITS: Final = {"max_files": 8, "max_fields": 8, "max_part_size": 1024}
_MULTIPART: Final = "multipart/form-data"
# Frames up to this size are checked on the event loop: the whole-file walk of 1 MiB takes about 2 ms
# (a 640x480 noise PNG, 0.92 MB: 1.9 ms; 1920x1080, 6.2 MB: 8 ms), less than a thread crossing can wait.
_CHECK_ON_LOOP_BYTES: Final = 1 << 20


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
    """Headers of the parts against the pixel limit (413), then each whole file's structure and the
    session's cameras (422)."""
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
        try:
            check_image(data)  # after the limit: the walk's cost grows with the file
        except ImageHeaderError as e:
            errors.append({"loc": loc, "msg": f"part {name!r}: {e}"})
            continue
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


_CANONICAL_SEQ: Final = re.compile(r"0|[1-9][0-9]*")
_SEQ_DIGITS: Final = len(str(MAX_SEQ))


def _canonical_seq(value: object) -> object:
    """A path's ``seq`` as written: ASCII digits without sign, space or leading zero (int() alone takes
    " 5", "+5", "05", "5_0" and other scripts' digits; the validator, "5.0")."""
    if isinstance(value, str) and not _CANONICAL_SEQ.fullmatch(value):
        raise SchemaError(
            f"seq {value!r} is not a frame sequence number: decimal digits 0 to {MAX_SEQ} (2^53 - 1) without "
            "sign, spaces, leading zeros or a fraction"
        )
    # Past 4300 digits pydantic's own error ("exceeded maximum size") names no limit.
    if isinstance(value, str) and len(value) > _SEQ_DIGITS:
        raise SchemaError(
            f"seq of {len(value)} digits ({value[:20]}...) must be less than or equal to {MAX_SEQ} (2^53 - 1)"
        )
    return value


Seq = Annotated[
    int,
    Path(
        ge=0,
        le=MAX_SEQ,
        description=(
            "frame sequence number (0, 1, 2, ...): decimal digits without sign, spaces, leading zeros or "
            "a fraction, at most 2^53 - 1"
        ),
    ),
    BeforeValidator(_canonical_seq),
]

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
        "nothing is stored; gaps in seq are allowed. A new frame's timestamp must be after that of the "
        "latest stored seq: otherwise a 409 `frame-timestamp-not-increasing` problem naming both "
        "frames and stamps (`seq`, `t`, `t_ns`, `previous_seq`, `previous_t`, `previous_t_ns`), and "
        "nothing is stored. Each image is checked whole without being decoded (PNG chunks and CRCs to "
        "IEND, JPEG segments and scans to EOI, the camera's size; depth a 16-bit single-channel PNG): "
        "a 422 names the part and where it broke. A frame that passes and still fails in the worker is "
        "reported by a `frame_error` event and listed in the session's `rejected_frames`. The "
        "`Server-Timing` header of a 202 gives the "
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
    if sum(map(len, frame.parts.values())) <= _CHECK_ON_LOOP_BYTES:
        check_images(frame.parts, setup, state.settings.max_image_pixels)
    else:  # a walk of megabytes would stall every other request: worth a second thread crossing
        await asyncio.to_thread(check_images, frame.parts, setup, state.settings.max_image_pixels)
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
    except FrameTimeConflict as e:
        raise ApiError(
            409,
            str(e),
            type_slug="frame-timestamp-not-increasing",
            extensions={
                "seq": e.seq,
                "t": ns_to_seconds(e.t_ns),
                "t_ns": e.t_ns,
                "previous_seq": e.previous_seq,
                "previous_t": ns_to_seconds(e.previous_t_ns),
                "previous_t_ns": e.previous_t_ns,
            },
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
