"""Parameters: GET /params, PATCH /params (all or nothing), GET /params/schema."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from services.gateway.deps import AUTH, error_response, gateway_of
from services.gateway.guards import RateLimiter, client_of, too_many
from services.gateway.models import ParamsPatch
from services.gateway.state import Gateway
from shared.params import PARAM_SPECS

router = APIRouter(tags=["params"])


@router.get("/params", summary="The current parameter set and its version")
async def get_params(gw: Gateway = Depends(gateway_of)) -> dict:
    return gw.params_body()


@router.patch("/params", dependencies=AUTH, summary="Change some parameters (all or nothing)",
              description="Rate-limited per client (a burst, then a rate: the gateway's --params-burst and "
                          "--params-rate): beyond it 429 with Retry-After [s], and nothing changes.")
async def patch_params(patch: ParamsPatch, request: Request,  # type: ignore[valid-type]
                       gw: Gateway = Depends(gateway_of)) -> Any:
    changes = patch.model_dump(exclude_unset=True)  # type: ignore[attr-defined]
    limiter: RateLimiter = request.app.state.params_limiter
    client = client_of(request)
    if changes and (wait := limiter.take(client)) > 0:
        raise too_many(wait, limiter)
    try:
        return gw.apply_params(changes)
    except ValueError as e:
        if changes:
            limiter.refund(client)
        name, _, message = str(e).partition(": ")
        return error_response(422, name if name in changes else "body", message or str(e))


@router.get("/params/schema", summary="Every parameter: default, range, choices, unit, meaning")
async def params_schema() -> list[dict]:
    return [{"name": s.name, "type": s.kind.__name__, "default": s.default, "min": s.lo, "max": s.hi,
             "choices": list(s.choices) if s.choices else None, "unit": s.unit, "doc": s.doc}
            for s in PARAM_SPECS]
