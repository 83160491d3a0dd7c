"""The browser side: GET / (the operator dashboard, static files) and WS /telemetry."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

from fastapi import APIRouter, HTTPException, WebSocket
from fastapi.responses import FileResponse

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
