"""The browser side: GET / (the operator dashboard, static files) and WS /telemetry (only from the
gateway's own origin or one of --allow-origin: another page's is refused before the handshake, HTTP 403)."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

from fastapi import APIRouter, HTTPException, WebSocket
from fastapi.responses import FileResponse

from services.gateway.guards import origin_allowed

STATIC_DIR = Path(__file__).resolve().parent / "static"

router = APIRouter(tags=["web"])


@router.get("/", include_in_schema=False)
async def dashboard() -> FileResponse:
    index = STATIC_DIR / "index.html"
    if not index.is_file():
        raise HTTPException(404, "the dashboard is not installed (services/gateway/static/index.html)")
    return FileResponse(index, headers={"Cache-Control": "no-cache"})


@router.websocket("/telemetry")
async def telemetry(ws: WebSocket) -> None:
    gw = ws.app.state.gateway
    if not origin_allowed(ws.scope, ws.headers.get("origin"), gw.config.allow_origins):
        await ws.close(code=1008)  # before accept: the server answers the handshake with 403
        return
    await ws.accept()
    queue: asyncio.Queue[str] = asyncio.Queue(maxsize=gw.config.ws_queue)
    gw.add_client(queue)

    async def pump() -> None:
        while True:
            await ws.send_text(await queue.get())

    async def drain() -> None:  # notices the client leaving (a send-only loop would not)
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass

    tasks = [asyncio.create_task(pump()), asyncio.create_task(drain())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        gw.remove_client(queue)
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(BaseException):
                await t
