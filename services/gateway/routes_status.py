"""The robot's state: POST /sim/{op}, GET /health, GET /recorder, GET /map, GET /map/points."""

from __future__ import annotations

import asyncio
from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query

from services.gateway.convert import subsample_points, to_jsonable
from services.gateway.deps import AUTH, ask, gateway_of, refused
from services.gateway.state import Gateway
from shared.wire.mapwire import DEFAULT_CHUNK_SIZE, MapFetchError, fetch_map

router = APIRouter(tags=["status"])


@router.post("/sim/{op}", dependencies=AUTH, summary="Reset, pause or resume the simulator")
async def sim_control(op: Literal["reset", "pause", "resume"], gw: Gateway = Depends(gateway_of)) -> dict:
    reply = await ask(gw, gw.keys.sim_control, "sim.control", {"op": op}, "simulator")
    if not reply.get("ok", False):
        raise refused(409, f"simulator refused {op}", reply)
    return to_jsonable(reply)  # type: ignore[no-any-return]


@router.get("/health", summary="Liveliness of every service and the versions seen")
async def health(gw: Gateway = Depends(gateway_of)) -> dict:
    return to_jsonable(gw.health())  # type: ignore[no-any-return]


@router.get("/recorder", summary="The recorder's status: its .rrd path and, when served, the rerun live view URL")
async def recorder_status(gw: Gateway = Depends(gateway_of)) -> dict:
    """The recorder's recorder.status reply: {ok, path, received, logged, map_version,
    n_splats_logged, errors, web_url (null unless it serves the rerun web viewer: its
    --serve-web), grpc_url, web_error}. 503 when no recorder answers."""
    return to_jsonable(await ask(gw, gw.keys.recorder_status, "recorder.status", {}, "recorder"))  # type: ignore[no-any-return]


async def _summary(gw: Gateway) -> dict:
    reply = await ask(gw, gw.keys.map_query, "map.query", {"op": "summary"}, "map store")
    if not reply.get("ok", False):
        raise refused(502, "map store error", reply)
    return reply


@router.get("/map", summary="Map summary from the map store")
async def map_summary(gw: Gateway = Depends(gateway_of)) -> dict:
    return to_jsonable(await _summary(gw))  # type: ignore[no-any-return]


@router.get("/map/points", summary="A subsample of the map's splats (for plots): positions, colours, pos_var")
async def map_points(max_points: int = Query(20000, alias="max", ge=1, le=200_000,
                                             description="at most this many points"),
                     gw: Gateway = Depends(gateway_of)) -> dict:
    """Every ceil(n/max)-th splat, fetched from the map store with shared.wire.mapwire.fetch_map
    and cached per map version: {version, n_total, n, stride, bounds_min, bounds_max,
    has_pos_var, xyz [3n], rgb [3n] 0..255, opacity [n], pos_var [n] | null}."""
    summary = await _summary(gw)
    cached = gw.cached_points(summary.get("version"), max_points)
    if cached is not None:
        return cached
    timeout = max(gw.config.request_timeout_s, 5.0) * 4
    chunk_size = int(min(summary.get("max_chunk_size") or DEFAULT_CHUNK_SIZE, DEFAULT_CHUNK_SIZE))
    try:
        version, m = await asyncio.to_thread(fetch_map, gw.node, gw.keys, timeout, chunk_size=chunk_size)
    except (MapFetchError, ValueError) as e:
        raise HTTPException(503, f"the map could not be fetched: {e}") from e
    body = await asyncio.to_thread(subsample_points, m, max_points)
    body.update(version=version, n_total=len(m), has_pos_var=body["pos_var"] is not None,
                bounds_min=to_jsonable(summary.get("bounds_min")), bounds_max=to_jsonable(summary.get("bounds_max")))
    gw.cache_points(version, max_points, body)
    return body
