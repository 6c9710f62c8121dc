"""``/v1/maps``: the maps finished sessions stored, as resources (``slam_service.service.maps``).

A finish of a session whose pipeline has a loop closer (stereo, RGB-D, without odometry or GPS) stores the
final map as a map file (``io/map_file.py``); the map's id is its session's. ``GET /v1/maps`` lists the
caller's, ``GET /v1/maps/{id}`` is one map's metadata and ``GET /v1/maps/{id}/file`` its file, the bytes
``slam-service run --final-ba --map-out`` writes for the same frames. Another key's map is a 404, as one
that does not exist (a session is created from one with ``POST /v1/sessions``' ``map_id``).
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Final

from fastapi import APIRouter, Path, Query, Response

from api.dependencies import Caller, State
from api.problems import problem_responses
from api.schemas import ID_PATTERN, MapInfo, MapList, MapListQuery, utc_from_ns
from slam_service.service import maps

MAP_MEDIA: Final = "application/octet-stream"  # a zip of .npy arrays and a JSON header (io/map_file.py)

MapId = Annotated[str, Path(pattern=ID_PATTERN, description="map id (its session's id)")]


def map_resource(record: maps.MapRecord) -> MapInfo:
    return MapInfo(
        id=record.id,
        session_id=record.session_id,
        sensor=record.sensor,
        keyframes=record.keyframes,
        landmarks=record.landmarks,
        observations=record.observations,
        size_bytes=record.size_bytes,
        created_at=utc_from_ns(record.created_ns),
    )


maps_router = APIRouter(tags=["maps"], responses=problem_responses(503))
"""The map routes (mounted under /v1)."""


@maps_router.get(
    "/maps",
    response_model=MapList,
    summary="The caller's maps (one per finished stereo or RGB-D session), oldest first",
    description=(
        "A finished session whose pipeline had a loop closer (stereo and RGB-D sessions, without odometry "
        "or GPS) stored its final map; a map's id is its session's. Mono, odometry and GPS sessions store "
        "no map and are not listed."
    ),
)
async def list_maps(query: Annotated[MapListQuery, Query()], state: State, caller: Caller) -> MapList:
    records = await asyncio.to_thread(
        maps.list_maps, state.frames, owner=caller.owner_key_id, limit=query.limit
    )
    return MapList(maps=[map_resource(r) for r in records])


@maps_router.get(
    "/maps/{map_id}",
    response_model=MapInfo,
    summary="One map's metadata",
    responses=problem_responses(404),
)
async def get_saved_map(map_id: MapId, state: State, caller: Caller) -> MapInfo:
    record = await asyncio.to_thread(maps.get_map, state.frames, map_id, owner=caller.owner_key_id)
    return map_resource(record)


@maps_router.get(
    "/maps/{map_id}/file",
    response_class=Response,
    summary="The map file (the bytes `slam-service run --final-ba --map-out` saves)",
    responses={
        200: {
            "description": "the map file: a zip of a JSON header and .npy arrays (io/map_file.py)",
            "content": {MAP_MEDIA: {"schema": {"type": "string", "format": "binary"}}},
        },
        **problem_responses(404),
    },
)
async def download_map(map_id: MapId, state: State, caller: Caller) -> Response:
    def read() -> bytes:
        return maps.read_map(maps.get_map(state.frames, map_id, owner=caller.owner_key_id))

    data = await asyncio.to_thread(read)
    return Response(
        data,
        media_type=MAP_MEDIA,
        headers={"Content-Disposition": f'attachment; filename="{map_id}.slammap"'},
    )
